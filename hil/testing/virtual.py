"""The bench in one process in virtual time: the adapter the test bench drives today.

This is the one place that knows how nodes are scheduled; when the runtime's single scheduler
with an injected clock lands, :func:`drive` becomes a call into it and nothing else changes.

:class:`VirtualNetwork` is an in-process CAN segment; :class:`VirtualBus` (a ``can.BusABC``) is
one node's port on it, so a :class:`~hil.bench.faults.FaultyBus` wraps it like any bus. Every
frame is timestamped with the bench time, delivered to every other port in the order sent, and
passed to the observers (``taps``) exactly once, as a bus logger would see it.

Each node runs under a :class:`~hil.runtime.node.Runtime` used through its public parts only —
the send binding, the receiver and :meth:`~hil.runtime.node.Runtime.heartbeat` — while
:func:`drive` plays its loop: plant tick k at t = k * tick, then every frame until the bus is
quiet (the ECU answers within the tick, as lockstep does), each node's timer, and the
heartbeats at their DBC cycle.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can

from hil.contract.codec import Codec
from hil.runtime.node import Node, Runtime

Tap = Callable[[can.Message, float], None]   # (frame stamped with bench time, its sender's stamp)
OUTSIDE = None   # the sender of frames that came in over the uplink


class VirtualNetwork:
    """One CAN segment: the ports attached to it, the bench time, optionally a real bus.

    ``clock`` gives the bench time (default: :attr:`now`, set by the driver); with ``uplink``
    (any ``can.BusABC``) every local frame also goes out on it and :meth:`pull` brings its frames
    in, so in-process bench nodes share a bus with an ECU elsewhere."""

    def __init__(self, clock: Callable[[], float] | None = None,
                 uplink: can.BusABC | None = None) -> None:
        self.now = 0.0
        self._clock = clock
        self.uplink = uplink
        self.ports: list[VirtualBus] = []
        self.taps: list[Tap] = []
        self._wire: deque[tuple[VirtualBus | None, can.Message, float]] = deque()

    def port(self, name: str) -> VirtualBus:
        bus = VirtualBus(self, name)
        self.ports.append(bus)
        return bus

    def clock(self) -> float:
        return self._clock() if self._clock is not None else self.now

    def put(self, sender: VirtualBus | None, msg: can.Message) -> None:
        wall = msg.timestamp
        msg = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                          is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, data=msg.data,
                          dlc=len(msg.data), timestamp=self.clock(),
                          channel=sender.name if sender is not None else None)
        self._wire.append((sender, msg, wall))

    def deliver(self) -> bool:
        """Move every frame on the wire to the other ports' inboxes (and out on the uplink);
        False if there was none."""
        moved = bool(self._wire)
        while self._wire:
            sender, msg, wall = self._wire.popleft()
            for tap in self.taps:
                tap(msg, wall)
            if self.uplink is not None and sender is not OUTSIDE:
                self.uplink.send(can.Message(
                    arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                    is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, data=msg.data,
                    timestamp=time.time()))
            for port in self.ports:
                if port is not sender:
                    port.inbox.append(msg)
        return moved

    def pull(self, timeout: float) -> int:
        """Frames from the uplink onto the wire: waits up to ``timeout`` for the first."""
        n = 0
        msg = self.uplink.recv(max(timeout, 0.0)) if self.uplink is not None else None
        while msg is not None:
            self.put(OUTSIDE, msg)
            n += 1
            msg = self.uplink.recv(0.0)
        return n


class VirtualBus(can.BusABC):
    """A node's port on a :class:`VirtualNetwork`."""

    def __init__(self, network: VirtualNetwork, name: str, **kwargs: Any) -> None:
        self.network, self.name = network, name
        self.inbox: deque[can.Message] = deque()
        super().__init__(channel=name, **kwargs)
        self.channel_info = f"virtual:{name}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.network.put(self, msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.inbox.popleft() if self.inbox else None), False


@dataclass
class Station:
    """A node on the network: its runtime (send, receiver, heartbeat) and its bus."""

    node: Node
    bus: can.BusABC
    runtime: Runtime
    paused: bool = False
    killed: bool = False
    next_heartbeat: float = 0.0
    heartbeat_period: float = field(default=0.1)

    def receive(self, now: float) -> None:
        msg = self.bus.recv(0.0)
        while msg is not None:
            if not (self.paused or self.killed):
                name = self.runtime.receiver.update(msg, now)
                if name is not None:
                    self.node.on_frame(name, self.runtime.receiver.values(name), now)
            msg = self.bus.recv(0.0)

    @property
    def alive(self) -> bool:
        return not (self.paused or self.killed)

    def pause(self) -> None:
        self.paused = True

    def resume(self) -> None:
        self.paused = False

    def kill(self) -> None:
        self.killed = True


def station(node: Node, bus: can.BusABC, codec: Codec) -> Station:
    rt = Runtime(node, bus, codec, clock="lockstep")
    return Station(node, bus, rt,
                   heartbeat_period=codec.cycle_time(f"HEARTBEAT_{node.name}") or 0.1)


def settle(network: VirtualNetwork, stations: list[Station], rounds: int = 1000) -> None:
    """Deliver frames until the bus is quiet: each node's handlers run on what reached it, and
    what they send goes round again (fault wrappers are polled first)."""
    for _ in range(rounds):
        for st in stations:
            poll = getattr(st.bus, "poll", None)
            if poll is not None:
                poll()
        if not network.deliver():
            return
        now = network.clock()
        for st in stations:
            st.receive(now)


def tick_all(network: VirtualNetwork, stations: list[Station]) -> None:
    """The heartbeats that are due, then every live node's timer, at the bench time."""
    now = network.clock()
    for st in stations:
        if st.alive and now >= st.next_heartbeat:
            st.runtime.heartbeat()
            st.next_heartbeat += st.heartbeat_period
    for st in stations:
        if st.alive:
            st.node.on_tick(now)


def drive(network: VirtualNetwork, stations: list[Station], clock_node: Node, n_ticks: int,
          before_tick: Callable[[int], None] | None = None) -> None:
    """Run ``n_ticks`` of ``clock_node`` (the plant) in virtual time; see the module doc.

    ``before_tick(k)`` runs at t = k * tick before anything else of that tick (the runner's
    part: scenario control, fault timeline)."""
    period = clock_node.period
    for k in range(n_ticks):
        network.now = k * period
        if before_tick is not None:
            before_tick(k)
        tick_all(network, stations)
        settle(network, stations)
        if clock_node.finished():
            break
