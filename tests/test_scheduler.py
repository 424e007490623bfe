"""The scheduler, deterministically: runtimes on a virtual clock, the in-process bus.

Every expected value is derived here from the scenario (the deadlines, the stall, the waits); the
runs take milliseconds of test time. A tick i of a node started at t = 0 is due at (i + 1) * P.
"""

from __future__ import annotations

import itertools
from typing import Any

import can
import numpy as np
import pytest

from hil.config import load
from hil.contract.codec import Codec, load_database
from hil.runtime.clock import VirtualClock
from hil.runtime.node import FAULT, RUNNING, Node, Runtime
from hil.runtime.timing import LATE_FRACTION, TimingSummary, percentiles, stall_accounting
from hil.runtime.virtual import VirtualBench
from hil.studies.mil import SingleProcessBench
from hil.transport.inprocess import InProcessBus

P = 1e-3            # the gated node's period
ECHO_PERIOD = P / 4
WAIT = 3.25e-3      # the bounded wait for an answer
DB = load_database()
_channels = itertools.count()


class Pinger(Node):
    """A gated node: sends PLANT_STATE i each tick, tick i + 1 needs ECU_STATUS i."""

    name, rx = "PLANT", ("ECU_STATUS",)

    def __init__(self, n_ticks: int) -> None:
        super().__init__(P)
        self.n_ticks, self.i = n_ticks, 0
        self.answered: set[int] = set()
        self.state = RUNNING
        self.values = Codec(DB).initial_values("PLANT_STATE")

    def on_tick(self, now: float) -> None:
        self.send("PLANT_STATE", {**self.values, "TICK": self.i})
        self.i += 1

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        self.answered.add(int(values["TICK"]))

    def ready(self) -> bool:
        return self.i == 0 or self.i - 1 in self.answered

    def missing(self) -> tuple[int, tuple[str, ...]]:
        return self.i - 1, ("ECU_STATUS",)

    def finished(self) -> bool:
        return self.i >= self.n_ticks


class Echo(Node):
    """Answers PLANT_STATE i with ECU_STATUS i at once — except the ticks it drops, and the ones
    it delays (sent by the first of its own ticks at least that long after)."""

    name, rx = "ECU", ("PLANT_STATE",)

    def __init__(self, drop=(), delay=None) -> None:
        super().__init__(ECHO_PERIOD)
        self.drop, self.delay = set(drop), dict(delay or {})
        self.held: list[tuple[float, int]] = []
        self.state = RUNNING
        self.values = Codec(DB).initial_values("ECU_STATUS")

    def _answer(self, tick: int) -> None:
        self.send("ECU_STATUS", {**self.values, "TICK": tick})

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        tick = int(values["TICK"])
        if tick in self.delay:
            self.held.append((now + self.delay[tick], tick))
        elif tick not in self.drop:
            self._answer(tick)

    def on_tick(self, now: float) -> None:
        for due, tick in [h for h in self.held if h[0] <= now]:
            self.held.remove((due, tick))
            self._answer(tick)

    def finished(self) -> bool:
        return False


def run_pair(n_ticks: int = 100, stall: tuple[float, float] | None = None, slow: float = 0.0,
             **echo) -> Runtime:
    """Pinger and Echo on one clock; ``stall = (at, seconds)``: nothing runs for that long from
    the instant ``at``. Returns the pinger's runtime."""
    clock = VirtualClock()
    channel = f"sched-{next(_channels)}"
    ping = Runtime(Pinger(n_ticks), InProcessBus(channel), Codec(DB), clock, answer_wait=WAIT,
                   tick_gated=True)
    ping.slow_tick = slow
    pong = Runtime(Echo(**echo), InProcessBus(channel), Codec(DB), clock)
    bench = VirtualBench(clock, [ping, pong])
    if stall is not None:
        bench.before_instant = _stall_once(clock, *stall)
    try:
        bench.run(until=ping.done, max_time=1.0)
    finally:
        ping.bus.shutdown()
        pong.bus.shutdown()
    return ping


def _stall_once(clock: VirtualClock, at: float, seconds: float):
    fired = []

    def hook(now: float) -> None:
        if not fired and now >= at - 1e-12:
            fired.append(now)
            clock.advance(seconds)
    return hook


def expected_timing(lateness: list[float], period: float = P) -> dict:
    late = np.array(lateness)
    return {"late_ticks": int(np.count_nonzero(late > LATE_FRACTION * period)),
            "catch_up_ticks": int(np.count_nonzero(late >= period)),
            "lateness_us": percentiles(late)}


def assert_timing(runtime: Runtime, lateness: list[float]) -> TimingSummary:
    s = runtime.timing.summary()
    want = expected_timing(lateness)
    assert s.ticks == len(lateness)
    assert (s.late_ticks, s.catch_up_ticks) == (want["late_ticks"], want["catch_up_ticks"])
    for key in ("p50", "p99", "max"):
        assert s.lateness_us[key] == pytest.approx(want["lateness_us"][key], abs=1e-6)
    np.testing.assert_allclose(runtime.timing.lateness.values, lateness, atol=1e-12)
    assert runtime.node.late_ticks == s.late_ticks
    return s


def test_undisturbed_every_tick_on_its_deadline():
    rt = run_pair(50)
    s = assert_timing(rt, [0.0] * 50)
    assert s.late_ticks == 0 and rt.answer_timeouts == 0
    assert rt.node.answered == set(range(49))      # the last answer comes after it has ended


def test_a_stall_is_caught_up_back_to_back():
    """Nothing runs from 30 ms for 20.75 ms: ticks 29..49 (due 30..50 ms) all start at 50.75 ms."""
    t_stall, s_stall = 30 * P, 20.75e-3
    n = 100
    restart = t_stall + s_stall
    lateness = [restart - (i + 1) * P if t_stall <= (i + 1) * P <= restart else 0.0 for i in range(n)]
    rt = run_pair(n, stall=(t_stall, s_stall))
    s = assert_timing(rt, lateness)
    # By hand: 21 ticks late (20.75 ... 0.75 ms), the last of them less than a period: 20 caught up.
    assert (s.late_ticks, s.catch_up_ticks) == (21, 20)
    assert s.lateness_us["max"] == pytest.approx(20750.0)
    acc = s.stall_accounting
    assert (acc.stalls, acc.late_after_stall, acc.late_other) == (1, 21, 0)
    assert acc.stall_ms_max == pytest.approx(20.75)
    assert rt.answer_timeouts == 0        # every catch-up tick waited for its answer, instantly


def test_a_slow_node_falls_behind_steadily():
    """Each tick takes 1.6 periods: tick i starts at (1 + 1.6 i) P, i.e. 0.6 i P late."""
    n = 20
    lateness = [0.6 * i * P for i in range(n)]
    rt = run_pair(n, slow=1.6 * P)
    s = assert_timing(rt, lateness)
    assert (s.late_ticks, s.catch_up_ticks) == (n - 1, n - 2)    # i >= 1 late, i >= 2 behind
    acc = s.stall_accounting
    assert (acc.stalls, acc.late_other) == (0, n - 1)                  # slowness, not a stall
    assert s.processing_us["p50"] == pytest.approx(1600.0)
    assert rt.answer_timeouts == 0


def test_a_missing_answer_expires_the_wait_once():
    """No answer to tick 40: tick 41 (due 42 ms) waits WAIT, runs at 45.25 ms with ticks 42-44."""
    n = 60
    start = 42 * P + WAIT
    lateness = [start - (i + 1) * P if 41 <= i <= 44 else 0.0 for i in range(n)]
    rt = run_pair(n, drop={40})
    s = assert_timing(rt, lateness)
    assert rt.answer_timeouts == 1
    assert (s.late_ticks, s.catch_up_ticks) == (3, 3)          # 3.25, 2.25, 1.25 ms
    assert rt.node.answered == set(range(n - 1)) - {40}


def test_a_late_answer_within_the_wait_releases_the_tick_when_it_comes():
    """The answer to tick 60 leaves 2.1 ms late, at the echo's next tick: 61 ms + 2.1 -> 63.25 ms."""
    n = 80
    arrives = np.ceil((61 * P + 2.1e-3) / ECHO_PERIOD) * ECHO_PERIOD
    lateness = [arrives - (i + 1) * P if 61 <= i and (i + 1) * P <= arrives else 0.0 for i in range(n)]
    rt = run_pair(n, delay={60: 2.1e-3})
    s = assert_timing(rt, lateness)
    assert rt.answer_timeouts == 0
    assert (s.late_ticks, s.catch_up_ticks) == (1, 1)          # 1.25 ms; 0.25 ms is on time


def test_a_late_answer_after_the_wait_counts_as_expired():
    """The answer to tick 60 comes 5.1 ms late, after the wait (62 + 3.25 ms) has expired."""
    n = 80
    start = 62 * P + WAIT
    lateness = [start - (i + 1) * P if 61 <= i and (i + 1) * P <= start else 0.0 for i in range(n)]
    rt = run_pair(n, delay={60: 5.1e-3})
    s = assert_timing(rt, lateness)
    assert rt.answer_timeouts == 1
    assert (s.late_ticks, s.catch_up_ticks) == (3, 3)
    assert 60 in rt.node.answered          # it did come, and was taken, late


def test_heartbeats_on_their_dbc_cycle_time():
    rt = run_pair(350)
    hb = Codec(DB).cycle_time("HEARTBEAT_PLANT")
    # t = 0, 0.1, 0.2, 0.3 s while running, and the last one when the node ends.
    assert rt.tx_frames == 350 + int(350 * P / hb) + 1 + 1


class ReactiveEcho(Echo):
    """Echo without a periodic task: everything it does is in on_frame."""

    periodic = False


@pytest.mark.parametrize("slow", [0.0, 1e-5])
def test_a_node_without_a_periodic_task_is_not_ticked(slow):
    """It answers every frame at once and sends its heartbeats on their cycle, but its runtime
    schedules no tick (no wake-up per period); an injected slow tick is a tick again."""
    n = 350
    clock = VirtualClock()
    channel = f"sched-{next(_channels)}"
    ping = Runtime(Pinger(n), InProcessBus(channel), Codec(DB), clock, answer_wait=WAIT,
                   tick_gated=True)
    pong = Runtime(ReactiveEcho(), InProcessBus(channel), Codec(DB), clock)
    pong.slow_tick = slow
    try:
        VirtualBench(clock, [ping, pong]).run(until=ping.done, max_time=1.0)
    finally:
        ping.bus.shutdown()
        pong.bus.shutdown()
    assert set(range(n - 1)) <= ping.node.answered and ping.answer_timeouts == 0   # the last: after its end
    assert ping.timing.summary().late_ticks == 0
    hb = Codec(DB).cycle_time("HEARTBEAT_ECU")
    assert pong.tx_frames == n + int(n * P / hb) + 1        # answers, heartbeats from t = 0
    expected_ticks = 0 if slow == 0 else int(round(n * P / ECHO_PERIOD))
    assert pong.timing.summary().ticks == pytest.approx(expected_ticks, abs=1)


# --- the bench itself on the virtual clock ------------------------------------------------------

CASE, DURATION = "active2", 0.3
LOST = 228          # the valve starts closing here: ECU_STATUS 228 and 227 differ most


def bench_run(sets=(), stall=None, ecu_send=None) -> SingleProcessBench:
    b = SingleProcessBench(load(sets=list(sets)), CASE, DURATION)
    if stall is not None:
        b.bench.before_instant = _stall_at_tick(b, *stall)
    if ecu_send is not None:
        ecu = b.runtimes["ECU"].node
        ecu.send = ecu_send(ecu.send)
    b.run()
    return b


def _stall_at_tick(b: SingleProcessBench, tick: int, seconds: float):
    fired = []

    def hook(now: float) -> None:
        if not fired and b.plant.tick == tick:
            fired.append(now)
            b.clock.advance(seconds)
    return hook


@pytest.fixture(scope="module")
def baseline() -> SingleProcessBench:
    return bench_run()


def test_bench_baseline_on_time_and_complete(baseline):
    rec = baseline.recorder.metrics()
    assert rec["ticks_recorded"] == 300 and rec["status_missing"] == rec["commands_missing"] == 0
    s = baseline.runtimes["PLANT"].timing.summary()
    assert s.ticks == 300 and s.late_ticks == 0
    assert baseline.plant.stale_status == baseline.plant.foreign_answers == 0


def test_bench_stall_changes_timing_not_physics(baseline):
    """A 20.75 ms stall at plant tick 100: ticks 100..120 late, the physics bit for bit the same."""
    b = bench_run(stall=(100, 20.75e-3))
    s = b.runtimes["PLANT"].timing.summary()
    assert (s.late_ticks, s.catch_up_ticks, s.stall_accounting.stalls) == (21, 20, 1)
    assert b.runtimes["PLANT"].answer_timeouts == 0
    np.testing.assert_array_equal(b.recorder.data["ys"], baseline.recorder.data["ys"])
    np.testing.assert_array_equal(b.recorder.data["gap"], baseline.recorder.data["gap"])
    np.testing.assert_array_equal(b.plant.x, baseline.plant.x)


def test_bench_missing_answer_uses_the_previous_gap(baseline):
    """ECU_STATUS 228 lost as the valve starts closing: tick 229 waits its bound, then runs on
    GAP 227 — exactly the run in which the ECU reported GAP 227 again for tick 228."""
    wait = 3.25e-3
    assert baseline.recorder.data["gap"][LOST] != baseline.recorder.data["gap"][LOST - 1]

    def dropping(send):
        def out(name, values):
            if not (name == "ECU_STATUS" and values["TICK"] == LOST):
                send(name, values)
        return out

    def repeating(send):
        last = {}

        def out(name, values):
            if name == "ECU_STATUS" and values["TICK"] == LOST:
                values = {**values, "GAP": last["GAP"]}
            if name == "ECU_STATUS":
                last["GAP"] = values["GAP"]
            send(name, values)
        return out

    sets = [f"bench.lockstep_timeout={wait}"]
    lost = bench_run(sets, ecu_send=dropping)
    again = bench_run(sets, ecu_send=repeating)
    plant = lost.runtimes["PLANT"]
    s = plant.timing.summary()
    assert plant.answer_timeouts == 1 and lost.plant.stale_status == 1
    assert (s.late_ticks, s.catch_up_ticks) == (3, 3)      # 3.25, 2.25, 1.25 ms
    assert lost.recorder.metrics()["status_missing"] == 1
    for col in ("ys", "dys", "gap_ref"):
        np.testing.assert_array_equal(lost.recorder.data[col], again.recorder.data[col])
    # The car's final state, unquantized: the same as with GAP 249 repeated, not as undisturbed.
    np.testing.assert_array_equal(lost.plant.x, again.plant.x)
    assert not np.array_equal(lost.plant.x, baseline.plant.x)


def test_stall_accounting_of_the_bench_stall_matches_the_scenario():
    # The same stall as above, seen by the accounting alone.
    lat = np.zeros(300)
    lat[100:121] = 20.75e-3 - np.arange(21) * P
    acc = stall_accounting(lat, P)
    assert (acc.stalls, acc.late_after_stall, acc.late_other) == (1, 21, 0)


# --- answers matched to the awaited tick (issue 12, item 4) -------------------------------------

def test_plant_gate_ignores_absurd_ticks(cfg):
    from hil.nodes.plant import PlantNode, PlantParts

    plant = PlantNode(PlantParts.of(cfg), 0.05)
    plant.state, plant.tick = RUNNING, 5
    gaps = plant.gaps.copy()
    plant.on_frame("ECU_STATUS", {"TICK": 4_000_000_000, "GAP": 1e-4}, 0.0)
    plant.on_frame("GAP_CMD", {"TICK": 4_000_000_000}, 0.0)
    assert not plant.ready() and plant.foreign_answers == 2
    np.testing.assert_array_equal(plant.gaps, gaps)
    plant.on_frame("ECU_STATUS", {"TICK": 3, "GAP": 1e-4}, 0.0)    # not the awaited tick 4
    plant.on_frame("GAP_CMD", {"TICK": 4}, 0.0)
    assert not plant.ready()
    plant.on_frame("ECU_STATUS", {"TICK": 4, "GAP": 2e-4}, 0.0)
    assert plant.ready()
    plant.on_frame("ECU_STATUS", {"TICK": 4, "GAP": 3e-4}, 0.0)    # a second sender
    assert plant.duplicate_answers == 1 and plant.gaps[4] == 2e-4


def test_foreign_frames_on_the_bench_are_counted_not_used(baseline):
    """A hostile peer sends ECU_STATUS and GAP_CMD with TICK = 4e9 at plant tick 50."""
    b = SingleProcessBench(load(), CASE, DURATION)
    peer = InProcessBus(b.runtimes["PLANT"].bus.channel_info.split("'")[1])
    codec = Codec(DB)
    sent = []

    def hook(now: float) -> None:
        if not sent and b.plant.tick == 50:
            for name in ("ECU_STATUS", "GAP_CMD"):
                peer.send(codec.encode(name, {**codec.initial_values(name), "TICK": 4_000_000_000}))
            sent.append(now)
    b.bench.before_instant = hook
    try:
        b.run()
    finally:
        peer.shutdown()
    assert b.plant.foreign_answers == 2
    assert b.runtimes["PLANT"].answer_timeouts == 0
    np.testing.assert_array_equal(b.recorder.data["ys"], baseline.recorder.data["ys"])
    np.testing.assert_array_equal(b.plant.x, baseline.plant.x)


# --- the in-process bus -------------------------------------------------------------------------

def test_inprocess_bus_one_global_order_through_python_can():
    a, b, c = (can.Bus(interface="inprocess", channel="order-test") for _ in range(3))
    try:
        for i in range(10):
            (a if i % 2 else b).send(can.Message(arbitration_id=0x100 + i, data=[i]))
        got = {bus: [m.arbitration_id for m in iter(lambda bus=bus: bus.recv(0), None)]
               for bus in (a, b, c)}
    finally:
        for bus in (a, b, c):
            bus.shutdown()
    assert got[c] == [0x100 + i for i in range(10)]
    assert got[a] == [0x100 + i for i in range(0, 10, 2)]       # never its own frames
    assert got[b] == [0x100 + i for i in range(1, 10, 2)]


def test_inprocess_bus_filters_and_blocking_receive():
    tx = can.Bus(interface="inprocess", channel="filter-test")
    rx = can.Bus(interface="inprocess", channel="filter-test",
                 can_filters=[{"can_id": 0x120, "can_mask": 0x7FF}])
    try:
        tx.send(can.Message(arbitration_id=0x100, data=[1]))
        tx.send(can.Message(arbitration_id=0x120, data=[2]))
        assert rx.recv(0).arbitration_id == 0x120
        assert rx.recv(0.01) is None
    finally:
        tx.shutdown()
        rx.shutdown()
    with pytest.raises(can.CanOperationError):
        tx.send(can.Message(arbitration_id=1))


def test_runtimes_of_a_virtual_bench_share_its_clock():
    bus = InProcessBus("clock-test")
    try:
        with pytest.raises(ValueError, match="bench's clock"):
            VirtualBench(VirtualClock(), [Runtime(Pinger(1), bus, Codec(DB), VirtualClock())])
    finally:
        bus.shutdown()


def test_inprocess_bus_is_a_bus_spec():
    from hil.transport.connect import open_bus

    cfg_bus = load().bus
    with open_bus("inprocess:spec-test", cfg_bus) as a, open_bus("inprocess:spec-test", cfg_bus) as b:
        codec = Codec(DB)
        a.send(codec.encode("GAP_CMD", codec.initial_values("GAP_CMD")))
        assert codec.decode(b.recv(0))[0] == "GAP_CMD"


def test_virtual_bench_taps_pause_resume_and_kill():
    """A tap sees every frame once, at the bench time it was sent; a paused runtime neither
    ticks nor hears (what reached it meanwhile is lost), a killed one ends without the last
    heartbeat of a runtime that finishes."""
    clock = VirtualClock()
    channel = f"sched-{next(_channels)}"
    ping = Runtime(Pinger(40), InProcessBus(channel), Codec(DB), clock)
    pong = Runtime(Echo(), InProcessBus(channel), Codec(DB), clock)
    bench = VirtualBench(clock, [ping, pong])
    listener = InProcessBus(channel)
    seen: list[tuple[str, int, float, float]] = []
    codec = Codec(DB)

    def observe(msg: can.Message, sent: float) -> None:
        name, values = codec.decode(msg)
        seen.append((name, int(values.get("TICK", -1)), msg.timestamp, sent))

    bench.tap(listener, observe)
    actions = {10 * P: bench.pause, 20 * P: bench.resume, 30 * P: bench.kill}

    def disturb(now: float) -> None:
        for at in [a for a in actions if now >= a - 1e-12]:
            actions.pop(at)(pong)

    bench.before_instant = disturb
    try:
        bench.run(until=ping.done, max_time=1.0)
    finally:
        for bus in (ping.bus, pong.bus, listener):
            bus.shutdown()
    # Tick i goes out at (i + 1) * P: ticks 9..18 went while the echo was paused, 29.. after it died.
    want = [i for i in range(40) if not (9 <= i < 19 or i >= 29)]
    assert sorted(ping.node.answered) == want
    pings = [(t, stamp) for name, _, t, stamp in seen if name == "PLANT_STATE"]
    assert len(pings) == 40
    np.testing.assert_allclose([t for t, _ in pings], (np.arange(40) + 1) * P, atol=1e-12)
    assert all(t == stamp for t, stamp in pings)
    assert [tick for name, tick, _, _ in seen if name == "ECU_STATUS"] == want
    heartbeats = [name for name, *_ in seen if name.startswith("HEARTBEAT")]
    assert heartbeats.count("HEARTBEAT_ECU") == 1 and heartbeats.count("HEARTBEAT_PLANT") == 2


class LockstepVirtualClock(VirtualClock):
    """Virtual time with the lockstep gate: a gated tick is due as soon as its answers are in."""

    lockstep = True


def run_lockstep(n_ticks: int, expired_max: int | None, drop) -> tuple[Runtime, VirtualClock]:
    clock = LockstepVirtualClock()
    channel = f"sched-{next(_channels)}"
    ping = Runtime(Pinger(n_ticks), InProcessBus(channel), Codec(DB), clock, answer_wait=WAIT,
                   tick_gated=True, expired_max=expired_max)
    pong = Runtime(Echo(drop=drop), InProcessBus(channel), Codec(DB), clock)
    try:
        VirtualBench(clock, [ping, pong]).run(until=ping.done, max_time=10.0)
    finally:
        ping.bus.shutdown()
        pong.bus.shutdown()
    return ping, clock


def test_lockstep_ends_at_the_stated_number_of_expired_waits():
    """An ECU that stops answering at tick 10: the waits for ticks 10, 11 and 12 expire (WAIT
    each, the ticks before them instant), and at the third the gated node ends in FAULT before
    its tick 13, naming the message, its sender and the ticks."""
    ping, clock = run_lockstep(50, 3, drop=range(10, 50))
    assert ping.answer_timeouts == 3 and ping.done() and ping.node.state == FAULT
    assert ping.node.i == 13                      # ticks 0..12 sent, tick 13 never ran
    assert ping.expired == [(10, ("ECU_STATUS",)), (11, ("ECU_STATUS",)), (12, ("ECU_STATUS",))]
    assert "3 answer waits" in ping.node.fault
    assert "no ECU_STATUS from ECU answering ticks 10, 11, 12" in ping.node.fault
    assert clock.now() == pytest.approx(3 * WAIT)
    # Without the limit the same node waits out every one of them (ticks 10..48: the answer to
    # its last tick, 49, no tick waits for) and runs to its end.
    ping, _ = run_lockstep(50, None, drop=range(10, 50))
    assert ping.answer_timeouts == 39 and ping.node.state == RUNNING and ping.node.i == 50


def test_lockstep_fewer_expired_waits_than_the_limit_are_counted_only():
    ping, _ = run_lockstep(50, 3, drop={10, 20})
    assert ping.answer_timeouts == 2 and ping.node.fault is None and ping.node.i == 50


class FullQueueBus(InProcessBus):
    """An in-process bus whose transmit queue is full (ENOBUFS) for the sends numbered in
    ``full`` (counting every attempt from 0), as SocketCAN reports it through python-can."""

    def __init__(self, channel: str, full: set[int]) -> None:
        super().__init__(channel)
        self.full, self.attempts = full, 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        attempt, self.attempts = self.attempts, self.attempts + 1
        if attempt in self.full:
            raise can.CanOperationError("Failed to transmit: No buffer space available", 105)
        super().send(msg, timeout)


def test_a_full_transmit_queue_is_retried_then_counted_never_fatal():
    """Attempts 2-3 refused: the frame goes on the third try. Attempts 10-13 refused: the frame
    is dropped after TX_FULL_RETRIES, counted; the run goes on and its receiver sees the gap."""
    from hil.runtime.node import TX_FULL_RETRIES

    clock = VirtualClock()
    channel = f"sched-{next(_channels)}"
    refused = {2, 3} | set(range(10, 10 + TX_FULL_RETRIES + 1))
    ping = Runtime(Pinger(20), FullQueueBus(channel, refused), Codec(DB), clock, answer_wait=WAIT,
                   tick_gated=True)
    pong = Runtime(Echo(), InProcessBus(channel), Codec(DB), clock)
    try:
        VirtualBench(clock, [ping, pong]).run(until=ping.done, max_time=1.0)
    finally:
        ping.bus.shutdown()
        pong.bus.shutdown()
    assert ping.tx_full == len(refused) and ping.tx_full_dropped == 1
    assert ping.node.i == 20 and ping.answer_timeouts == 1      # the dropped tick went unanswered
    rx = pong.receiver.stats()      # the gap: a lost frame, or (the wait over) a timeout
    assert rx["lost"] + rx["timeouts"] == 1
