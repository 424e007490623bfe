"""``hil diag``'s tester: udsoncan's :class:`~udsoncan.client.Client` on can-isotp's
:class:`isotp.CanStack` on a python-can bus (the embedded bus, SocketCAN, any adapter), configured
from the description (hil/contract/diagnostics.yaml): the DIDs' codecs, the security algorithm,
the client's P2/P2* timeouts.

On SocketCAN the kernel's ISO-TP may carry the same requests instead (``hil diag --stack kernel``:
can-isotp's ``isotp.socket`` under udsoncan's ``IsoTPSocketConnection``); by default ``hil diag``
uses the user-space stack everywhere, so that one code path serves the embedded bus, SocketCAN and
adapters alike (docs/diagnostics.md).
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


#: ``can_isotp`` link-layer flag: CAN FD frames with the bit-rate switch (linux/can.h CANFD_BRS).
CANFD_BRS = 0x01


def _address(desc: Description) -> isotp.Address:
    db = load_database()
    return isotp.Address(isotp.AddressingMode.Normal_11bits,
                         txid=db.get_message_by_name(desc.request_physical).frame_id,
                         rxid=db.get_message_by_name(desc.response).frame_id)


@contextmanager
def connect_kernel(interface: str, desc: Description | None = None) -> Iterator[Client]:
    """A udsoncan client on the kernel's ISO-TP (SocketCAN ``interface``, e.g. ``vcan0``): CAN FD,
    TX_DL and padding of the description."""
    from udsoncan.connections import IsoTPSocketConnection

    desc = desc or load_description()
    sock = isotp.socket()
    sock.set_opts(txpad=desc.padding, rxpad=desc.padding)
    sock.set_ll_opts(mtu=isotp.tpsock.LinkLayerProtocol.CAN_FD, tx_dl=desc.frame_length,
                     tx_flags=CANFD_BRS)
    sock.set_fc_opts(bs=0, stmin=0)
    conn = IsoTPSocketConnection(interface, _address(desc), tpsock=sock)
    with Client(conn, config=client_config(desc)) as client:
        yield client


@contextmanager
def connect(bus: can.BusABC, desc: Description | None = None) -> Iterator[Client]:
    """A udsoncan client talking to the ECU over ``bus`` (physical addressing)."""
    desc = desc or load_description()
    address = _address(desc)
    params = {"tx_data_length": desc.frame_length, "tx_padding": desc.padding, "can_fd": True,
              "bitrate_switch": True, "stmin": 0, "blocksize": 0}
    stack = isotp.CanStack(bus, address=address, params=params)
    conn = PythonIsoTpConnection(stack)
    with Client(conn, config=client_config(desc)) as client:
        yield client
