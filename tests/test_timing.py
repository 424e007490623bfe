"""Timing statistics and per-message cycle statistics, on synthetic timestamps (exact)."""

from __future__ import annotations

import gc

import can
import numpy as np
import pytest

from hil.bench.cycle import FAST, SLOW, cycle_stats, cycle_times, cycle_times_from_log
from hil.contract.codec import Codec, load_database
from hil.runtime.timing import GcWatch, Series, TimingStats, percentiles


def test_percentiles_in_microseconds():
    p = percentiles(np.array([1e-3, 2e-3, 3e-3]))
    assert p["n"] == 3
    assert p["p50"] == pytest.approx(2000.0)
    assert p["max"] == pytest.approx(3000.0)
    assert percentiles(np.empty(0)) == {"n": 0, "p50": None, "p99": None, "max": None}


def test_series_grows_past_its_capacity():
    s = Series(capacity=2)
    for i in range(5):
        s.add(float(i))
    assert s.values.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_late_ticks_are_those_over_half_a_period():
    t = TimingStats(1e-3)
    for late in (0.0, 0.4e-3, 0.5e-3, 0.51e-3, 5e-3, -1e-5):
        t.record_tick(late, 1e-4)
    s = t.summary()
    assert s.ticks == 6
    assert s.late_ticks == 2          # 0.51 ms and 5 ms; exactly half a period is on time
    assert s.late_fraction == pytest.approx(2 / 6)
    assert s.lateness_us["max"] == pytest.approx(5000.0)
    assert s.processing_us["p50"] == pytest.approx(100.0)
    doc = s.as_dict()                  # the node report's keys, the stall accounting inlined
    assert doc["late_ticks"] == 2 and doc["late_other"] == 2 and doc["stalls"] == 0


def test_cycle_stats_exact_periods_jitter_and_violations():
    cycle = 1.0   # binary fractions of a 1 s cycle: every period and limit is exact in floating point
    # Periods: 1, 1, 1.25, 0.75, 2 (slow), 0.25 (fast), 1.5 and 0.5 (exactly at the limits: no violation).
    periods = np.array([1.0, 1.0, 1.25, 0.75, 2.0, 0.25, 1.5, 0.5])
    t = np.concatenate([[0.0], np.cumsum(periods)])
    s = cycle_stats(t, cycle)
    assert s["n"] == 9 and s["cycle_ms"] == 1000.0
    assert s["period_ms"]["p50"] == 1000.0
    assert s["period_ms"]["min"] == 250.0
    assert s["period_ms"]["max"] == 2000.0
    assert s["jitter_ms"]["max"] == 1000.0                          # |2 - 1|
    assert s["jitter_ms"]["std"] == pytest.approx(np.std(periods) * 1e3)
    assert s["violations"] == {"slow": 1, "fast": 1, "total": 2, "pct": 25.0}
    assert s["rate_error_pct"] == pytest.approx(100 * (periods.mean() / cycle - 1))
    assert (SLOW, FAST) == (1.5, 0.5)


def test_cycle_stats_of_a_perfect_sender_and_of_a_missing_frame():
    t = np.arange(100) * 0.01
    s = cycle_stats(t, 0.01)
    assert s["violations"]["total"] == 0
    assert s["jitter_ms"]["max"] == pytest.approx(0.0, abs=1e-9)
    gap = np.delete(t, 50)                  # one frame missing: one period of 2 cycles
    s = cycle_stats(gap, 0.01)
    assert s["violations"] == {"slow": 1, "fast": 0, "total": 1, "pct": pytest.approx(100 / 98)}


def test_cycle_stats_non_cyclic_or_too_short():
    assert cycle_stats(np.array([1.0, 2.0]), None) == {"n": 2, "cycle_ms": None}
    assert cycle_stats(np.array([1.0]), 0.1) == {"n": 1, "cycle_ms": 100.0}


def _frames(codec: Codec, name: str, times: np.ndarray) -> list[can.Message]:
    m = codec.message(name)
    return [can.Message(timestamp=float(t), arbitration_id=m.frame_id, is_extended_id=False, is_fd=m.is_fd,
                        data=bytes(m.length)) for t in times]


def test_cycle_times_by_message_and_from_a_log(tmp_path):
    codec = Codec(load_database())
    ps = np.arange(50) * 1e-3                     # PLANT_STATE, 1 ms, perfect
    hb = np.array([0.0, 0.1, 0.2, 0.4])           # HEARTBEAT_PLANT, 100 ms, one missing
    frames = sorted(_frames(codec, "PLANT_STATE", 1000 + ps) + _frames(codec, "HEARTBEAT_PLANT", 1000 + hb),
                    key=lambda m: m.timestamp)
    stats = cycle_times(frames, codec)
    assert set(stats) == {"PLANT_STATE", "HEARTBEAT_PLANT"}
    assert stats["PLANT_STATE"]["violations"]["total"] == 0
    assert stats["HEARTBEAT_PLANT"]["violations"]["slow"] == 1
    log = tmp_path / "bus.asc"
    with can.ASCWriter(str(log)) as w:
        for m in frames:
            w.on_message_received(m)
    from_log = cycle_times_from_log(log, codec)
    assert from_log["PLANT_STATE"]["period_ms"]["p50"] == pytest.approx(1.0, abs=1e-3)   # µs in ASC
    assert from_log["HEARTBEAT_PLANT"]["violations"] == stats["HEARTBEAT_PLANT"]["violations"]


def test_gc_watch_counts_and_times_collections():
    w = GcWatch().install()
    try:
        gc.collect()
        gc.collect(0)
    finally:
        w.remove()
    s = w.summary()
    assert s["collections"] == 2
    assert s["by_generation"][2] >= 1 and s["by_generation"][0] >= 1
    assert s["pause_us"]["max"] > 0
    gc.collect()
    assert w.summary()["collections"] == 2      # removed: no longer counting


def test_stall_accounting_separates_catch_up_from_slowness():
    from hil.runtime.timing import stall_accounting

    p = 1e-3
    # 10 ticks on time, a 10 ms stall, catch-up gaining 0.5 ms a tick (late until back under 0.5 ms),
    # then on time, then 3 ticks late by 0.8 ms with no stall (a slow tick).
    catch_up = 10e-3 - 0.5e-3 * np.arange(19)            # 10, 9.5, ... 1 ms: all late
    lateness = np.concatenate([np.full(10, 1e-4), catch_up, np.full(5, 1e-4), [0.6e-3, 0.8e-3, 0.8e-3],
                               np.full(5, 1e-4)])
    s = stall_accounting(lateness, p)
    assert s.stalls == 1
    assert s.stall_ms_max == pytest.approx(9.9)
    assert s.late_after_stall == 19
    assert s.late_other == 3
    t = TimingStats(p)
    for x in lateness:
        t.record_tick(x, 0.0)
    summary = t.summary()
    assert summary.late_ticks == 22 and summary.stall_accounting.late_after_stall == 19


def test_catch_up_ticks_are_a_period_or_more_late():
    t = TimingStats(1e-3)
    for late in (0.0, 0.6e-3, 0.999e-3, 1e-3, 2.5e-3):
        t.record_tick(late, 0.0)
    s = t.summary()
    assert (s.late_ticks, s.catch_up_ticks) == (4, 2)


def test_bare_tick_loop_never_early_and_counts_by_the_runtime_rule():
    """The machine's reference loop (real time, a few ms): busy-waited deadlines are never early,
    and its summary applies the same late rule as the runtime's."""
    from hil.runtime.timing import LATE_FRACTION, bare_tick_loop

    stats = bare_tick_loop(20, 1e-3)
    late = stats.lateness.values
    assert late.size == 20 and (late >= 0).all()
    assert stats.summary().late_ticks == int(np.count_nonzero(late > LATE_FRACTION * 1e-3))
