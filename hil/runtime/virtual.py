"""Several runtimes in one process on one :class:`~hil.runtime.clock.VirtualClock`.

:meth:`VirtualBench.run` steps every runtime at the current time, in turn and in rounds, until a
round in which nothing was sent and nothing is due any more (the frames of that instant have all
been delivered, on a zero-latency bus such as :mod:`hil.transport.inprocess`); then it moves the
clock to the earliest deadline any runtime asked for. Time moves only there — or when a test
moves it (a stall) or a slow node spends it — so a run is exactly repeatable and takes no longer
than its computations.

A test bench also needs to watch and disturb the runtimes: :meth:`VirtualBench.tap` gives every
frame a bus receives to an observer, stamped with the bench time of the round it was sent in
(frames a bus wrapper sends on its own, delayed or babbled, keep the instant open as any frame
does); :meth:`VirtualBench.pause`, :meth:`~VirtualBench.resume` and :meth:`~VirtualBench.kill`
stop stepping a runtime, as a stopped or killed process stops running.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import can

from hil.runtime.clock import VirtualClock
from hil.runtime.node import Runtime

#: A tap's observer: (frame stamped with the bench time, the timestamp it was sent with).
Tap = Callable[[can.Message, float], None]


class VirtualTimeout(RuntimeError):
    """The runtimes did not reach the end condition within the virtual time limit."""


class VirtualBench:
    """Drives ``runtimes`` (all on ``clock``) by their :meth:`Runtime.step`."""

    def __init__(self, clock: VirtualClock, runtimes: Sequence[Runtime]) -> None:
        if any(rt.clock is not clock for rt in runtimes):
            raise ValueError("every runtime of a virtual bench runs on the bench's clock")
        self.clock = clock
        self.runtimes = list(runtimes)
        self._ended: set[Runtime] = set()
        #: Runtimes not stepped now (:meth:`pause`).
        self.paused: set[Runtime] = set()
        self._taps: list[tuple[can.BusABC, Tap]] = []
        #: Called with the time before each instant is settled (tests: inject a stall here).
        self.before_instant: Callable[[float], None] | None = None
        #: Called with a settled instant and the next deadline, before the clock moves there: a
        #: driver that also serves a bus outside the process waits for its frames here, and may
        #: move the clock up to the deadline itself; True if frames came (settle them).
        self.idle: Callable[[float, float], bool] | None = None

    def tap(self, bus: can.BusABC, observer: Tap) -> None:
        """Every frame ``bus`` receives from now on goes to ``observer`` with the timestamp it
        was sent with, its own timestamp set to the bench time it was on the bus (a listen-only
        port: a bus logger's view)."""
        self._taps.append((bus, observer))

    def pause(self, rt: Runtime) -> None:
        """Stop stepping ``rt`` (a SIGSTOP): no tick, no heartbeat, no frame handled."""
        self.paused.add(rt)

    def resume(self, rt: Runtime) -> None:
        """Step ``rt`` again; what reached it while paused is lost (it never ran its RX handler)."""
        self.paused.discard(rt)
        while rt.bus.recv(0.0) is not None:
            pass

    def kill(self, rt: Runtime) -> None:
        """End ``rt`` for good, without the last heartbeat a runtime that finishes sends."""
        self.paused.discard(rt)
        self._ended.add(rt)
        rt.stop()

    def _sent(self) -> int:
        return sum(rt.tx_frames for rt in self.runtimes)

    def _observe(self) -> bool:
        """The frames the taps' buses received, to their observers; True if there was any."""
        seen = False
        for bus, observer in self._taps:
            msg = bus.recv(0.0)
            while msg is not None:
                seen = True
                sent, msg.timestamp = msg.timestamp, self.clock.now()
                observer(msg, sent)
                msg = bus.recv(0.0)
        return seen

    def _settle(self) -> float:
        """Step the runtimes at the current time until nothing more happens; the next deadline."""
        while True:
            sent = self._sent()
            deadlines = []
            for rt in self.runtimes:
                if rt in self.paused:
                    continue
                if not rt.done():
                    deadlines.append(rt.step(self.clock.now()))
                elif rt not in self._ended:       # its last heartbeat, as Runtime.run ends
                    self._ended.add(rt)
                    rt.heartbeat()
            seen = self._observe()
            now = self.clock.now()
            later = min(deadlines, default=now)
            if self._sent() == sent and not seen and (later > now or not deadlines):
                if self.idle is None or not self.idle(now, later):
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
