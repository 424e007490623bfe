"""``hil diag``'s tester: udsoncan's :class:`~udsoncan.client.Client` on can-isotp's
:class:`isotp.CanStack` on a python-can bus (the embedded bus, SocketCAN, any adapter), configured
from the description (hil/contract/diagnostics.yaml): the DIDs' codecs, the security algorithm,
the client's P2/P2* timeouts.

On SocketCAN the kernel's ISO-TP (``can-isotp``'s ``isotp.socket``) could carry the same
requests; ``hil diag`` uses the user-space stack everywhere, so that one code path serves the
embedded bus, SocketCAN and adapters alike (docs/diagnostics.md).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import can
import isotp
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection

from hil.contract.codec import load_database
from hil.contract.diagnostics import Description, load_description

#: The client's allowance beyond the server's P2 / P2* for the bus and the two stacks (ISO
#: 14229-2's ΔP2): an answer later than P2 + this is "no answer within P2".
NETWORK_MARGIN = 0.050


def client_config(desc: Description) -> dict[str, Any]:
    """udsoncan's client configuration for this ECU."""
    def algo(level: int, seed: bytes, params: Any = None) -> bytes:
        return desc.key(int.from_bytes(seed, "big")).to_bytes(len(seed), "big")

    return {"data_identifiers": desc.did_codecs(), "security_algo": algo,
            "p2_timeout": desc.p2 + NETWORK_MARGIN, "p2_star_timeout": desc.p2_star + NETWORK_MARGIN,
            "request_timeout": desc.p2_star * 2 + max((r.duration for r in desc.routines.values()),
                                                      default=0.0),
            "use_server_timing": False, "extended_data_size": len(desc.extended_codec),
            "dtc_snapshot_did_size": 2, "exception_on_negative_response": True,
            "exception_on_invalid_response": True, "exception_on_unexpected_response": True,
            "tolerate_zero_padding": True, "ignore_all_zero_dtc": True}


@contextmanager
def connect(bus: can.BusABC, desc: Description | None = None) -> Iterator[Client]:
    """A udsoncan client talking to the ECU over ``bus`` (physical addressing)."""
    desc = desc or load_description()
    db = load_database()
    address = isotp.Address(isotp.AddressingMode.Normal_11bits,
                            txid=db.get_message_by_name(desc.request_physical).frame_id,
                            rxid=db.get_message_by_name(desc.response).frame_id)
    params = {"tx_data_length": desc.frame_length, "tx_padding": desc.padding, "can_fd": True,
              "bitrate_switch": True, "stmin": 0, "blocksize": 0}
    stack = isotp.CanStack(bus, address=address, params=params)
    conn = PythonIsoTpConnection(stack)
    with Client(conn, config=client_config(desc)) as client:
        yield client
