"""A bench node and the one scheduler that runs it on a bus, on any clock.

A node is a plain class with two handlers, :meth:`Node.on_frame` and :meth:`Node.on_tick`, and a
:attr:`Node.send` given to it; nothing else knows its internals. :class:`Runtime` owns the bus,
the codec and the receiver, and schedules everything cyclic of one node — its tick and its
heartbeat — against absolute deadlines (no thread per message). It advances by
:meth:`Runtime.step` ``(now) -> next deadline`` and takes the time from the clock it is given
(:mod:`hil.runtime.clock`), never from the wall: :meth:`Runtime.run` drives it in real time (one
process, one node), :class:`hil.runtime.driver.RuntimeGroup` drives several in one thread on any clock.

* Real-time deadlines: tick k is due at t0 + k * period. A late tick runs as soon as possible and
  the following ones run back-to-back until the node has caught up (the frames received meanwhile
  are taken between two catch-up ticks, as an RX interrupt would), so the node's time advances by
  exactly one period per tick; a tick that starts more than half a period after its deadline is
  counted as late.
* Lockstep (:class:`hil.runtime.clock.LockstepClock`): a gated node's tick is due as soon as
  :meth:`Node.ready` says the answers it needs have arrived.
* Wake-ups: a node names the rx messages that drive its work (:attr:`Node.wakes`); on a split bus
  (``held``: a second receive handle with the other rx messages, see
  :func:`hil.transport.connect.split_off`) the runtime waits only on the first handle, and takes
  the held frames at its next wake-up — a waking frame, its tick, its heartbeat — in bus order: the
  frames held before a waking frame are handed to the node before it, the later ones after it. On
  a split bus every frame's receive time is its kernel time stamp (mapped on the clock), so a
  frame taken late still counts as received when it came. A gated tick waiting for its answers
  waits on both handles (the answers are what it waits for). A wake-up of a process costs far more
  CPU on a small machine than the frame it reads (cold caches, IPIs, timer programming).

In both, a gated node (the plant) waits at most ``answer_wait`` past the moment its tick could
first run for those answers, then ticks without them (``answer_timeouts``): in real time the bench
thus equals the lockstep run whenever no wait expired, and after a stall of the machine it catches
up as fast as the answers come. In lockstep a wait that expires is a finding, not a pace to keep:
after ``expired_max`` of them (``bench.lockstep_expired_max``) the gated node ends at once in
FAULT, its :attr:`Node.fault` naming the messages, their senders and the ticks that went
unanswered (:func:`unanswered`).
"""

from __future__ import annotations

import errno
import math
import os
import select
from collections import deque
from collections.abc import Callable
from typing import Any, ClassVar

import can
import numpy as np

from hil import __version__
from hil.contract.codec import STRICT, Codec, Receiver, RxPolicy
from hil.contract.enums import Command, NodeState
from hil.runtime.clock import Clock, wall_clock
from hil.runtime.timing import LATE_FRACTION, Series, TimingStats
from hil.transport import bus_fileno, drain

# Heartbeat STATE values, by their DBC labels.
INIT, READY, RUNNING, STOPPED, FAULT = (NodeState.INIT, NodeState.READY, NodeState.RUNNING,
                                        NodeState.STOPPED, NodeState.FAULT)

Send = Callable[[str, dict[str, Any]], None]
Transmit = Callable[[can.Message], None]


#: A send refused for a full transmit queue is tried this many times more, this far apart [s]:
#: a 64-byte CAN FD frame takes ~0.15 ms at 1/5 Mbit/s, so the queue has room again within it.
TX_FULL_RETRIES, TX_FULL_BACKOFF = 3, 2e-4


class Node:
    """Base of every bench node: override the handlers you need."""

    name: ClassVar[str]            # DBC node name: PLANT, CONTROLLER, ECU
    rx: ClassVar[tuple[str, ...]]  # DBC messages this node receives
    rx_policy: RxPolicy = STRICT  # what its receiver drops (the E2E rule; defects relax it)
    #: False: the node only reacts to frames (:meth:`on_tick` does nothing), so its runtime
    #: schedules no tick: a wake-up every period that would only do bookkeeping costs a process
    #: switch and a cold cache each time. Its heartbeat and frames run as before.
    periodic: ClassVar[bool] = True
    #: The messages of :attr:`rx` whose arrival drives work of the node: on a split bus only they
    #: wake it, the others wait for its next wake-up (see the module doc). None: all of them.
    wakes: ClassVar[tuple[str, ...] | None] = None

    def __init__(self, period: float) -> None:
        self.period = period
        self.state = INIT
        self.late_ticks = 0
        #: Why the node ended in FAULT, in one line (None: it did not say).
        self.fault: str | None = None
        self.send: Send = _unbound
        #: The reception counts of the node's receiver (:meth:`Receiver.stats`), given to it by
        #: its runtime as :attr:`send` is: what a node reports of its own reception.
        self.receive_stats: Callable[[], dict[str, Any]] = dict
        #: A frame as it is, already encoded (a replayed log's frames, :mod:`hil.testing.replay`);
        #: every other node sends by name with :attr:`send`.
        self.transmit: Transmit = _unbound_frame

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        """A valid, fresh frame of one of :attr:`rx` arrived."""

    def on_tick(self, now: float) -> None:
        """The node's periodic task."""

    def ready(self) -> bool:
        """Lockstep gate: True when the inputs the next tick needs have arrived."""
        return True

    def missing(self) -> tuple[int, tuple[str, ...]]:
        """Lockstep gate, when :meth:`ready` is False: ``(the tick whose answers the next tick
        waits for, the messages answering it that are not in)``."""
        return -1, ()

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


def unanswered(expired: list[tuple[int, tuple[str, ...]]], codec: Codec, wait: float) -> str:
    """One line for a gated node that gave up in lockstep: each message that did not come, its
    sender (the DBC's) and the ticks it did not answer, from ``expired`` (:meth:`Node.missing` at
    each expired wait)."""
    ticks: dict[str, list[int]] = {}
    for tick, names in expired:
        for name in names:
            ticks.setdefault(name, []).append(tick)
    said = []
    for name, ks in ticks.items():
        senders = codec.message(name).senders
        said.append(f"no {name} from {'/'.join(senders) or 'any node'} answering tick"
                    f"{'s' if len(ks) > 1 else ''} {', '.join(map(str, ks))}")
    return (f"lockstep: {len(expired)} answer waits of {wait:g} s expired ({'; '.join(said)}): "
            "the run ends (bench.lockstep_expired_max)")


def held_rx(node: Node) -> tuple[str, ...]:
    """The messages of ``node.rx`` that do not wake it (:attr:`Node.wakes`)."""
    return () if node.wakes is None else tuple(n for n in node.rx if n not in node.wakes)


def _unbound(name: str, values: dict[str, Any]) -> None:
    raise RuntimeError(f"node is not bound to a runtime: cannot send {name}")


def _unbound_frame(msg: can.Message) -> None:
    raise RuntimeError(f"node is not bound to a runtime: cannot send frame {msg.arbitration_id:#x}")


def version_parts() -> tuple[int, int]:
    major, minor = __version__.split(".")[:2]
    return int(major), int(minor)


class Runtime:
    """Runs one node on one bus, on ``clock`` (a :mod:`hil.runtime.clock` clock or its name; real
    time by default).

    ``held``: the second receive handle of a split bus (the node's rx messages that do not wake
    it); ``bus`` then receives only the waking ones, and both must have a file descriptor and
    kernel receive time stamps in epoch seconds (:func:`hil.transport.connect.split_off` makes
    such a pair, or no ``held`` where it cannot). Without it every frame wakes the node.
    """

    def __init__(self, node: Node, bus: can.BusABC, codec: Codec, clock: Clock | str = "realtime",
                 answer_wait: float = 0.5, log: Callable[[can.Message], None] | None = None,
                 tick_gated: bool = False, capacity: int = 4096,
                 held: can.BusABC | None = None, expired_max: int | None = None) -> None:
        self.node, self.bus, self.codec = node, bus, codec
        self.held = held
        self._fd = bus_fileno(bus)
        self._held_fd = None if held is None else bus_fileno(held)
        if held is not None and (self._fd is None or self._held_fd is None):
            raise ValueError("a split bus needs a file descriptor on both of its handles")
        self._held: deque[can.Message] = deque()   # read from ``held``, not yet handed over
        #: The time of this node; a bus wrapper that needs it calls ``runtime.clock.now()``.
        #: Given by name (``"realtime"``, ``"lockstep"``: ``--clock``) it is the wall clock.
        self.clock: Clock = wall_clock(clock) if isinstance(clock, str) else clock
        self.answer_wait = answer_wait
        self.tick_gated = tick_gated
        self.receiver = Receiver(codec, list(node.rx), policy=node.rx_policy)
        #: Ticks the per-tick records (timing, traced sends) are reserved for (:class:`Series`).
        self.capacity = capacity
        self.timing = TimingStats(node.period, capacity)
        self.answer_timeouts = 0
        #: Lockstep: expired waits after which the gated node gives up (None: it never does).
        self.expired_max = expired_max
        #: Lockstep: :meth:`Node.missing` at each expired wait.
        self.expired: list[tuple[int, tuple[str, ...]]] = []
        self.tx_frames = 0
        self.tx_full = 0            #: sends refused by a full transmit queue (ENOBUFS), tried again
        self.tx_full_dropped = 0    #: frames given up after TX_FULL_RETRIES refusals
        self._log = log
        self._running = True
        hb_name = f"HEARTBEAT_{node.name}"
        # A node without a heartbeat in the DBC (the runner) sends none.
        self._hb_name = hb_name if hb_name in codec.names else None
        self.hb_period = codec.cycle_time(hb_name) if self._hb_name else math.inf
        node.send = self._send
        node.receive_stats = self.receiver.stats
        node.transmit = self._send_frame
        #: Fault injection (``--slow-tick-us``): each tick takes at least this long (on the wall
        #: clock a busy wait; on the virtual clock the time it takes).
        self.slow_tick = 0.0
        #: Called with the node's time just before each of its ticks: a bench on a bus applies the
        #: node faults there, so that they take effect exactly at a tick (not at whatever round
        #: of its driver an answer from outside happened to come in).
        self.before_tick: Callable[[float], None] | None = None
        self._sent: dict[str, tuple[Series, Series]] = {}
        self._next_tick: float | None = None    # None: not started (the first step starts it)
        self._next_hb = 0.0
        self._wait_until: float | None = None   # a gated tick waiting for its answers, until then

    def trace_sends(self, name: str) -> None:
        """Record ``(TICK, clock.now())`` of every ``name`` frame, taken just before it goes to
        the bus (:meth:`sent`): the send side of a latency measured at the frame."""
        self._sent[name] = (Series(self.capacity), Series(self.capacity))

    def sent(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(ticks, times)`` recorded for a message given to :meth:`trace_sends`."""
        ticks, times = self._sent[name]
        return ticks.values, times.values

    def stop(self) -> None:
        self._running = False

    def done(self) -> bool:
        """True once the node has finished or :meth:`stop` was called."""
        return not self._running or self.node.finished()

    def _send(self, name: str, values: dict[str, Any]) -> None:
        msg = self.codec.encode(name, values)
        trace = self._sent.get(name)
        if trace is not None:
            trace[0].add(values["TICK"])
            trace[1].add(self.clock.now())
        self._send_frame(msg)

    def _send_frame(self, msg: can.Message) -> None:
        """``msg`` to the bus as it is, stamped on the node's clock, counted and logged."""
        msg.timestamp = self.clock.timestamp()
        if not self._send_retrying(msg):
            return
        self.tx_frames += 1
        if self._log is not None:
            self._log(msg)

    def _send_retrying(self, msg: can.Message) -> bool:
        """Send ``msg``; a full transmit queue (ENOBUFS: the link's queue holds frames the bus has
        not yet carried) is tried again ``TX_FULL_RETRIES`` times, ``TX_FULL_BACKOFF`` apart on
        the node's clock, then the frame is dropped and counted (``tx_full_dropped``): its
        receivers see the counter gap. Any other send failure is the bus's and is raised."""
        for attempt in range(TX_FULL_RETRIES + 1):
            try:
                self.bus.send(msg)
                return True
            except can.CanOperationError as exc:
                if exc.error_code != errno.ENOBUFS:
                    raise
                self.tx_full += 1
                if attempt < TX_FULL_RETRIES:
                    self.clock.spend(TX_FULL_BACKOFF, self.clock.now())
        self.tx_full_dropped += 1
        return False

    def heartbeat(self) -> None:
        if self._hb_name is None:
            return
        stats = self.receiver.stats()
        major, minor = version_parts()
        self._send(self._hb_name, {
            "STATE": self.node.state, "VERSION_MAJOR": major, "VERSION_MINOR": minor,
            "E2E_ERRORS": min(stats["e2e_errors"], 65535),
            "LOST_FRAMES": min(stats["lost"], 65535),
            "LATE_TICKS": min(self.node.late_ticks, 65535)})

    def filenos(self) -> list[int | None]:
        """The descriptors whose frames wake this runtime now (None: a bus without one): its
        bus's, and on a split bus the held handle's too while a gated tick waits for answers."""
        if self._held_fd is not None and self._wait_until is not None:
            return [self._fd, self._held_fd]
        return [self._fd]

    def discard(self) -> None:
        """Drop every frame received and not yet handled (a node that did not run meanwhile)."""
        self._held.clear()
        for bus in (self.bus, self.held):
            if bus is not None:
                drain(bus)

    def frame(self, msg: can.Message | None) -> None:
        """One frame from the bus (None: nothing came), handed to the node if it is accepted."""
        if msg is None:
            return
        now = self.clock.now()
        if self.held is not None:     # received at its kernel time stamp (epoch, as timestamp())
            now -= max(0.0, self.clock.timestamp() - msg.timestamp)
        if self._log is not None:
            self._log(msg)
        name = self.receiver.update(msg, now)
        if name is not None:
            self.node.on_frame(name, self.receiver.values(name), now)

    def _drain(self) -> None:
        if self.held is None:
            msg = self.bus.recv(timeout=0.0)
            while msg is not None:
                self.frame(msg)
                msg = self.bus.recv(timeout=0.0)
            return
        # Held frames go to the node up to the next waking frame: up to one read, or, when none
        # was there, up to the moment the bus was looked at (a waking frame that came in after
        # it, while the held ones were read, is later than that; one stamped at that very moment
        # goes too: on a clock that stands still, the virtual one, it would wait forever).
        while True:
            looked = self.clock.timestamp()
            msg = self.bus.recv(timeout=0.0)
            # Read after the waking frame: every held frame received before it is in by now.
            held = self.held.recv(timeout=0.0)
            while held is not None:
                self._held.append(held)
                held = self.held.recv(timeout=0.0)
            while self._held and (self._held[0].timestamp <= looked if msg is None
                                  else self._held[0].timestamp < msg.timestamp):
                self.frame(self._held.popleft())
            if msg is not None:
                self.frame(msg)
            elif not self._held:
                return

    def step(self, now: float) -> float:
        """Everything due at ``now``: the frames received so far, the heartbeat, at most one tick.

        Returns the time the runtime wants to be stepped again (frames arriving earlier: step it
        then too); a value <= ``now`` means at once (behind: a catch-up tick is due).
        """
        node, period = self.node, self.node.period
        if self._next_tick is None:      # started now: tick 1 one period from here
            ticks = node.periodic or self.slow_tick > 0   # a slow tick injected is a tick
            self._next_tick, self._next_hb = (now + period) if ticks else math.inf, now
        self._drain()
        if now >= self._next_hb:
            self.receiver.check_timeouts(now)   # a node without ticks checks them here too
            self.heartbeat()
            self._next_hb += self.hb_period * (1 + int((now - self._next_hb) / self.hb_period))
        gated = self.tick_gated and node.state == RUNNING
        lockstep = gated and self.clock.lockstep
        if not (lockstep or now >= self._next_tick):
            return min(self._next_tick, self._next_hb)
        if gated and not node.ready():
            # The wait is bounded from when the tick could first run, so that ticks caught up
            # after a stall still wait for their answers.
            if self._wait_until is None:
                self._wait_until = now + self.answer_wait
            if now < self._wait_until:
                return min(self._wait_until, self._next_hb)
            self.answer_timeouts += 1
            if lockstep:
                self.expired.append(node.missing())
                if self.expired_max is not None and len(self.expired) >= self.expired_max:
                    node.state, node.fault = FAULT, unanswered(self.expired, self.codec, self.answer_wait)
                    self._wait_until = None
                    self._running = False
                    self.heartbeat()          # FAULT on the bus at once
                    return now
        self._wait_until = None
        self._tick(now, now if lockstep else self._next_tick)
        self._next_tick = max(self._next_tick + period, now) if lockstep else self._next_tick + period
        return now if lockstep else min(self._next_tick, self._next_hb)

    def run(self, max_seconds: float | None = None, parent: int | None = None) -> None:
        """Drive :meth:`step` on this runtime's (wall) clock until the node has finished, ``stop()``
        is called or ``max_seconds`` have passed; frames wake it between deadlines. With
        ``parent`` (a pid), it ends once that process is gone (checked every heartbeat period)."""
        clock = self.clock
        t0 = next_check = clock.now()
        end = math.inf if max_seconds is None else t0 + max_seconds
        while not self.done():
            now = clock.now()
            if now > end:
                break
            if now >= next_check:
                if parent is not None and os.getppid() != parent:
                    break
                next_check = now + self.hb_period
            wait = min(self.step(now), end) - clock.now()
            if wait > 0 and self.held is None:
                self.frame(self.bus.recv(timeout=wait))
            elif wait > 0:
                select.select(self.filenos(), [], [], None if math.isinf(wait) else wait)
        self.heartbeat()

    def _tick(self, now: float, deadline: float) -> None:
        # Timing counts the ticks of the run (RUNNING), not the idle ones before the start.
        running = self.node.state == RUNNING
        lateness = now - deadline
        if running and lateness > LATE_FRACTION * self.node.period:
            self.node.late_ticks += 1
        if self.before_tick is not None:
            self.before_tick(now)
            if not self._running:      # killed at this tick: it does not run
                return
        start = self.clock.now()
        self.node.on_tick(now)
        if self.slow_tick:
            self.clock.spend(self.slow_tick, start)
        end = self.clock.now()
        if running:
            self.timing.record_tick(lateness, end - start)
        self.receiver.check_timeouts(end)
