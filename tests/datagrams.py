"""Raw datagrams on the embedded bus, as any local process could send them (hostile-peer tests)."""

from __future__ import annotations

import socket

import msgpack

from hil.transport.multicast import LOOPBACK


def record(**over) -> bytes:
    """A python-can udp_multicast record of an 8-byte CAN FD frame (id 3), fields overridden."""
    fields = {"timestamp": 0.0, "arbitration_id": 3, "is_extended_id": False, "is_remote_frame": False,
              "is_error_frame": False, "channel": None, "dlc": 8, "data": bytes(8), "is_fd": True,
              "bitrate_switch": True, "error_state_indicator": False}
    return msgpack.packb(fields | over, use_bin_type=True)


def inject(spec: str, payload: bytes) -> None:
    """Send ``payload`` to the group of the bus ``spec`` (``udp_loopback:GROUP:PORT``)."""
    group, port = spec.split(":")[1:]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK))
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        s.sendto(payload, (group, int(port)))
