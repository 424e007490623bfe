"""A bench node and the one scheduler that runs it on a bus.

A node is a plain class with two handlers, :meth:`Node.on_frame` and :meth:`Node.on_tick`, and a
:attr:`Node.send` given to it; nothing else knows its internals. :class:`Runtime` owns the bus,
the codec and the receiver, and schedules everything cyclic of one node — its tick and its
heartbeat — against absolute deadlines in one loop (no thread per message).

Clocks:

* ``realtime``: tick k is due at t0 + k * period. A late tick runs as soon as possible and the
  following ones run back-to-back until the node has caught up, so the node's time advances by
  exactly one period per tick; a tick that starts more than half a period after its deadline is
  counted as late.
* ``lockstep``: a gated node's tick runs as soon as :meth:`Node.ready` says the answers it needs
  have arrived.

In both clocks a gated node (the plant) waits at most ``answer_wait`` past the tick's due time
for those answers, then ticks without them (``answer_timeouts``): in real time the bench thus
equals the lockstep run whenever no wait expired, and after a stall of the machine it catches
up as fast as the answers come.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any, ClassVar

import can
import numpy as np

from hil import __version__
from hil.contract.codec import STRICT, Codec, Receiver, RxPolicy
from hil.contract.enums import Command, NodeState
from hil.runtime.timing import LATE_FRACTION, Series, TimingStats

# Heartbeat STATE values, by their DBC labels.
INIT, READY, RUNNING, STOPPED, FAULT = (NodeState.INIT, NodeState.READY, NodeState.RUNNING,
                                        NodeState.STOPPED, NodeState.FAULT)

Send = Callable[[str, dict[str, Any]], None]


class Node:
    """Base of every bench node: override the handlers you need."""

    name: ClassVar[str]            # DBC node name: PLANT, CONTROLLER, ECU
    rx: ClassVar[tuple[str, ...]]  # DBC messages this node receives
    rx_policy: RxPolicy = STRICT  # what its receiver drops (the E2E rule; defects relax it)

    def __init__(self, period: float) -> None:
        self.period = period
        self.state = INIT
        self.late_ticks = 0
        self.send: Send = _unbound

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        """A valid, fresh frame of one of :attr:`rx` arrived."""

    def on_tick(self, now: float) -> None:
        """The node's periodic task."""

    def ready(self) -> bool:
        """Lockstep gate: True when the inputs the next tick needs have arrived."""
        return True

    def reset(self, scenario: int) -> None:
        """Prepare scenario ``scenario`` (BENCH_CONTROL.SCENARIO) before running it."""

    def bench_control(self, values: dict[str, Any]) -> None:
        """BENCH_CONTROL, the same for every node: start from READY, stop from anywhere."""
        if values["COMMAND"] == Command.START and self.state == READY:
            try:
                self.reset(int(values["SCENARIO"]))
            except ValueError:          # a SCENARIO the contract or the configuration lacks
                self.state = FAULT
                return
            self.state = RUNNING
        elif values["COMMAND"] == Command.STOP:
            self.state = STOPPED

    def finished(self) -> bool:
        """True when the node has nothing more to do and its runtime may stop."""
        return self.state in (STOPPED, FAULT)


def _unbound(name: str, values: dict[str, Any]) -> None:
    raise RuntimeError(f"node is not bound to a runtime: cannot send {name}")


def version_parts() -> tuple[int, int]:
    major, minor = __version__.split(".")[:2]
    return int(major), int(minor)


class Runtime:
    """Runs one node on one bus until it has finished, or ``stop()`` is called."""

    def __init__(self, node: Node, bus: can.BusABC, codec: Codec, clock: str = "realtime",
                 answer_wait: float = 0.5, log: Callable[[can.Message], None] | None = None,
                 tick_gated: bool = False) -> None:
        self.node, self.bus, self.codec, self.clock = node, bus, codec, clock
        self.answer_wait = answer_wait
        self.tick_gated = tick_gated
        self.receiver = Receiver(codec, list(node.rx), policy=node.rx_policy)
        self.timing = TimingStats(node.period)
        self.answer_timeouts = 0
        self.tx_frames = 0
        self._log = log
        self._running = True
        self._hb_name = f"HEARTBEAT_{node.name}"
        node.send = self._send
        #: Fault injection (``--slow-tick-us``): each tick busy-waits until it has taken this long.
        self.slow_tick = 0.0
        self._sent: dict[str, tuple[Series, Series]] = {}

    def trace_sends(self, name: str) -> None:
        """Record ``(TICK, perf_counter())`` of every ``name`` frame, taken just before it goes
        to the bus (:meth:`sent`): the send side of a latency measured at the frame."""
        self._sent[name] = (Series(), Series())

    def sent(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(ticks, times)`` recorded for a message given to :meth:`trace_sends`."""
        ticks, times = self._sent[name]
        return ticks.values, times.values

    def stop(self) -> None:
        self._running = False

    def _send(self, name: str, values: dict[str, Any]) -> None:
        msg = self.codec.encode(name, values)
        trace = self._sent.get(name)
        if trace is not None:
            trace[0].add(values["TICK"])
            trace[1].add(time.perf_counter())
        msg.timestamp = time.time()
        self.bus.send(msg)
        self.tx_frames += 1
        if self._log is not None:
            self._log(msg)

    def heartbeat(self) -> None:
        stats = self.receiver.stats()
        major, minor = version_parts()
        self._send(self._hb_name, {
            "STATE": self.node.state, "VERSION_MAJOR": major, "VERSION_MINOR": minor,
            "E2E_ERRORS": min(stats["e2e_errors"], 65535),
            "LOST_FRAMES": min(stats["lost"], 65535),
            "LATE_TICKS": min(self.node.late_ticks, 65535)})

    def _receive(self, timeout: float) -> None:
        msg = self.bus.recv(timeout=max(timeout, 0.0))
        while msg is not None:
            now = time.perf_counter()
            if self._log is not None:
                self._log(msg)
            name = self.receiver.update(msg, now)
            if name is not None:
                self.node.on_frame(name, self.receiver.values(name), now)
            msg = self.bus.recv(timeout=0.0)

    def run(self, max_seconds: float | None = None, parent: int | None = None) -> None:
        """The scheduler loop: frames as they come, the tick and the heartbeat at their deadlines.

        A gated node's tick is due at its deadline (real time) or at once (lockstep), and runs
        when :meth:`Node.ready` or after the bounded wait (``answer_wait``), counted. With
        ``parent`` (a pid), the loop ends once that process is gone (checked every heartbeat).
        """
        node, period = self.node, self.node.period
        t0 = time.perf_counter()
        next_tick, next_hb = t0 + period, t0
        hb_period = self.codec.cycle_time(self._hb_name)
        waiting_since: float | None = None
        while self._running and not node.finished():
            now = time.perf_counter()
            if max_seconds is not None and now - t0 > max_seconds:
                break
            if now >= next_hb:
                if parent is not None and os.getppid() != parent:
                    break
                self.heartbeat()
                next_hb += hb_period * (1 + int((now - next_hb) / hb_period))
            lockstep = self.tick_gated and self.clock == "lockstep" and node.state == RUNNING
            if lockstep or now >= next_tick:
                deadline = now if lockstep else next_tick
                if self.tick_gated and node.state == RUNNING and not node.ready():
                    # The wait is bounded from when the tick could first run, so that ticks
                    # caught up after a stall still wait for their answers.
                    waiting_since = now if waiting_since is None else waiting_since
                    if now - waiting_since <= self.answer_wait:
                        self._receive(min(self.answer_wait - (now - waiting_since), 2e-4))
                        continue
                    self.answer_timeouts += 1
                waiting_since = None
                self._tick(now, deadline)
                next_tick = max(next_tick + period, now) if lockstep else next_tick + period
                if time.perf_counter() >= next_tick:
                    # Behind (catching up, or a tick longer than the period): take the frames
                    # that came meanwhile before the next tick, as an RX interrupt would, so a
                    # late node still hears BENCH_CONTROL and answers — late, and measured as
                    # such — instead of never. (Lockstep is unchanged: the plant's gate decides
                    # which answers a tick uses, not when other frames were read.)
                    self._receive(0.0)
                continue
            self._receive(min(next_tick, next_hb) - now)
        self.heartbeat()

    def _tick(self, now: float, deadline: float) -> None:
        # Timing counts the ticks of the run (RUNNING), not the idle ones before the start.
        running = self.node.state == RUNNING
        lateness = now - deadline
        if running and lateness > LATE_FRACTION * self.node.period:
            self.node.late_ticks += 1
        start = time.perf_counter()
        self.node.on_tick(now)
        if self.slow_tick:
            while time.perf_counter() - start < self.slow_tick:
                pass
        if running:
            self.timing.record_tick(lateness, time.perf_counter() - start)
        self.receiver.check_timeouts(time.perf_counter())
