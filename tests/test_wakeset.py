"""A node wakes only for the frames that drive its work (:attr:`Node.wakes`, a split bus).

On the embedded bus (udp_loopback, kernel receive time stamps) a node's held frames wait in
their own socket: a runtime that waits is not woken by them, takes them at its next wake-up in
bus order, each at the time it was received; a gated tick waiting for answers wakes for them.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import can
import pytest

from hil.config import load
from hil.contract.codec import Codec, load_database
from hil.runtime.clock import LockstepClock, RealTimeClock, VirtualClock
from hil.runtime.driver import RuntimeGroup
from hil.runtime.node import RUNNING, Node, Runtime, held_rx
from hil.transport.connect import embedded_bus, open_bus, split_off

DB = load_database()
CODEC = Codec(DB)
#: How long the test keeps a held frame waiting before its trigger: long against a wake-up.
HOLD = 0.2


class Reader(Node):
    """Records every frame it is handed; only PLANT_STATE wakes it. Named RUNNER: no heartbeat
    (so nothing but a frame, or the end of the run, can wake its runtime)."""

    name = "RUNNER"
    rx = ("ECU_STATUS", "GAP_CMD", "PLANT_STATE")
    wakes = ("PLANT_STATE",)
    periodic = False

    def __init__(self, period: float = 1e-3) -> None:
        super().__init__(period)
        self.state = RUNNING
        self.seen: list[tuple[str, int, float]] = []

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        self.seen.append((name, int(values["TICK"]), now))


class GatedReader(Reader):
    """A gated node (as the plant): tick i + 1 needs ECU_STATUS i, which does not wake it."""

    rx = (*Reader.rx, "BENCH_CONTROL")
    wakes = ("BENCH_CONTROL",)
    periodic = True

    def __init__(self) -> None:
        super().__init__()
        self.ticks = 0

    def on_tick(self, now: float) -> None:
        self.ticks += 1

    def ready(self) -> bool:
        return self.ticks == 0 or any(n == "ECU_STATUS" and k == self.ticks - 1
                                      for n, k, _ in self.seen)


def ids(names: Iterable[str]) -> list[int]:
    return [CODEC.message(n).frame_id for n in names]


@pytest.fixture
def spec():
    """A fresh embedded bus, by its spec."""
    with embedded_bus() as bus:
        yield bus.spec


@pytest.fixture
def bench(spec):
    """``(split(node), sender)`` on the fresh embedded bus; everything opened is shut down."""
    cfg_bus = load().bus
    opened = []

    def split(node: Node) -> tuple[can.BusABC, can.BusABC | None]:
        wake = open_bus(spec, cfg_bus, receive_ids=ids(node.rx))
        held = held_rx(node)
        pair = wake, split_off(wake, spec, cfg_bus, ids(n for n in node.rx if n not in held),
                               ids(held))
        opened.extend(b for b in pair if b is not None)
        return pair
    sender = open_bus(spec, cfg_bus)
    opened.append(sender)
    yield split, sender
    for b in opened:
        b.shutdown()


def send(bus, name: str, tick: int) -> None:
    bus.send(CODEC.encode(name, {**CODEC.initial_values(name), "TICK": tick}))


def test_the_split_follows_wakes():
    assert held_rx(Reader()) == ("ECU_STATUS", "GAP_CMD")
    assert held_rx(GatedReader()) == ("ECU_STATUS", "GAP_CMD", "PLANT_STATE")
    plain = Reader()
    plain.wakes = None
    assert held_rx(plain) == ()


def test_a_held_frame_does_not_wake_a_waiting_runtime_and_comes_before_its_trigger(bench):
    """Runtime.run waits; ECU_STATUS and GAP_CMD arrive and it does not run; PLANT_STATE comes
    HOLD later and the node is handed all three in bus order, each at its receive time."""
    split, sender = bench
    node = Reader()
    wake, held = split(node)
    assert held is not None
    rt = Runtime(node, wake, CODEC, RealTimeClock(), held=held)
    runner = threading.Thread(target=rt.run, kwargs={"max_seconds": 30.0})
    runner.start()
    try:
        time.sleep(0.05)            # the runtime is in its wait
        send(sender, "ECU_STATUS", 7)
        send(sender, "GAP_CMD", 7)
        time.sleep(HOLD)
        assert node.seen == []      # delivered to its held socket, but it did not wake
        assert select.select([held.fileno()], [], [], 0)[0]
        send(sender, "PLANT_STATE", 8)
        end = time.monotonic() + 10.0
        while len(node.seen) < 3 and time.monotonic() < end:
            time.sleep(0.01)
    finally:
        rt.stop()
        send(sender, "PLANT_STATE", 9)      # wakes it to see the stop
        runner.join(10.0)
    assert not runner.is_alive()
    assert [(n, k) for n, k, _ in node.seen[:3]] == [("ECU_STATUS", 7), ("GAP_CMD", 7),
                                                      ("PLANT_STATE", 8)]
    (_, _, t_status), (_, _, t_cmd), (_, _, t_state) = node.seen[:3]
    assert t_status <= t_cmd < t_state
    assert t_state - t_cmd >= HOLD * 0.9     # received when they came, not when they were read


def test_held_and_waking_frames_interleave_in_bus_order(bench, spec):
    split, sender = bench
    node = Reader()
    wake, held = split(node)
    rt = Runtime(node, wake, CODEC, RealTimeClock(), held=held)
    order = [("ECU_STATUS", 1), ("PLANT_STATE", 2), ("GAP_CMD", 3), ("ECU_STATUS", 4),
             ("PLANT_STATE", 5), ("GAP_CMD", 6)]
    observer = open_bus(spec, load().bus)
    try:
        for name, tick in order:
            send(sender, name, tick)
        # The loopback's multicast delivery clones a frame to every member socket in one pass,
        # but on a loaded machine that pass may run in ksoftirqd long after the send, and a frame
        # sent from the other CPU may overtake one still waiting there (seen once beside a CPU
        # hog: PLANT_STATE 2 handed over before ECU_STATUS 1). Once a member that reads every
        # frame has all six, each handle has its own.
        seen, end = 0, time.monotonic() + 5.0
        while seen < len(order) and time.monotonic() < end:
            seen += observer.recv(0.1) is not None
    finally:
        observer.shutdown()
    assert seen == len(order)
    rt.step(rt.clock.now())
    assert [(n, k) for n, k, _ in node.seen] == order
    times = [t for _, _, t in node.seen]
    assert times == sorted(times)


class Scripted(can.BusABC):
    """A bus that hands out the frames put in :attr:`frames`; ``on_empty`` runs once, the first
    time a read finds none (a frame that comes in just then). Its descriptor never fires."""

    def __init__(self) -> None:
        self.frames: deque[can.Message] = deque()
        self.on_empty: Callable[[], None] | None = None
        self._pair = socket.socketpair()
        super().__init__(channel="scripted")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def fileno(self) -> int:
        return self._pair[0].fileno()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.frames:
            return self.frames.popleft(), True
        if self.on_empty is not None:
            hook, self.on_empty = self.on_empty, None
            hook()
        return None, True

    def shutdown(self) -> None:
        super().shutdown()
        for s in self._pair:
            s.close()


def stamped(name: str, tick: int, at: float) -> can.Message:
    msg = CODEC.encode(name, {**CODEC.initial_values(name), "TICK": tick})
    msg.timestamp = at
    return msg


def test_a_waking_frame_that_comes_while_held_frames_are_read_still_goes_first():
    """The waking socket is found empty; then PLANT_STATE comes in, and the GAP_CMD answering it
    right after, before the runtime reads its held socket: the node gets PLANT_STATE first."""
    wake, held = Scripted(), Scripted()

    def arrive() -> None:
        t = time.time()
        wake.frames.append(stamped("PLANT_STATE", 1, t))
        held.frames.append(stamped("GAP_CMD", 1, t + 1e-6))
    wake.on_empty = arrive
    node = Reader()
    rt = Runtime(node, wake, CODEC, RealTimeClock(), held=held)
    try:
        rt.step(rt.clock.now())
    finally:
        wake.shutdown()
        held.shutdown()
    assert [(n, k) for n, k, _ in node.seen] == [("PLANT_STATE", 1), ("GAP_CMD", 1)]


def test_a_held_frame_stamped_at_the_very_moment_of_the_look_is_handed_over():
    """On a clock that stands still (virtual time) a held frame received at the current time,
    with no waking frame, is taken at the step; it used to wait for a later look forever."""
    wake, held = Scripted(), Scripted()
    clock = VirtualClock(5.0)
    held.frames.append(stamped("GAP_CMD", 3, clock.timestamp()))
    node = Reader()
    rt = Runtime(node, wake, CODEC, clock, held=held)
    done = threading.Event()
    stepper = threading.Thread(target=lambda: (rt.step(clock.now()), done.set()), daemon=True)
    try:
        stepper.start()
        assert done.wait(5.0), "the step never returned"
    finally:
        wake.shutdown()
        held.shutdown()
    assert [(n, k) for n, k, _ in node.seen] == [("GAP_CMD", 3)]


def test_a_group_waits_on_the_waking_descriptor_only(bench):
    """RuntimeGroup on the wall clock: a held frame sent from a thread does not step the runtime;
    the trigger HOLD later does, and the node gets both. (Its tick, 10 s away, is the group's
    deadline.)"""
    split, sender = bench
    node = Reader(period=10.0)
    node.periodic = True
    wake, held = split(node)
    rt = Runtime(node, wake, CODEC, RealTimeClock(), held=held)
    group = RuntimeGroup(rt.clock, [rt])
    stepped: list[float] = []
    step = rt.step

    def counted(now: float) -> float:
        stepped.append(now)
        return step(now)
    rt.step = counted
    group.run(until=lambda: True, max_time=rt.clock.now() + 1.0)     # started, settled
    before = len(stepped)

    def outside() -> None:
        send(sender, "ECU_STATUS", 1)
        time.sleep(HOLD)
        send(sender, "PLANT_STATE", 2)
    t = threading.Thread(target=outside)
    t0 = rt.clock.now()
    t.start()
    group.run(until=lambda: len(node.seen) == 2, max_time=t0 + 30.0)
    t.join()
    assert [(n, k) for n, k, _ in node.seen] == [("ECU_STATUS", 1), ("PLANT_STATE", 2)]
    assert min(stepped[before:]) - t0 >= HOLD * 0.9     # not stepped before the trigger


def test_a_gated_tick_waiting_for_its_answer_wakes_for_a_held_frame(bench):
    """Lockstep: the gated node's tick 1 waits for ECU_STATUS 0, which it holds: while it waits,
    its runtime waits on the held descriptor too, and the answer releases the tick."""
    split, sender = bench
    node = GatedReader()
    wake, held = split(node)
    rt = Runtime(node, wake, CODEC, LockstepClock(), answer_wait=30.0, tick_gated=True, held=held)
    rt.step(rt.clock.now())                 # tick 0 (nothing to wait for)
    assert node.ticks == 1
    rt.step(rt.clock.now())                 # tick 1 waits for ECU_STATUS 0
    assert node.ticks == 1
    assert rt.filenos() == [wake.fileno(), held.fileno()]
    send(sender, "ECU_STATUS", 0)
    assert select.select(rt.filenos(), [], [], 10.0)[0] == [held.fileno()]
    rt.step(rt.clock.now())
    assert node.ticks == 2 and rt.answer_timeouts == 0
    assert rt.filenos()[:1] == [wake.fileno()]


def test_where_a_second_handle_is_not_known_safe_one_handle_takes_everything():
    """The in-process bus (as any interface but udp_loopback and socketcan), or a wrapper that
    hides the descriptor: no held handle, the one handle keeps receiving the held messages."""
    cfg_bus = load().bus
    spec = "inprocess:wakeset-fallback"
    bus = open_bus(spec, cfg_bus, receive_ids=ids(["PLANT_STATE", "GAP_CMD"]))
    other = open_bus(spec, cfg_bus)
    try:
        assert split_off(bus, spec, cfg_bus, ids(["PLANT_STATE"]), ids(["GAP_CMD"])) is None
        send(other, "GAP_CMD", 3)
        msg = bus.recv(1.0)
        assert msg is not None and msg.arbitration_id == CODEC.message("GAP_CMD").frame_id
    finally:
        bus.shutdown()
        other.shutdown()
    with embedded_bus() as embedded:
        hidden = Hidden(open_bus(embedded.spec, cfg_bus))
        try:
            assert split_off(hidden, embedded.spec, cfg_bus, ids(["PLANT_STATE"]),
                             ids(["GAP_CMD"])) is None
        finally:
            hidden.shutdown()


class Hidden(can.BusABC):
    """A wrapper without ``fileno``."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        super().__init__(channel="hidden")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.bus.recv(timeout), True

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()


def test_a_split_needs_a_waking_message(bench):
    split, sender = bench
    with pytest.raises(ValueError):
        split_off(sender, "udp_loopback:239.74.163.2:1", load().bus, [], ids(["GAP_CMD"]))
