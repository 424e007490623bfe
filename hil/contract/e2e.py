"""AUTOSAR E2E profile 11 on our frames: CRC8 (SAE J1850, 0x1D) in byte 0, counter in the low
nibble of byte 1, the 16-bit DataID of the message folded into the CRC (mode "both").

The counter runs 0..14 and wraps to 0 (15 is reserved by the profile), so the number of frames
missing between two received counters c0, c1 is ``(c1 - c0) % 15 - 1``; that is exact for gaps of
up to 13 frames and ambiguous beyond (the receiver's timeout catches longer outages).
"""

from __future__ import annotations

from e2e import p11

COUNTER_MODULO = 15
#: The counter value profile 11 reserves: never sent; its check fails a frame carrying it.
RESERVED_COUNTER = 15
CRC_BYTE, COUNTER_BYTE = 0, 1


def protect(data: bytearray, data_id: int, counter: int) -> None:
    """Write ``counter`` into byte 1 (low nibble) and the CRC into byte 0, in place; a counter
    beyond the ring wraps onto it, but for :data:`RESERVED_COUNTER` itself (a fault's frame)."""
    nibble = counter if counter == RESERVED_COUNTER else counter % COUNTER_MODULO
    data[COUNTER_BYTE] = (data[COUNTER_BYTE] & 0xF0) | nibble
    p11.e2e_p11_protect(data, data_id, increment_counter=False)


def check(data: bytes | bytearray, data_id: int) -> bool:
    """True if the CRC in byte 0 matches the rest of the frame and ``data_id``."""
    return len(data) >= 2 and p11.e2e_p11_check(data, data_id)


def counter(data: bytes | bytearray) -> int:
    return data[COUNTER_BYTE] & 0x0F


def counter_delta(previous: int, current: int) -> int:
    """Steps from ``previous`` to ``current`` on the 0..14 ring: 0 = repeated, 1 = next frame."""
    return (current - previous) % COUNTER_MODULO
