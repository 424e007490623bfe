"""Several runtimes in one thread, on any clock: :class:`RuntimeGroup`.

:meth:`RuntimeGroup.run` steps every runtime at the current time, in turn and in rounds, until a
round in which nothing was sent, nothing was received and nothing is due any more (on a bus with
zero latency, such as :mod:`hil.transport.inprocess`, the frames of that instant have then all
been delivered); then it waits until the earliest deadline any runtime asked for. The wait is the
only thing the clock decides:

* on a :class:`~hil.runtime.clock.VirtualClock` the clock moves to that deadline at once, so a
  run is exactly repeatable and takes no longer than its computations;
* on the wall clock (real time, lockstep) the group sleeps in ONE ``select()`` on the file
  descriptors whose frames wake the runtimes it steps (:meth:`Runtime.filenos`: on a split bus
  not the held handle's) and on those of every tap (``can.BusABC.fileno()``), until a frame
  arrives or the deadline comes. A bus without a descriptor (a wrapper that hides it, a bus
  without one) is polled every :data:`POLL` instead.

So virtual time, lockstep and real time share one loop, one send path and one set of faults.

A test bench also needs to watch and disturb the runtimes: :meth:`RuntimeGroup.tap` gives every
frame a bus receives to an observer, stamped with the group's time of the round it was read in
(frames a bus wrapper sends on its own, delayed or babbled, keep the instant open as any frame
does); :meth:`~RuntimeGroup.pause`, :meth:`~RuntimeGroup.resume` and :meth:`~RuntimeGroup.kill`
stop stepping a runtime, as a stopped or killed process stops running.
"""

from __future__ import annotations

import math
import select
import time
from collections.abc import Callable, Sequence

import can

from hil.runtime.clock import Clock, VirtualClock
from hil.runtime.node import Runtime
from hil.transport import bus_fileno

#: A tap's observer: (frame stamped with the group's time, the timestamp it came with).
Tap = Callable[[can.Message, float], None]

#: On the wall clock, the longest wait [s] while some bus has no file descriptor to wait on.
POLL = 200e-6


class RunTimeout(RuntimeError):
    """The runtimes did not reach the end condition within the time limit."""


class RuntimeGroup:
    """Drives ``runtimes`` (all on ``clock``) by their :meth:`Runtime.step`, in this thread."""

    def __init__(self, clock: Clock, runtimes: Sequence[Runtime]) -> None:
        if any(rt.clock is not clock for rt in runtimes):
            raise ValueError("every runtime of a bench runs on the bench's clock")
        self.clock = clock
        self.runtimes = list(runtimes)
        self._ended: set[Runtime] = set()
        #: Runtimes not stepped now (:meth:`pause`).
        self.paused: set[Runtime] = set()
        self._taps: list[tuple[can.BusABC, Tap]] = []
        self._tap_fds: dict[int, int | None] = {}
        self._due: dict[Runtime, float] = {}      # the deadline each runtime last asked for
        #: Called with the time before each instant is settled (tests: inject a stall here).
        self.before_instant: Callable[[float], None] | None = None

    def tap(self, bus: can.BusABC, observer: Tap) -> None:
        """Every frame ``bus`` receives from now on goes to ``observer`` with the timestamp it
        came with, its own timestamp set to the group's time it was read at (a listen-only
        port: a bus logger's view)."""
        self._taps.append((bus, observer))
        self._tap_fds[id(bus)] = bus_fileno(bus)

    def pause(self, rt: Runtime) -> None:
        """Stop stepping ``rt`` (a SIGSTOP): no tick, no heartbeat, no frame handled."""
        self.paused.add(rt)

    def resume(self, rt: Runtime) -> None:
        """Step ``rt`` again; what reached it while paused is lost (it never ran its RX handler)."""
        self.paused.discard(rt)
        rt.discard()

    def kill(self, rt: Runtime) -> None:
        """End ``rt`` for good, without the last heartbeat a runtime that finishes sends."""
        self.paused.discard(rt)
        self._ended.add(rt)
        rt.stop()

    def stop(self) -> None:
        """End every runtime still running, each with its last heartbeat (a paused one without:
        it is not running)."""
        for rt in self.runtimes:
            rt.stop()
            if rt not in self._ended and rt not in self.paused:
                self._ended.add(rt)
                rt.heartbeat()

    def _sent(self) -> int:
        return sum(rt.tx_frames for rt in self.runtimes)

    def _readable(self) -> set[int | None] | None:
        """The descriptors with frames waiting, or None when every bus must be read to know
        (the virtual clock, or a bus without a descriptor)."""
        fds = [fd for rt in self.runtimes for fd in rt.filenos()] + list(self._tap_fds.values())
        if isinstance(self.clock, VirtualClock) or None in fds:
            return None
        return set(select.select(fds, [], [], 0)[0])

    def _observe(self, ready: set[int | None] | None) -> bool:
        """The frames the taps' buses received, to their observers; True if there was any."""
        seen = False
        for bus, observer in self._taps:
            if ready is not None and self._tap_fds[id(bus)] not in ready:
                continue
            msg = bus.recv(0.0)
            while msg is not None:
                seen = True
                sent, msg.timestamp = msg.timestamp, self.clock.now()
                observer(msg, sent)
                msg = bus.recv(0.0)
        return seen

    def _settle(self) -> float:
        """Step the runtimes at the current time until nothing more happens; the next deadline.

        A runtime is stepped when its deadline has come or a frame waits on its bus (every
        runtime, when that cannot be told: see :meth:`_readable`)."""
        while True:
            sent = self._sent()
            ready = self._readable()
            deadlines = []
            for rt in self.runtimes:
                if rt in self.paused:
                    continue
                if not rt.done():
                    if (ready is None or not ready.isdisjoint(rt.filenos())
                            or self._due.get(rt, -math.inf) <= self.clock.now()):
                        self._due[rt] = rt.step(self.clock.now())
                    deadlines.append(self._due[rt])
                elif rt not in self._ended:       # its last heartbeat, as Runtime.run ends
                    self._ended.add(rt)
                    rt.heartbeat()
            seen = self._observe(ready)
            now = self.clock.now()
            later = min(deadlines, default=now)
            if self._sent() == sent and not seen and (later > now or not deadlines):
                return later

    def _wait(self, later: float) -> None:
        """Until ``later`` — or, on the wall clock, until a frame comes for a runtime stepped
        now or a tap, whichever is first."""
        if isinstance(self.clock, VirtualClock):
            self.clock.advance_to(later)
            return
        fds = [fd for rt in self.runtimes if rt not in self.paused and not rt.done()
               for fd in rt.filenos()] + list(self._tap_fds.values())
        timeout = later - self.clock.now()
        if None in fds:
            timeout = min(timeout, POLL)
        if timeout <= 0:
            return
        waitable = [fd for fd in fds if fd is not None]
        if waitable:
            select.select(waitable, [], [], timeout)
        else:
            time.sleep(timeout)

    def run(self, until: Callable[[], bool], max_time: float) -> None:
        """Run until ``until()`` holds at a settled instant (or every runtime is done);
        :class:`RunTimeout` once the next deadline is past ``max_time`` (the clock's time)."""
        while True:
            if self.before_instant is not None:
                self.before_instant(self.clock.now())
            later = self._settle()
            if until() or all(rt.done() for rt in self.runtimes):
                return
            if later > max_time:
                raise RunTimeout(f"not finished after {max_time:g} s")
            self._wait(later)


class RuntimeHandle:
    """A runtime of ``group`` as a bench's node faults pause, resume and kill it (in virtual
    time or on a bus; :class:`~hil.bench.faults.NodeFaults`)."""

    def __init__(self, group: RuntimeGroup, runtime: Runtime) -> None:
        self.group, self.runtime = group, runtime

    def pause(self) -> None:
        self.group.pause(self.runtime)

    def resume(self) -> None:
        self.group.resume(self.runtime)

    def kill(self) -> None:
        self.group.kill(self.runtime)
