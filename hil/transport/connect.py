"""``--bus`` spec → python-can bus.

Specs: ``vcan0`` / ``can1`` / ... → socketcan; ``INTERFACE:CHANNEL`` → any python-can interface
(``pcan:PCAN_USBBUS1``, ``kvaser:0``, ``virtual:foo``); ``remote:ws://HOST:PORT/`` → a
python-can-remote hub; no spec → the embedded hub at ``hub_url``. Bit rates and FD come from the
``bus`` configuration section (``--bitrate``, ``--data-bitrate``, ``--fd/--no-fd`` override it).
"""

from __future__ import annotations

import argparse
import errno
import re
import socket
from typing import Any

import can

SOCKETCAN_NAME = re.compile(r"^v?can\d+$")
NO_SOCKETCAN = "no SocketCAN: CONFIG_CAN unset (AF_CAN errno 97)"
SOCKETCAN_HELP = (
    "no SocketCAN on this machine (CONFIG_CAN unset / AF_CAN errno 97); create it with "
    "`sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 mtu 72 up`, "
    "or leave out --bus to use the embedded virtual bus")


class BusUnavailable(RuntimeError):
    """The requested bus cannot be opened on this machine; the message says what to do."""


def socketcan_available() -> bool:
    """True if the kernel offers AF_CAN sockets (not whether any interface exists)."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return False
    try:
        socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return False
        raise
    return True


def parse_spec(spec: str) -> tuple[str, str]:
    """``(interface, channel)`` of a ``--bus`` spec."""
    if SOCKETCAN_NAME.match(spec):
        return "socketcan", spec
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        raise ValueError(f"--bus {spec!r}: expected vcanN/canN, INTERFACE:CHANNEL or remote:ws://HOST:PORT/")
    if interface not in can.VALID_INTERFACES:
        raise ValueError(f"--bus {spec!r}: unknown python-can interface {interface!r}")
    return interface, channel


def open_bus(spec: str | None, cfg_bus: dict[str, Any], hub_url: str | None = None,
             receive_ids: list[int] | None = None) -> can.BusABC:
    """Open the bus named by ``spec``, or the hub at ``hub_url`` when ``spec`` is None.

    ``receive_ids`` (standard ids) become acceptance filters: in the kernel for SocketCAN, in the
    controller for hardware interfaces, in the hub for the embedded bus — there they also spare
    the websocket every frame this node does not read.

    Raises ``ValueError`` for a bad spec and :class:`BusUnavailable` when it cannot be opened.
    """
    if spec is None:
        if hub_url is None:
            raise BusUnavailable("no bus: give --bus, or start the embedded hub (hil bus serve)")
        interface, channel = "remote", hub_url
    else:
        interface, channel = parse_spec(spec)
    if interface == "socketcan" and not socketcan_available():
        raise BusUnavailable(SOCKETCAN_HELP)
    kwargs: dict[str, Any] = {"fd": bool(cfg_bus["fd"])}
    if receive_ids is not None:
        kwargs["can_filters"] = [{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                 for i in receive_ids]
    if interface != "socketcan":     # socketcan takes its bit rates from `ip link`
        kwargs["bitrate"] = int(cfg_bus["bitrate"])
        if cfg_bus["fd"]:
            kwargs["data_bitrate"] = int(cfg_bus["data_bitrate"])
    try:
        bus = can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ImportError) as exc:
        raise BusUnavailable(f"cannot open {interface} bus {channel!r}: {exc}") from exc
    if interface == "remote":
        # python-can-remote leaves Nagle's algorithm on in the client: a small frame written
        # while the previous one is unacknowledged would wait for the delayed ACK (milliseconds).
        bus.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return bus


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The standard bus options: ``--bus`` (or python-can's ``-i/--interface`` + ``-c/--channel``),
    ``--bitrate``, ``--data-bitrate``, ``--fd/--no-fd``."""
    g = parser.add_argument_group("bus")
    g.add_argument("--bus", metavar="SPEC",
                   help="vcan0 | can0 | INTERFACE:CHANNEL (e.g. pcan:PCAN_USBBUS1) | remote:ws://HOST:PORT/;"
                        " default: the embedded virtual bus")
    g.add_argument("-i", "--interface", help="python-can interface (with -c), instead of --bus")
    g.add_argument("-c", "--channel", help="python-can channel (with -i)")
    g.add_argument("--bitrate", type=int, help="nominal bit rate [bit/s] (default: bus.bitrate)")
    g.add_argument("--data-bitrate", type=int,
                   help="CAN FD data bit rate [bit/s] (default: bus.data_bitrate)")
    g.add_argument("--fd", action=argparse.BooleanOptionalAction, default=None,
                   help="CAN FD frames (default: bus.fd)")


def bus_from_args(args: argparse.Namespace, cfg_bus: dict[str, Any]) -> tuple[str | None, dict[str, Any]]:
    """``(spec, cfg_bus)`` after applying the options of :func:`add_bus_arguments`."""
    spec = args.bus
    if args.interface or args.channel:
        if spec or not (args.interface and args.channel):
            raise ValueError("give either --bus SPEC or both -i/--interface and -c/--channel")
        spec = f"{args.interface}:{args.channel}"
    merged = dict(cfg_bus)
    for key, value in (("bitrate", args.bitrate), ("data_bitrate", args.data_bitrate), ("fd", args.fd)):
        if value is not None:
            merged[key] = value
    return spec, merged
