"""``--bus`` spec → python-can bus.

Specs: ``vcan0`` / ``can1`` / ... → socketcan; ``INTERFACE:CHANNEL`` → any python-can interface
(``pcan:PCAN_USBBUS1``, ``kvaser:0``, ``udp_multicast:239.74.163.2``); for the two multicast
interfaces an IPv4 group may carry its UDP port, ``udp_loopback:239.74.163.2:43113``. No spec →
the embedded bus, :func:`embedded_bus`. Bit rates and FD come from the ``bus`` configuration
section (``--bitrate``, ``--data-bitrate``, ``--fd/--no-fd`` override it).

The embedded bus is :mod:`hil.transport.multicast` (``udp_loopback``): python-can's
``udp_multicast`` frames on one multicast group pinned to the loopback, a fresh UDP port per
run. It was chosen on ``hil bench latency`` (docs/performance.md, "The embedded bus"): against
python-can-remote's websocket hub it has no hub process — no extra hop, no
CPU of its own, no server to attack — a lower floor and less CPU per tick, and it kept every
frame in one global order; it needs no network route. python-can's stock ``udp_multicast``
stays selectable (``--bus udp_multicast:239.74.163.2``) but needs a multicast route and sends on
the interface that route names (off the machine, TTL 1, where the default route is a network).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import os
import re
import socket
from dataclasses import dataclass
from typing import Any

import can

from hil.config_types import BusConfig
from hil.transport import bus_fileno
from hil.transport.linkcheck import check_link
from hil.transport.multicast import DEFAULT_GROUP, free_port, lock_path

SOCKETCAN_NAME = re.compile(r"^v?can\d+$")
NO_SOCKETCAN = "no SocketCAN: CONFIG_CAN unset (AF_CAN errno 97)"
SOCKETCAN_HELP = (
    "no SocketCAN on this machine (CONFIG_CAN unset / AF_CAN errno 97); create it with "
    "`sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 mtu 72 up`, "
    "or leave out --bus to use the embedded virtual bus")
MULTICAST = ("udp_loopback", "udp_multicast")
GROUP_PORT = re.compile(r"^(\d+\.\d+\.\d+\.\d+):(\d+)$")
NO_MULTICAST_ROUTE = (
    "python-can's udp_multicast needs a route for its group (none here: errno 19, no such device);"
    " leave out --bus for the embedded bus, which stays on the loopback and needs no route, or add"
    " one: `ip route add 224.0.0.0/4 dev lo`")


class BusUnavailable(RuntimeError):
    """The requested bus cannot be opened on this machine; the message says what to do."""


def link_problem(spec: str, cfg_bus: BusConfig) -> str | None:
    """Why the SocketCAN link of ``spec`` cannot carry the bus now (down, no FD, wrong bit timing),
    in one line; None where it can, or ``spec`` is no SocketCAN link."""
    interface, channel = parse_spec(spec)
    if interface != "socketcan" or not socketcan_available():
        return None
    found = check_link(channel, cfg_bus.bitrate, cfg_bus.data_bitrate, cfg_bus.fd)
    return "; ".join(found) or None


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
        raise ValueError(f"--bus {spec!r}: expected vcanN/canN or INTERFACE:CHANNEL")
    if interface not in can.VALID_INTERFACES:
        raise ValueError(f"--bus {spec!r}: unknown python-can interface {interface!r}")
    return interface, channel


@dataclass(frozen=True)
class EmbeddedBus:
    """The bench's own bus: ``spec`` names it for every node (``--bus``); ``stop()`` releases it.

    The loopback multicast bus has no process of its own (members join and leave the group);
    ``stop`` removes its send-lock file.
    """

    spec: str
    lock: str

    def stop(self) -> None:
        """Remove the bus's lock file (members still open keep their lock working)."""
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.lock)

    def __enter__(self) -> EmbeddedBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def embedded_bus() -> EmbeddedBus:
    """A fresh embedded bus for one run: the loopback multicast group on a free UDP port."""
    port = free_port()
    return EmbeddedBus(f"udp_loopback:{DEFAULT_GROUP}:{port}", lock_path(DEFAULT_GROUP, port))


def id_filters(ids: list[int]) -> list[can.typechecking.CanFilter]:
    """python-can acceptance filters passing exactly the standard ids ``ids``."""
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def open_bus(spec: str | None, cfg_bus: BusConfig, receive_ids: list[int] | None = None,
             receive_buffer: int | None = None, error_frames: bool = True) -> can.BusABC:
    """Open the bus named by ``spec`` (None: a fresh :func:`embedded_bus`, only useful alone).

    ``receive_ids`` (standard ids) become acceptance filters: in the kernel for SocketCAN, in the
    controller for hardware interfaces, before a frame is unpacked on the embedded bus.
    ``receive_buffer`` [bytes]: the socket's receive buffer on the embedded bus and on SocketCAN
    (:func:`set_receive_buffer`; other buses: ignored).
    ``error_frames``: on SocketCAN, the socket's error mask (``CAN_RAW_ERR_FILTER``) lets every
    class of error frame through (False: none; a node's second handle, so that each error frame
    is counted once).

    Raises ``ValueError`` for a bad spec and :class:`BusUnavailable` when it cannot be opened.
    """
    interface, channel = parse_spec(spec if spec is not None else embedded_bus().spec)
    if interface == "socketcan":
        if not socketcan_available():
            raise BusUnavailable(SOCKETCAN_HELP)
        found = check_link(channel, cfg_bus.bitrate, cfg_bus.data_bitrate, cfg_bus.fd)
        if found:
            raise BusUnavailable("; ".join(found))
    kwargs: dict[str, Any] = {"fd": cfg_bus.fd}
    if interface in MULTICAST and (m := GROUP_PORT.match(channel)):
        channel, kwargs["port"] = m.group(1), int(m.group(2))
    if receive_ids is not None:
        kwargs["can_filters"] = id_filters(receive_ids)
    if receive_buffer is not None and interface == "udp_loopback":
        kwargs["receive_buffer"] = receive_buffer
    if interface == "socketcan":
        kwargs["ignore_rx_error_frames"] = not error_frames
    else:                            # socketcan takes its bit rates from `ip link`
        kwargs["bitrate"] = cfg_bus.bitrate
        if cfg_bus.fd:
            kwargs["data_bitrate"] = cfg_bus.data_bitrate
    try:
        bus = can.Bus(interface=interface, channel=channel, **kwargs)
        if receive_buffer is not None and interface == "socketcan":
            set_receive_buffer(bus, receive_buffer)
        return bus
    except (can.CanError, OSError, ImportError) as exc:
        cause = exc.__cause__
        if interface == "udp_multicast" and isinstance(cause, OSError) and cause.errno == errno.ENODEV:
            raise BusUnavailable(NO_MULTICAST_ROUTE) from exc
        raise BusUnavailable(f"cannot open {interface} bus {channel!r}: {exc}") from exc


def set_receive_buffer(bus: can.BusABC, size: int) -> int:
    """Ask for a receive buffer of ``size`` bytes on ``bus``'s socket (through its file
    descriptor); returns what the kernel granted. A CAN FD frame takes about 1 kB of a SocketCAN
    socket's buffer, so the default (``net.core.rmem_default``, 208 kB) holds ~200 frames: 70 ms
    of the bench's traffic. Beyond ``net.core.rmem_max`` only root may go (SO_RCVBUFFORCE)."""
    fd = bus_fileno(bus)
    if fd is None:
        return 0
    sock = socket.socket(fileno=os.dup(fd))
    try:
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size)
        except OSError:          # not root: within rmem_max
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    finally:
        sock.close()


SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


#: Interfaces on which a node may open a second receive handle (:func:`split_off`): each handle
#: is a socket of its own that gets every frame its filters pass, and stamps it with the kernel's
#: receive time in epoch seconds, so two handles merge into one bus order. Not others: a second
#: handle on a hardware channel (pcan, kvaser, ...) may be refused or steal frames from the first,
#: and their time stamps are the adapter's; stock ``udp_multicast`` was not checked for it (it
#: needs a multicast route here, which this machine lacks).
SPLITTABLE = ("udp_loopback", "socketcan")


def split_off(bus: can.BusABC, spec: str, cfg_bus: BusConfig, wake_ids: list[int],
              held_ids: list[int]) -> can.BusABC | None:
    """Move ``held_ids`` off ``bus`` (opened by :func:`open_bus` on ``spec`` for ``wake_ids`` and
    ``held_ids``) to a second receive handle, for a node that waits only on ``wake_ids`` and takes
    the others at its next wake-up (:class:`hil.runtime.node.Runtime`'s ``held``): returns that
    handle, ``bus``'s filters narrowed to ``wake_ids``. On an interface not in :data:`SPLITTABLE`,
    a ``bus`` without a file descriptor (a wrapper), or with nothing to hold: None, ``bus`` is
    left as it is and every frame wakes the node, as before.

    The held handle is opened before ``bus`` is narrowed, and a frame ``bus`` already had of a
    held id is refused by its new filters when read: none is lost or handed over twice on the
    embedded bus (on SocketCAN, whose kernel filter applies on arrival, a frame arriving in
    between is received on both)."""
    if not wake_ids:
        raise ValueError("a node on a split bus needs at least one message that wakes it")
    if not held_ids or parse_spec(spec)[0] not in SPLITTABLE or bus_fileno(bus) is None:
        return None
    held = open_bus(spec, cfg_bus, receive_ids=held_ids, error_frames=False)
    bus.set_filters(id_filters(wake_ids))
    return held


#: What a member of the embedded bus counts (:class:`hil.transport.multicast.LoopbackMulticastBus`).
BUS_COUNTS = ("rejected", "rejected_peak_per_s", "dropped", "unordered")


def bus_counts(bus: can.BusABC) -> dict[str, int | None]:
    """A bus member's own counts: datagrams refused (not a valid CAN frame) and their peak rate
    [1/s], frames the kernel dropped for it (it did not read in time), sends without the order
    lock; {} for other buses."""
    return {k: getattr(bus, k) for k in BUS_COUNTS if hasattr(bus, k)}


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The standard bus options: ``--bus`` (or python-can's ``-i/--interface`` + ``-c/--channel``),
    ``--bitrate``, ``--data-bitrate``, ``--fd/--no-fd``."""
    g = parser.add_argument_group("bus")
    g.add_argument("--bus", metavar="SPEC",
                   help="vcan0 | can0 | INTERFACE:CHANNEL (e.g. pcan:PCAN_USBBUS1, "
                        "udp_multicast:239.74.163.2); default: the embedded bus (udp_loopback)")
    g.add_argument("-i", "--interface", help="python-can interface (with -c), instead of --bus")
    g.add_argument("-c", "--channel", help="python-can channel (with -i)")
    g.add_argument("--bitrate", type=int, help="nominal bit rate [bit/s] (default: bus.bitrate)")
    g.add_argument("--data-bitrate", type=int,
                   help="CAN FD data bit rate [bit/s] (default: bus.data_bitrate)")
    g.add_argument("--fd", action=argparse.BooleanOptionalAction, default=None,
                   help="CAN FD frames (default: bus.fd)")


def bus_from_args(args: argparse.Namespace, cfg_bus: BusConfig) -> tuple[str | None, BusConfig]:
    """``(spec, cfg_bus)`` after applying the options of :func:`add_bus_arguments` (a new
    ``cfg_bus``)."""
    spec = args.bus
    if args.interface or args.channel:
        if spec or not (args.interface and args.channel):
            raise ValueError("give either --bus SPEC or both -i/--interface and -c/--channel")
        spec = f"{args.interface}:{args.channel}"
    given = {"bitrate": args.bitrate, "data_bitrate": args.data_bitrate, "fd": args.fd}
    return spec, dataclasses.replace(cfg_bus, **{k: v for k, v in given.items() if v is not None})
