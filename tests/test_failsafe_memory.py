"""Memory flat over a long run (issue 12, item 8): per-tick records reserved and written at start,
so filling them grows no process; the soak's verdict is fair to every process."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from hil.bench.soak import Sample, after_run_peak, memory_band
from hil.runtime.timing import Series, TimingStats


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


N = 2_000_000          # 16 MB of float64 (2000 s of ticks): far above the allocator's noise


def test_a_series_is_resident_from_the_start_and_filling_it_grows_nothing():
    before = rss_mb()
    s = Series(N)
    reserved = rss_mb()
    for i in range(N):
        s.add(float(i))
    filled = rss_mb()
    assert reserved - before > 0.8 * N * 8 / 2**20      # the pages are there at once ...
    assert filled - reserved < 2.0                       # ... and filling them adds none
    assert s.values.size == N and s.values[-1] == float(N - 1)


def test_timing_stats_take_their_capacity():
    t = TimingStats(1e-3, capacity=10)
    for _ in range(10):
        t.record_tick(0.0, 1e-4)
    assert t.lateness._data.size == t.processing._data.size == 10
    t.record_tick(2e-3, 1e-4)              # past it: still exact, it grows
    assert t.summary().ticks == 11 and t.summary().late_ticks == 1


def test_every_node_sizes_its_records_to_the_run(cfg):
    from hil.commands.nodes import LOCKSTEP_HEADROOM, record_capacity
    from hil.runtime.node import Node, Runtime

    class Ticker(Node):
        name, rx = "CONTROLLER", ()

    node = Ticker(1e-3)
    for clock, factor in (("realtime", 1.0), ("lockstep", LOCKSTEP_HEADROOM)):
        args = argparse.Namespace(node="ecu", duration=30.0, clock=clock)
        cap = record_capacity(node, args, cfg)
        assert 30_000 * factor <= cap <= 30_000 * factor + 2000
    plant = argparse.Namespace(node="plant", duration=30.0, clock="lockstep")
    assert record_capacity(argparse.Namespace(n_ticks=30_000), plant, cfg) == 30_000

    class NoBus:
        pass

    from hil.contract.codec import Codec, load_database
    rt = Runtime(node, NoBus(), Codec(load_database()), "lockstep", capacity=1234)
    rt.trace_sends("GAP_CMD")
    assert rt.timing.lateness._data.size == 1234
    assert all(s._data.size == 1234 for s in rt._sent["GAP_CMD"])


def _samples(*rows, warm_up=2):
    return [Sample(float(i), {"a": a, "b": b}, i >= warm_up and not ended, ended)
            for i, (a, b, ended) in enumerate(rows)]


def test_the_soak_judges_from_the_first_sample_after_the_warm_up_to_the_plants_end():
    samples = _samples((50, 300, False), (90, 300, False),       # start-up: not judged
                       (100, 300, False), (103, 306, False), (101, 300, False),
                       (700, 300, True))                        # post-processing: not judged
    band, drift = memory_band(samples, ["a", "b"])
    assert band == {"a": pytest.approx(3.0), "b": pytest.approx(2.0)}   # the largest deviation
    assert drift == {"a": pytest.approx(1.0), "b": pytest.approx(0.0)}  # the last one
    assert after_run_peak(samples) == {"a": 700, "b": 300}


def test_a_process_with_too_few_steady_samples_is_not_judged():
    band, drift = memory_band(_samples((1, 1, False), (1, 1, False), (1, 1, False)), ["a", "b"])
    assert band == drift == {}
