"""The bench's own timing, in real time on the bus (embedded hub; vcan0 where SocketCAN exists),
and its result against the simulation, from the same 3 s real-time run.

Every bound is relative to what the machine gave in the same run: a bare 1 kHz busy-wait loop
measured just before and just after the bench (its late ticks, its cycle violations), the bare
python-can ping-pong of ``hil bench latency`` (the floor), the stalls the plant measured itself.
No absolute time is asserted; the real figures are printed by ``hil bench latency`` and ``hil run``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from bench_helpers import hil_json

from hil.bench.cycle import cycle_stats
from hil.bench.verdicts import SILENCE
from hil.config import load
from hil.runtime.timing import bare_tick_loop

pytestmark = pytest.mark.slow

CYCLIC = ("PLANT_STATE", "GAP_CMD", "ECU_STATUS", "PLANT_ROAD", "BENCH_CONTROL",
          "HEARTBEAT_PLANT", "HEARTBEAT_CONTROLLER", "HEARTBEAT_ECU")


# On the embedded bus: real time on SocketCAN is tests/test_socketcan.py's, in the lane's guest,
# which cannot keep a 1 ms tick (its periods are scaled there).
@pytest.fixture(scope="module", params=["embedded"])
def bus_args(request) -> list[str]:
    return []


CFG_TICK = load().bench.tick
# 1 s each side of the run: its share of late ticks and violations is the reference (a term of
# each bound beside LATE_FLOOR's 25 %), not a count; the worse of the two is taken.
BARE_TICKS = 1000
# The bench against the machine: the bench is five processes (runner, hub, three nodes) on a
# machine where the reference is one busy loop, so it may be this many times as late, plus a
# floor that leaves room for its own per-tick work; beyond 1 the bound says nothing, rightly:
# the machine gave the bare loop nothing either.
LATE_RATIO, LATE_FLOOR = 2.5, 0.25


def bare_reference() -> dict:
    """A bare 1 kHz busy-wait loop on this machine, now: late fraction and PLANT_STATE-like
    cycle violations of its tick start times."""
    stats = bare_tick_loop(BARE_TICKS, CFG_TICK)
    starts = (np.arange(BARE_TICKS) + 1) * CFG_TICK + stats.lateness.values
    return {"late_fraction": stats.summary().late_fraction,
            "violations_pct": cycle_stats(starts, CFG_TICK)["violations"]["pct"]}


def realtime_active2(bus_args: list[str], out) -> tuple[int, dict, str]:
    """``hil run`` of the case active2 for 3 s in real time (figures and comparison included; no
    MF4 logs, converted after the run and read by no test here)."""
    return hil_json("run", *bus_args, "--clock", "realtime", "--case", "active2", "--duration", "3",
                    "--out", str(out), "--no-mf4")


@pytest.fixture(scope="module")
def realtime_run(bus_args, tmp_path_factory) -> dict:
    """A 3 s realtime run between two bare loops; ``machine`` is the worse of the two, ``out``
    the run's folder."""
    before = bare_reference()
    out = tmp_path_factory.mktemp("rt")
    code, m, err = realtime_active2(bus_args, out)
    after = bare_reference()
    assert m["exit_reason"] == "completed", err[-3000:]
    # a loaded machine may make the run invalid (late ticks): then exit 1, saying so
    assert code == (0 if m["verdict"]["verdict"] == "PASS" else 1), err[-3000:]
    m["machine"] = {k: max(before[k], after[k]) for k in before}
    m["out"] = out
    # The plant's own round trips (PLANT_STATE k from its tick to ECU_STATUS k back): a tick
    # whose answer takes more than half a period holds the next one back, whatever the machine.
    from_tick = np.load(out / "plant.npz")["loop_latency_from_tick_us"]
    m["slow_answers"] = float(np.mean(from_tick > 0.5 * CFG_TICK * 1e6)) if from_tick.size else 0.0
    return m


def _figures(m: dict) -> str:
    """What the run measured, for a failing assertion's message."""
    lines = [f"machine (bare 1 kHz loop) {m['machine']}, answers slower than half a tick "
             f"{m['slow_answers']:.1%}",
             f"late {m['late_ticks']} of {m['ticks']} ticks ({m['tick_stalls']}), "
             f"lateness {m['tick_lateness_us']}, "
             f"loop latency {m['loop_latency_us']}, answer timeouts {m['answer_timeouts']}"]
    for name, c in m["cycle_times"].items():
        if "period_ms" in c:
            lines.append(f"{name}: n {c['n']} period {c['period_ms']} violations {c['violations']}")
    return "\n".join(lines)


def test_every_cyclic_frame_keeps_its_dbc_cycle_time(realtime_run):
    """The 1 ms frames break their cycle time no more often than the machine's own 1 kHz loop
    does, within the bench's allowance, plus the ticks its own slow answers held back; the 100 ms
    ones, scheduled on their own deadlines, keep theirs at the median whatever the ticks do."""
    cycles = realtime_run["cycle_times"]
    bare = realtime_run["machine"]["violations_pct"]
    for name in CYCLIC:
        c = cycles[name]
        assert c["n"] >= 10, name
        if c["cycle_ms"] >= 100:
            assert c["period_ms"]["p50"] == pytest.approx(c["cycle_ms"], rel=0.10), \
                f"{name}\n{_figures(realtime_run)}"
        elif c["cycle_ms"] == CFG_TICK * 1e3:
            allowed = LATE_RATIO * bare + 100 * (LATE_FLOOR + realtime_run["slow_answers"])
            assert c["violations"]["pct"] <= allowed, \
                f"{name}\n{_figures(realtime_run)}"
    assert cycles["PLANT_STATE"]["n"] == realtime_run["ticks"] == 3000


def test_loop_latency_answered_and_measured_from_the_frame(realtime_run):
    lat = realtime_run["loop_latency_ticks"]
    assert lat["n"] > 0.9 * realtime_run["ticks"]
    # Measured from the tick, the plant's own physics is included: never shorter.
    assert realtime_run["loop_latency_from_tick_us"]["p50"] >= realtime_run["loop_latency_us"]["p50"]


def test_no_frame_lost_and_late_ticks_relative_to_the_machine(realtime_run):
    m = realtime_run
    assert m["frames_lost"] == 0 and m["e2e_errors"] == 0
    assert isinstance(m["late_ticks"], int)
    assert m["late_fraction"] == pytest.approx(m["late_ticks"] / m["ticks"])
    st = m["tick_stalls"]
    assert st["late_after_stall"] + st["late_other"] == m["late_ticks"]
    # Late ticks are what the machine gave (the bare loop's, within the allowance) plus what the
    # bench's own loop forces (answers slower than half a period): the scheduler adds none.
    allowed = LATE_RATIO * m["machine"]["late_fraction"] + LATE_FLOOR + m["slow_answers"]
    assert m["late_fraction"] <= allowed, _figures(m)
    # The catch-up after the machine's stalls, measured in the run itself: a few times the ticks
    # the machine stood still.
    stalled_ticks = st["stall_ms_total"] * 1e-3 / CFG_TICK
    assert st["late_after_stall"] <= 8 * stalled_ticks + 10, _figures(m)
    assert m["tick_lateness_us"]["n"] == m["ticks"]
    plant = m["nodes"]["plant"]
    # Every answer is for a tick the plant sent (repeats are possible: the ECU's timer-released
    # status in SAFE repeats the last tick's number).
    assert plant["foreign_answers"] == 0
    assert plant["gc"]["mode"] == "freeze"
    assert plant["rt"]["policy"] == "SCHED_OTHER"      # no --rt given


STALE_BUDGET = 0.05   # a run whose answers were stale for more ticks measured the machine


def _lost_real_time(m: dict) -> tuple[bool, int]:
    """What the run says of the machine, worse first when sorted: whether it did not keep real
    time (answers stale for more than the budget, or the bench silent longer than the ECU's plant
    watchdog, which takes the ECU SAFE, rightly, and the physics off the simulation's), then its
    stale ticks."""
    silent = any(c["name"] == SILENCE and c["verdict"] == "FAIL" for c in m["verdict"]["checks"])
    return silent or m["stale_status"] > STALE_BUDGET * m["ticks"], m["stale_status"]


def test_realtime_run_close_to_simulation(realtime_run, bus_args, tmp_path):
    """The 3 s real-time run within 5 % of the simulation. The run says itself whether the machine
    let it keep real time (ticks run on a stale answer because the wait for it expired, or a pause
    of the whole bench longer than the ECU's plant watchdog); one that did not is run once more
    and the better of the two is judged, saying so."""
    m, out = realtime_run, realtime_run["out"]
    if _lost_real_time(m)[0]:
        print(f"{m['stale_status']} of {m['ticks']} ticks on a stale answer (late "
              f"{m['late_fraction']:.0%}), stalls {m['tick_stalls']}: the machine did not give "
              "real time, measuring again")
        code, again, err = realtime_active2(bus_args, tmp_path / "again")
        assert code == (0 if again["verdict"]["verdict"] == "PASS" else 1), err[-2000:]
        if _lost_real_time(again) < _lost_real_time(m):
            m, out = again, tmp_path / "again"
    assert m["ticks"] == 3000
    assert m["frames_lost"] == 0 and m["e2e_errors"] == 0
    assert abs(m["rms_body_diff_pct"]) < 5.0, (
        f"{m['rms_body_diff_pct']:.2f} %: stale answers {m['stale_status']}, answer timeouts "
        f"{m['answer_timeouts']}, late {m['late_fraction']:.0%}, stalls {m['tick_stalls']}")
    assert m["loop_latency_us"]["p50"] is not None
    for name in ("bus.asc", "signals.csv", "metrics.json", "config.yaml", "signals.png"):
        assert (out / name).exists(), name
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["rms_body_m"] == m["rms_body_m"]


@pytest.mark.parametrize("slow", ["plant", "ecu"])
def test_a_slow_node_is_reported_not_hidden(slow, bus_args, tmp_path):
    """Fault injection: every tick of one node takes 2 ms, twice the bench tick. Each tick is
    slow, so the shares asserted (late ticks, expired waits) do not grow with the run's length:
    half a second gives the medians 500 ticks."""
    code, m, err = hil_json("run", *bus_args, "--clock", "realtime", "--case", "active2",
                            "--duration", "0.5", "--out", str(tmp_path), "--no-figures",
                            "--no-compare", "--no-mf4", "--slow-tick-us", "2000", "--slow-node", slow)
    assert code == 1 and m["exit_reason"] == "completed", err[-3000:]   # completed, not valid
    assert "invalid:" in err and m["verdict"]["verdict"] == "FAIL"
    nodes = m["nodes"]
    assert nodes[slow]["slow_tick_us"] == pytest.approx(2000.0)
    assert all(nodes[n]["slow_tick_us"] == 0 for n in nodes if n != slow)
    assert nodes[slow]["timing"]["processing_us"]["p50"] >= 2000.0
    assert nodes[slow]["timing"]["late_fraction"] > 0.5
    if slow == "plant":
        # The plant cannot keep 1 ms: its ticks are late, PLANT_STATE breaks its cycle time.
        assert m["late_fraction"] > 0.5
        assert m["tick_lateness_us"]["p50"] > 1000.0
        # (Slowness told from stalls is tested exactly in test_scheduler.py: here the machine's
        # own pauses would blur it.)
        ps = m["cycle_times"]["PLANT_STATE"]
        assert ps["period_ms"]["p50"] > 1.5
        assert ps["violations"]["slow"] > 0.5 * ps["n"]
    else:
        # The ECU answers late: the plant's wait for the answer expires, which invalidates the
        # run by name, stale answers are counted, and a PLANT_STATE that arrives in the first
        # half of one of the ECU's 2 ms ticks waits more than a tick for its answer. (No share
        # of expired waits, nor the median: the ECU takes its frames once per 2 ms tick, so
        # half of the answers come about 2 ms after their PLANT_STATE, right where the plant's
        # wait (a tick + bench.realtime_wait) ends, and which side of it they fall is the phase
        # of the plant's sends, which the machine's load sets: measured 8.2 % of ticks expired
        # in one run, over 10 % in others; loop latency p50 0.6-2.5 ticks, p99 7-17 ticks.)
        failed = [c["name"] for c in m["verdict"]["checks"] if c["verdict"] == "FAIL"]
        assert m["answer_timeouts"] > 0 and "expired answer waits" in failed, failed
        assert m["stale_status"] > 0
        assert m["loop_latency_ticks"]["p99"] > 1.0


def test_bench_latency_benchmark_json(bus_args):
    """Only medians are bounded: 500 round trips each side give them (the report's shape and
    ordering are the rest). The bench runs 2 s: its CPU is sampled five times a second over the
    middle 70 % of the run, which a 0.5 s run gave one sample or none (an empty CPU report, 1 of
    2 suite runs beside a CPU hog)."""
    code, doc, err = hil_json("bench", "latency", *(bus_args or ["--buses", "udp_loopback"]),
                              "--ticks", "500", "--duration", "2", "--loop", "0.5")
    assert code == 0, err[-3000:]
    assert "floor" in err   # progress goes to stderr
    (name, r), = doc["buses"].items()
    for key in ("floor_us", "bench_us"):
        d = r[key]
        assert set(d) >= {"p50", "p99", "max"}
        assert 0 < d["p50"] <= d["p99"] <= d["max"]
    assert r["ratio_p50"] == pytest.approx(r["bench_us"]["p50"] / r["floor_us"]["p50"])
    assert r["floor"]["lost"] == 0
    # CPU from the OS for every process of the bench, per plant tick run and per ms of wall.
    processes = {"runner", "plant", "controller", "ecu", "total"}
    assert set(r["cpu_us_per_tick"]) == processes and set(r["cpu_us_per_ms"]) == processes
    assert all(v > 0 for v in r["cpu_us_per_tick"].values())
    # ... and for every peer of the floor, and the bare loop's one process (each from the OS).
    assert set(r["floor"]["cpu_us_per_tick"]) == {"plant", "ecu", "controller", "listener", "total"}
    assert r["floor"]["cpu_us_per_tick"]["total"] == pytest.approx(
        sum(v for k, v in r["floor"]["cpu_us_per_tick"].items() if k != "total"))
    assert r["floor"]["cpu_us_per_tick"]["plant"] > 0 and r["bare_loop"]["cpu_us_per_tick"] > 0
    # The bench's loop against the bare ping-pong of the same bus, in the same run: its two hops
    # plus the ECU's valve loop and the codec, within three floors and half a tick.
    assert r["bench_us"]["p50"] <= 3.0 * r["floor_us"]["p50"] + 0.5 * CFG_TICK * 1e6, (name, r)
