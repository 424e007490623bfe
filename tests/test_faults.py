"""Fault injection: every kind on frames sent through a FaultyBus, in virtual time."""

from __future__ import annotations

import pytest

from hil.bench.faults import FaultError, FaultyBus, make_fault
from hil.bench.observers import FrameLog
from hil.contract.codec import Codec, load_database
from hil.contract.enums import Mode
from hil.runtime.clock import VirtualClock
from hil.transport.inprocess import InProcessBus

TICK = 1e-3


@pytest.fixture(scope="module")
def codec():
    return Codec(load_database())


def _run(codec, faults, n=50, message="GAP_CMD"):
    """Send ``n`` frames of ``message``, one per tick, through the faults; returns the log and bus."""
    clock = VirtualClock()
    listener = InProcessBus(f"faults-{id(clock)}")
    bus = FaultyBus(InProcessBus(f"faults-{id(clock)}"), codec, faults, clock.now)
    log = FrameLog(codec)

    def heard():           # what the bus carried, stamped with the bench time it was sent at
        msg = listener.recv(0.0)
        while msg is not None:
            msg.timestamp = clock.now()
            log(msg)
            msg = listener.recv(0.0)

    for k in range(n):
        clock.advance_to(k * TICK)
        bus.send(codec.encode(message, {"MODE": Mode.ACTIVE, "TICK": k, "GAP_REF": 5e-4, "C_OPT": 0.0}))
        heard()
    clock.advance_to(n * TICK)
    bus.poll()
    heard()
    bus.shutdown()
    listener.shutdown()
    return log, bus


def _ticks(log):
    return [int(f.values["TICK"]) for f in log.frames if f.name == "GAP_CMD" and f.values]


def test_no_fault_passes_every_frame(codec):
    log, bus = _run(codec, [])
    assert _ticks(log) == list(range(50)) and bus.events == []


def test_stop_for_a_duration_and_events(codec):
    f = make_fault("stop", 0.010, "GAP_CMD", duration=0.005, codec=codec)
    log, bus = _run(codec, [f])
    assert _ticks(log) == [k for k in range(50) if not 10 <= k < 15]
    assert [(e.edge, round(e.t, 6)) for e in bus.events] == [("start", 0.01), ("end", 0.015)]


def test_drop_burst_by_count_and_every_nth(codec):
    log, _ = _run(codec, [make_fault("drop", 0.020, "GAP_CMD", count=3)])
    assert _ticks(log) == [k for k in range(50) if k not in (20, 21, 22)]
    log, _ = _run(codec, [make_fault("drop", 0.0, "GAP_CMD", every=4)])
    assert _ticks(log) == [k for k in range(50) if (k + 1) % 4]


def test_drop_probability_is_seeded(codec):
    a = _ticks(_run(codec, [make_fault("drop", 0.0, "GAP_CMD", probability=0.3, seed=7)])[0])
    b = _ticks(_run(codec, [make_fault("drop", 0.0, "GAP_CMD", probability=0.3, seed=7)])[0])
    c = _ticks(_run(codec, [make_fault("drop", 0.0, "GAP_CMD", probability=0.3, seed=8)])[0])
    assert a == b != c and 20 < len(a) < 50


def test_cycle_scale_keeps_every_third_frame(codec):
    log, _ = _run(codec, [make_fault("cycle_scale", 0.0, "GAP_CMD", factor=3.0)])
    assert _ticks(log) == list(range(0, 50, 3))


def test_delay_moves_frames_in_bench_time(codec):
    log, _ = _run(codec, [make_fault("delay", 0.0, "GAP_CMD", delay=0.0025)], n=10)
    frames = [f for f in log.frames if f.name == "GAP_CMD"]
    assert [int(f.values["TICK"]) for f in frames] == list(range(8))   # 8, 9 still in flight
    # released at the first poll at or after t + 2.5 ms (bench time advances by ticks here)
    assert all(f.t - int(f.values["TICK"]) * TICK == pytest.approx(3 * TICK) for f in frames[:7])


def test_counter_modes_keep_a_valid_crc(codec):
    for mode, check in (("freeze", lambda c: len(set(c)) == 1), ("value", lambda c: set(c) == {4}),
                        ("offset", lambda c: len(set(c)) > 1)):
        log, _ = _run(codec, [make_fault("counter", 0.0, "GAP_CMD", count=10, mode=mode, value=4)])
        frames = [f for f in log.frames if f.name == "GAP_CMD"][:10]
        assert all(f.crc_ok for f in frames)
        assert check([f.counter for f in frames]), mode


def test_crc_and_dlc(codec):
    log, _ = _run(codec, [make_fault("crc", 0.005, "GAP_CMD", count=2)])
    assert [f.crc_ok for f in log.frames][3:9] == [True, True, False, False, True, True]
    log, _ = _run(codec, [make_fault("dlc", 0.0, "GAP_CMD", count=1, length=8)])
    assert log.frames[0].values is None and log.frames[1].values is not None


def test_signal_override_and_freeze_reprotect(codec):
    log, _ = _run(codec, [make_fault("signal_override", 0.0, "GAP_CMD", count=5, signal="GAP_REF",
                                     value=1.5e-3)])
    frames = [f for f in log.frames if f.name == "GAP_CMD"]
    assert all(f.crc_ok and f.values["GAP_REF"] == pytest.approx(1.5e-3) for f in frames[:5])
    assert frames[5].values["GAP_REF"] == pytest.approx(5e-4)
    log, _ = _run(codec, [make_fault("signal_freeze", 0.01, "GAP_CMD", duration=0.01, signal="TICK")])
    assert _ticks(log)[8:22] == [8, 9] + [10] * 10 + [20, 21]
    counters = [f.counter for f in log.frames][10:20]
    assert len(set(counters)) == 10                          # the counter still runs
    log, _ = _run(codec, [make_fault("signal_freeze", 0.01, "GAP_CMD", duration=0.01, signal="TICK",
                                     reprotect=False)])
    assert not all(f.crc_ok for f in log.frames[11:20])


def test_babble_at_rate(codec):
    log, bus = _run(codec, [make_fault("babble", 0.01, duration=0.01, id=0x005, rate=5000.0)])
    babble = [f for f in log.frames if f.arbitration_id == 0x005]
    assert len(babble) == 50 and bus.injected == 50
    assert min(f.t for f in babble) >= 0.01 and max(f.t for f in babble) <= 0.02


@pytest.mark.parametrize("kwargs, message", [
    (dict(kind="nope"), "unknown fault kind"),
    (dict(kind="drop"), "needs a 'message'"),
    (dict(kind="drop", message="GAP_CMD", probability=2.0), "must be in (0, 1]"),
    (dict(kind="drop", message="GAP_CMD", bogus=1), "unknown parameter"),
    (dict(kind="cycle_scale", message="GAP_CMD", factor=0.5), "must be >= 1"),
    (dict(kind="counter", message="GAP_CMD", mode="sideways"), "must be one of"),
    (dict(kind="signal_freeze", message="GAP_CMD", signal="NOPE"), "has no signal"),
    (dict(kind="stop", message="NOPE"), "unknown message"),
    (dict(kind="stop", message="GAP_CMD", duration=1, count=2), "not both"),
    (dict(kind="babble", id=0x900), "11-bit"),
])
def test_bad_faults_say_why(codec, kwargs, message):
    with pytest.raises(FaultError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make_fault(codec=codec, **kwargs)
