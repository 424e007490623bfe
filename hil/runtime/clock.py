"""The clocks a :class:`hil.runtime.node.Runtime` runs on: the only place time is read.

A runtime asks its clock for ``now()`` (seconds, any origin) and, for a deliberately slow node,
to ``spend()`` time; it never reads the wall clock itself. Three clocks:

* :class:`RealTimeClock`: ``time.perf_counter``; a tick is due at its absolute deadline.
* :class:`LockstepClock`: the same time, but a gated node (the plant) ticks as soon as the answers
  it waits for are in (a bounded wait), not at its deadline.
* :class:`VirtualClock`: time advances only when told (:meth:`VirtualClock.advance_to`): the
  single-process bench and the deterministic scheduler tests.

A bus wrapper (fault injection, a recorder) that needs the time of the node it serves takes the
runtime's clock object, ``runtime.clock``, and calls ``now()`` on it.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """What a runtime needs of its time."""

    #: True: a gated node's tick is due when its answers are in, not at its deadline.
    lockstep: bool

    def now(self) -> float:
        """Seconds, monotonic, any origin."""

    def spend(self, seconds: float, since: float) -> None:
        """Return once ``seconds`` have passed since ``since`` (a deliberately slow node)."""

    def timestamp(self) -> float:
        """A frame's send timestamp (``can.Message.timestamp``)."""


class RealTimeClock:
    """Wall time (``perf_counter``); a tick runs at its deadline."""

    lockstep = False

    def now(self) -> float:
        return time.perf_counter()

    def spend(self, seconds: float, since: float) -> None:
        """Return no earlier than ``since + seconds`` (a busy wait: a slow node is busy)."""
        while self.now() - since < seconds:
            pass

    def timestamp(self) -> float:
        """A frame's send timestamp: epoch seconds, comparable across processes (the bus log)."""
        return time.time()


class LockstepClock(RealTimeClock):
    """Wall time; a gated node ticks as soon as its answers are in."""

    lockstep = True


class VirtualClock:
    """Time that stands still until told to move: every run on it is exactly repeatable."""

    lockstep = False

    def __init__(self, start: float = 0.0) -> None:
        self._t = start

    def now(self) -> float:
        return self._t

    def advance_to(self, t: float) -> None:
        """Move to ``t`` (never backwards)."""
        self._t = max(self._t, t)

    def advance(self, seconds: float) -> None:
        self._t += seconds

    def spend(self, seconds: float, since: float) -> None:
        """A slow node: its work took ``seconds`` of virtual time."""
        self.advance_to(since + seconds)

    def timestamp(self) -> float:
        return self._t


def wall_clock(name: str) -> RealTimeClock:
    """The wall clock of ``--clock NAME`` (``realtime`` or ``lockstep``)."""
    clocks = {"realtime": RealTimeClock, "lockstep": LockstepClock}
    if name not in clocks:
        raise ValueError(f"unknown clock {name!r}; known: {', '.join(clocks)}")
    return clocks[name]()
