"""CAN error frames: their classes, as SocketCAN reports them (``linux/can/error.h``).

A SocketCAN socket receives error frames once its ``CAN_RAW_ERR_FILTER`` mask lets them through
(python-can's ``socketcan`` interface sets it to every class). The frame's id carries one bit per
class; ``data`` the details (controller state, protocol error location, counters), which the
bench leaves to the log. Other interfaces deliver error frames in the same form, where they do.
"""

from __future__ import annotations

from collections import Counter

import can

#: Error class bit of the id -> the name the bench reports it by.
CLASSES = {
    0x001: "tx_timeout",     # CAN_ERR_TX_TIMEOUT
    0x002: "lost_arbitration",  # CAN_ERR_LOSTARB
    0x004: "controller",     # CAN_ERR_CRTL: rx/tx buffer overflow, error warning / passive
    0x008: "protocol",       # CAN_ERR_PROT: bit, form, stuff error ...
    0x010: "transceiver",    # CAN_ERR_TRX
    0x020: "no_ack",         # CAN_ERR_ACK: nobody acknowledged a frame sent
    0x040: "bus_off",        # CAN_ERR_BUSOFF
    0x080: "bus_error",      # CAN_ERR_BUSERROR
    0x100: "restarted",      # CAN_ERR_RESTARTED: the controller restarted after bus-off
    0x200: "counters",       # CAN_ERR_CNT: TX/RX error counters in data[6:8]
}


def classes(msg: can.Message) -> list[str]:
    """The classes an error frame reports (``unknown`` for bits outside :data:`CLASSES`)."""
    bits = msg.arbitration_id
    names = [name for bit, name in CLASSES.items() if bits & bit]
    if bits & ~sum(CLASSES) or not names:
        names.append("unknown")
    return names


def count(counts: Counter[str], msg: can.Message) -> None:
    """Add an error frame to ``counts`` (class -> frames)."""
    for name in classes(msg):
        counts[name] += 1
