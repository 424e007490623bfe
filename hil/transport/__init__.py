"""The transport: ``--bus`` specs to python-can buses (:mod:`~hil.transport.connect`) and the
embedded bus (:mod:`~hil.transport.multicast`, the python-can interface ``udp_loopback``), chosen
over python-can-remote's hub and python-can's stock ``udp_multicast`` on ``hil bench latency``."""

from __future__ import annotations

import can


def bus_fileno(bus: can.BusABC) -> int | None:
    """The descriptor ``select()`` can wait on for ``bus``'s frames, or None (a bus without one,
    a wrapper that hides it)."""
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError, ValueError):
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def drain(bus: can.BusABC) -> None:
    """Drop every frame ``bus`` has received and not yet handed out."""
    while bus.recv(0.0) is not None:
        pass
