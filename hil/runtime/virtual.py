"""Several runtimes in one process on one :class:`~hil.runtime.clock.VirtualClock`.

:meth:`VirtualBench.run` steps every runtime at the current time, in turn and in rounds, until a
round in which nothing was sent and nothing is due any more (the frames of that instant have all
been delivered, on a zero-latency bus such as :mod:`hil.transport.inprocess`); then it moves the
clock to the earliest deadline any runtime asked for. Time moves only there — or when a test
moves it (a stall) or a slow node spends it — so a run is exactly repeatable and takes no longer
than its computations.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from hil.runtime.clock import VirtualClock
from hil.runtime.node import Runtime


class VirtualTimeout(RuntimeError):
    """The runtimes did not reach the end condition within the virtual time limit."""


class VirtualBench:
    """Drives ``runtimes`` (all on ``clock``) by their :meth:`Runtime.step`."""

    def __init__(self, clock: VirtualClock, runtimes: Sequence[Runtime]) -> None:
        if any(rt.clock is not clock for rt in runtimes):
            raise ValueError("every runtime of a virtual bench runs on the bench's clock")
        self.clock = clock
        self.runtimes = list(runtimes)
        self._ended: set[int] = set()
        #: Called with the time before each instant is settled (tests: inject a stall here).
        self.before_instant: Callable[[float], None] | None = None

    def _sent(self) -> int:
        return sum(rt.tx_frames for rt in self.runtimes)

    def _settle(self) -> float:
        """Step the runtimes at the current time until nothing more happens; the next deadline."""
        while True:
            sent = self._sent()
            deadlines = []
            for i, rt in enumerate(self.runtimes):
                if not rt.done():
                    deadlines.append(rt.step(self.clock.now()))
                elif i not in self._ended:       # its last heartbeat, as Runtime.run ends
                    self._ended.add(i)
                    rt.heartbeat()
            now = self.clock.now()
            later = min(deadlines, default=now)
            if self._sent() == sent and (later > now or not deadlines):
                return later

    def run(self, until: Callable[[], bool], max_time: float) -> None:
        """Run until ``until()`` holds at a settled instant; :class:`VirtualTimeout` past
        ``max_time`` (virtual seconds)."""
        while True:
            if self.before_instant is not None:
                self.before_instant(self.clock.now())
            later = self._settle()
            if until() or all(rt.done() for rt in self.runtimes):
                return
            if later > max_time:
                raise VirtualTimeout(f"not finished after {max_time:g} s of virtual time")
            self.clock.advance_to(later)
