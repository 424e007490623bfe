"""The bench's own timing, in real time on the bus (embedded hub; vcan0 where SocketCAN exists).

Bounds hold on a shared 2-core VM that stalls up to ~150 ms now and then: medians, the p50 in
ticks, fractions — never one absolute time. The real figures are printed by ``hil bench latency``
and ``hil run``, not asserted here.
"""

from __future__ import annotations

import pytest
from bench_helpers import hil_json

from hil.config import load
from hil.transport.connect import NO_SOCKETCAN, socketcan_available

pytestmark = pytest.mark.slow

CYCLIC = ("PLANT_STATE", "GAP_CMD", "ECU_STATUS", "PLANT_ROAD", "BENCH_CONTROL",
          "HEARTBEAT_PLANT", "HEARTBEAT_CONTROLLER", "HEARTBEAT_ECU")


@pytest.fixture(scope="module", params=["embedded", "vcan0"])
def bus_args(request) -> list[str]:
    if request.param == "vcan0":
        if not socketcan_available():
            pytest.skip(NO_SOCKETCAN)
        return ["--bus", "vcan0"]
    return []


CFG_TICK = load()["bench"]["tick"]
STALL_BUDGET_MS = 150.0   # the machine's own pauses a 3 s run may contain ("up to ~150 ms now and then")


@pytest.fixture(scope="module")
def realtime_run(bus_args, tmp_path_factory) -> dict:
    """A 3 s realtime run. The plant measures the machine's stalls in the run itself (ticks that
    started > 5 ms after the previous one's lateness); a run whose stalls exceed the budget
    measured the machine (another job on its 2 cores), not the bench: run once more, keep the one
    with fewer stalls, and say so. The bounds below then apply to it whatever it measured."""
    best = None
    for attempt in range(2):
        out = tmp_path_factory.mktemp("rt")
        code, m, err = hil_json("run", *bus_args, "--clock", "realtime", "--case", "active2",
                                "--duration", "3", "--out", str(out), "--no-figures")
        assert m["exit_reason"] == "completed", err[-3000:]
        # a loaded machine may make the run invalid (late ticks): then exit 1, saying so
        assert code == (0 if m["verdict"]["verdict"] == "PASS" else 1), err[-3000:]
        stalled = m["tick_stalls"]["stall_ms_total"]
        if best is None or stalled < best["tick_stalls"]["stall_ms_total"]:
            best = m
        if stalled <= STALL_BUDGET_MS:
            break
        print(f"run {attempt + 1}: the machine stalled {stalled:.0f} ms in 3 s "
              f"({m['tick_stalls']['stalls']} stalls): over budget, measuring again")
    return best


def _figures(m: dict) -> str:
    """What the run measured, for a failing assertion's message."""
    lines = [f"late {m['late_ticks']} of {m['ticks']} ticks ({m['tick_stalls']}), "
             f"lateness {m['tick_lateness_us']}, "
             f"loop latency {m['loop_latency_us']}, answer timeouts {m['answer_timeouts']}"]
    for name, c in m["cycle_times"].items():
        if "period_ms" in c:
            lines.append(f"{name}: n {c['n']} period {c['period_ms']} violations {c['violations']}")
    return "\n".join(lines)


def test_every_cyclic_frame_keeps_its_dbc_cycle_time(realtime_run):
    cycles = realtime_run["cycle_times"]
    for name in CYCLIC:
        c = cycles[name]
        assert c["n"] >= 10, name
        assert c["period_ms"]["p50"] == pytest.approx(c["cycle_ms"], rel=0.10), \
            f"{name}\n{_figures(realtime_run)}"
        assert c["violations"]["total"] >= 0 and "jitter_ms" in c
    assert cycles["PLANT_STATE"]["n"] == realtime_run["ticks"] == 3000


def test_loop_latency_median_within_two_ticks(realtime_run):
    lat = realtime_run["loop_latency_ticks"]
    assert lat["n"] > 0.9 * realtime_run["ticks"]
    assert lat["p50"] <= 2.0, _figures(realtime_run)
    # Measured from the tick, the plant's own physics is included: never shorter.
    assert realtime_run["loop_latency_from_tick_us"]["p50"] >= realtime_run["loop_latency_us"]["p50"]


def test_no_frame_lost_and_late_ticks_reported(realtime_run):
    m = realtime_run
    assert m["frames_lost"] == 0 and m["e2e_errors"] == 0
    assert isinstance(m["late_ticks"], int)
    assert m["late_fraction"] == pytest.approx(m["late_ticks"] / m["ticks"])
    st = m["tick_stalls"]
    assert st["late_after_stall"] + st["late_other"] == m["late_ticks"]
    # The bench's own lateness stays under 20 %; the VM's pauses (up to ~250 ms here, twice
    # in a row at times) add late ticks while the plant catches up, which must stay bounded:
    # at most a few times the ticks the machine stood still.
    assert st["late_other"] < 0.20 * m["ticks"], _figures(m)
    if st["stall_ms_total"] <= STALL_BUDGET_MS:
        assert m["late_fraction"] < 0.20, _figures(m)
    stalled_ticks = st["stall_ms_total"] * 1e-3 / CFG_TICK
    assert st["late_after_stall"] <= 8 * stalled_ticks + 10, _figures(m)
    assert m["tick_lateness_us"]["n"] == m["ticks"]
    plant = m["nodes"]["plant"]
    assert plant["gc"]["mode"] == "freeze"
    assert plant["rt"]["policy"] == "SCHED_OTHER"      # no --rt given


@pytest.mark.parametrize("slow", ["plant", "ecu"])
def test_a_slow_node_is_reported_not_hidden(slow, bus_args, tmp_path):
    """Fault injection: every tick of one node takes 2 ms, twice the bench tick."""
    code, m, err = hil_json("run", *bus_args, "--clock", "realtime", "--case", "active2",
                            "--duration", "1", "--out", str(tmp_path), "--no-figures",
                            "--slow-tick-us", "2000", "--slow-node", slow)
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
        assert m["tick_stalls"]["late_other"] > 0.5 * m["ticks"]   # slowness, not stalls
        ps = m["cycle_times"]["PLANT_STATE"]
        assert ps["period_ms"]["p50"] > 1.5
        assert ps["violations"]["slow"] > 0.5 * ps["n"]
    else:
        # The ECU answers late: the plant's wait for the answer expires, stale answers counted.
        assert m["answer_timeouts"] > 0.1 * m["ticks"]
        assert m["stale_status"] > 0
        assert m["loop_latency_ticks"]["p50"] > 1.0


def test_bench_latency_benchmark_json(bus_args):
    code, doc, err = hil_json("bench", "latency", *bus_args, "--ticks", "1000", "--duration", "1")
    assert code == 0, err[-3000:]
    for key in ("floor_us", "bench_us"):
        d = doc[key]
        assert set(d) >= {"p50", "p99", "max"}
        assert 0 < d["p50"] <= d["p99"] <= d["max"]
    assert doc["ratio_p50"] == pytest.approx(doc["bench_us"]["p50"] / doc["floor_us"]["p50"])
    assert doc["floor"]["lost"] == 0
    assert "floor" in err   # progress goes to stderr
