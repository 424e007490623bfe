"""The runner's parts without processes: run folders, the signal stream, second senders."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from hil.bench.busrecorder import SignalStream, read_signals
from hil.bench.control import CHAINED, SenderWatch
from hil.bench.metrics import BenchMetrics
from hil.bench.session import new_run_folder
from hil.contract.codec import Codec, load_database
from hil.contract.enums import EcuFault, EcuState


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec(load_database())


def test_two_runs_started_together_get_two_folders(tmp_path) -> None:
    a = new_run_folder(tmp_path, "20260101-000000-active2-lockstep")
    b = new_run_folder(tmp_path, "20260101-000000-active2-lockstep")
    assert a != b and a.is_dir() and b.is_dir()


STATE = {"YS": 0.0, "YR": 0.0, "DYS": 0.0, "DYR": 0.0, "VX": 0.0, "DEFLECTION": 0.0,
         "ACC_BODY": 0.0, "ACC_WHEEL": 0.0}


def _frames(codec: Codec, n: int, tick0: int = 0):
    """PLANT_STATE frames of one sender (one codec: one E2E counter)."""
    return [codec.encode("PLANT_STATE", {"TICK": tick0 + k, **STATE}) for k in range(n)]


def test_one_sender_with_lost_frames_is_one_sender(codec) -> None:
    watch = SenderWatch(codec)
    frames = _frames(codec, 200)
    kept = [f for i, f in enumerate(frames) if i % 7 not in (3, 4)]   # frames lost now and then
    assert all(watch.offer("PLANT_STATE", f) is None for f in kept)


def test_one_sender_losing_bursts_is_never_two_senders(codec) -> None:
    """A starved receiver loses bursts of every length: its counters jump now and then, and
    sometimes land on an older chain's next value; that is loss, not a second sender."""
    frames = _frames(codec, 3000)
    rng = np.random.default_rng(3)
    keep = np.ones(len(frames), dtype=bool)
    for start in rng.integers(0, len(frames), 120):
        keep[start: start + rng.integers(1, 20)] = False
    watch = SenderWatch(codec)
    assert [i for i, f in enumerate(frames) if keep[i] and watch.offer("PLANT_STATE", f)] == []


def test_a_second_sender_is_found(codec) -> None:
    watch = SenderWatch(codec)
    first = _frames(Codec(load_database()), 50)
    second = _frames(Codec(load_database()), 50, tick0=7)[5:]   # its own counter, out of phase
    reasons = []
    for a, b in zip(first, second, strict=False):
        reasons += [watch.offer("PLANT_STATE", a), watch.offer("PLANT_STATE", b)]
    found = [i for i, r in enumerate(reasons) if r is not None]
    assert found and found[0] <= 2 * (CHAINED + 1)
    assert "two senders of PLANT_STATE" in reasons[found[0]]


def test_signal_stream_keeps_a_window_and_writes_every_tick(tmp_path, codec) -> None:
    n, tick = 5000, 1e-3
    stream = SignalStream(tmp_path, n, tick, codec, epoch=0.0, chunk=100)
    rng = np.random.default_rng(1)
    ys = rng.normal(0, 1e-3, n)
    shape = stream.window.shape
    for k in range(n):
        stream.add("PLANT_STATE", {"TICK": k, **STATE, "YS": ys[k]})
        if k % 2:   # half the ECU answers, a tick late
            stream.add("ECU_STATUS", {"TICK": k - 1, "STATE": EcuState.ACTIVE,
                                      "FAULT": EcuFault.NONE, "GAP": 1e-4,
                                      "F_VALVE": 1.0, "F_PZT": 2.0})
        assert stream.window.shape == shape
    # during the run the rows leave the window raw, flushed chunk by chunk: the ticks so far
    assert stream.rows_path.stat().st_size >= (n - shape[0]) * shape[1] * 8
    assert not stream.csv_path.exists()
    stream.close()
    assert not stream.rows_path.exists()
    sig = read_signals(stream.csv_path)
    assert sig["tick"].size == n
    np.testing.assert_array_equal(sig["ys"], ys)
    assert stream.metrics()["rms_body_m"] == pytest.approx(np.sqrt(np.mean(ys ** 2)), rel=1e-12)
    with open(stream.csv_path) as fh:
        rows = list(csv.reader(fh))
    head = rows[0]
    assert "ys [m]" in head and "f_valve [N]" in head and "ecu_state" in head and "tick" in head
    state = head.index("ecu_state")
    assert rows[1][head.index("tick")] == "0" and rows[2][state] == ""
    assert rows[1][state] == str(int(EcuState.ACTIVE))


def test_verdict_follows_the_checks() -> None:
    from hil.config import load
    from hil.report.bench import WIDTH, bench_summary

    fields = dict(case="a", clock="lockstep", bus="b", ecu="emulated", plant="process",
                  controller="process", duration_s=1.0, wall_s=1.0, ticks_expected=10,
                  simulated_s=1.0, rms_body_m=None, rms_wheel_m=None, valve_active_s=0.0, ticks=10,
                  ticks_recorded=10, late_ticks=0, late_fraction=0.0, tick_stalls={},
                  tick_lateness_us=None, tick_processing_us=None, stale_status=0,
                  answer_timeouts=0, frames_lost=0, e2e_errors=0, frames_logged=0,
                  loop_latency_us=None, loop_latency_ticks=None, loop_latency_from_tick_us=None,
                  cycle_times={}, cycle_rule="", node_options=[], nodes={}, out="")
    t = np.arange(10) * 1e-3
    signals = {"t": t, "ecu_state": np.full(10, float(EcuState.ACTIVE)),
               "ecu_fault": np.full(10, float(EcuFault.NONE))}
    limits = load().verdict
    # The plant watchdog's SAFE at the last tick (the plant has stopped) is listed, not judged;
    # the same SAFE one tick earlier is a SAFE entry of the run.
    for at, judged in ((9, 0), (8, 1)):
        end = dict(signals, ecu_state=signals["ecu_state"].copy(), ecu_fault=signals["ecu_fault"].copy())
        end["ecu_state"][at:], end["ecu_fault"][at:] = float(EcuState.SAFE), float(EcuFault.PLANT_TIMEOUT)
        m = BenchMetrics(exit_reason="completed", **fields)
        m.judge(end, limits)
        assert m.ecu_safe_entries == judged and len(m.ecu_state["safe_after_last_tick"]) == 1 - judged
        assert m.passed == (judged == 0)
    ok = BenchMetrics(exit_reason="completed", **fields)
    ok.judge(signals, limits)
    bad = BenchMetrics(exit_reason="stopped early: the plant ran 5 of 10 ticks", **fields)
    bad.judge(signals, limits)
    assert (ok.passed, bad.passed) == (True, False)
    assert ok.ecu_safe_entries == 0 and ok.to_dict()["verdict"]["verdict"] == "PASS"
    for m in (ok, bad):
        m.bus = "remote:ws://" + "x" * 200   # long values are cut, not wrapped
        text = bench_summary(m.to_dict())
        assert text.startswith(m.verdict["verdict"] + "  ")
        assert all(len(line) <= WIDTH for line in text.splitlines())


def test_cycle_meter_agrees_with_the_whole_series() -> None:
    from hil.bench.cycle import CycleMeter, cycle_stats

    rng = np.random.default_rng(3)
    periods = np.clip(rng.normal(1e-3, 1e-4, 20_000), 1e-5, None)
    periods[::997] = 6e-3   # stalls beyond the histogram's span
    t = np.cumsum(periods)
    meter = CycleMeter(1e-3)
    for x in t:
        meter.add(float(x))
    got, want = meter.stats(), cycle_stats(t, 1e-3)
    assert got["n"] == want["n"] and got["violations"] == want["violations"]
    for key in ("p50", "p99", "min", "max"):
        assert got["period_ms"][key] == pytest.approx(want["period_ms"][key], abs=1e-3)
    for key in ("std", "p99", "max"):
        assert got["jitter_ms"][key] == pytest.approx(want["jitter_ms"][key], abs=1e-3)
    assert got["rate_error_pct"] == pytest.approx(want["rate_error_pct"], abs=1e-9)


@pytest.mark.filterwarnings("error")     # numpy's "genfromtxt: Empty input file" among them
def test_signals_of_a_run_without_a_tick_read_back_empty(tmp_path, codec) -> None:
    stream = SignalStream(tmp_path, 100, 1e-3, codec, epoch=0.0)
    stream.close()
    sig = read_signals(stream.csv_path)
    assert sig["t"].size == 0 and "ecu_state" in sig
