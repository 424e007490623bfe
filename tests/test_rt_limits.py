"""The machine probe (hil.testing.machine) and the real-time limits of the acceptance suite: exact
in lockstep, bounded by the machine in real time, and still failing the seeded timing defects."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hil.runtime.timing import LATE_FRACTION
from hil.testing.machine import MARGIN, SPARE, LoopLatency, probe
from hil.testing.realbus import rt_cpus

TICK = 1e-3


def _loop(late: int, ticks: int = 2000) -> LoopLatency:
    return LoopLatency(ticks, late, TICK, 0.0, 0.0, "SCHED_FIFO", (0,))


def test_allowance_grows_with_the_late_wakeups_of_the_bare_loop():
    assert _loop(0).allowance(350) == SPARE
    # 8 late in 2000 (0.4 %): MARGIN x the 1.4 expected in 350 cycles, rounded down, plus SPARE
    assert _loop(8).allowance(350) == int(MARGIN * 8 / 2000 * 350) + SPARE
    assert _loop(8).allowance(350, per_late=2) == 2 * _loop(8).allowance(350)
    assert _loop(80).allowance(350) > _loop(8).allowance(350) > _loop(0).allowance(350)
    assert "0.4 % of 2000 cycles" in _loop(8).describe()


@pytest.mark.parametrize("rt", [False, True])
def test_probe_runs_a_bare_loop_under_the_ecus_scheduling(rt):
    m = probe(0.2, TICK, rt=rt)
    assert m.ticks == 200 and 0 <= m.late <= m.ticks and m.period == TICK
    assert 0.0 <= m.p99_s <= m.worst_s
    # a wake-up counted late was later than LATE_FRACTION of a period: then so was the worst
    assert m.late == 0 or m.worst_s > LATE_FRACTION * TICK
    if not rt:
        assert m.policy == "SCHED_OTHER"
    elif m.policy == "SCHED_FIFO" and rt_cpus() is not None:
        assert m.cpus == (rt_cpus()[0],)     # the emulated ECU's CPU


def _hil_test(*args: str, timeout: float = 300) -> dict:
    proc = subprocess.run([sys.executable, "-m", "hil", "test", "--json", *args],
                          capture_output=True, text=True, timeout=timeout)
    assert "Traceback" not in proc.stderr
    return json.loads(proc.stdout)


def test_lockstep_timing_limits_stay_exact(tmp_path):
    """No machine in lockstep: the latency is judged against the tick, the cycle against 0."""
    doc = _hil_test("-k", "answers_every or bus_discipline", "--out", str(tmp_path))
    by = {(c["name"], c["unit"]): c for c in doc["checks"]}
    assert by[("ECU-T02", "s")]["limit"] == TICK and by[("ECU-T02", "s")]["op"] == "<"
    assert by[("ECU-T04", "ECU_STATUS cycle violations")]["limit"] == 0
    assert not any("real time" in (c["note"] or "") for c in doc["checks"])


#: The seeded defects about timing -> the tests that judge them and the requirement that must FAIL
#: (in real time a repeated ECU_STATUS is an extra answer to its PLANT_STATE: ECU-T01).
TIMING_DEFECTS = {
    "late_answer": ("answers_every", "ECU-T02"),
    "wrong_heartbeat_cycle": ("heartbeat", "ECU-T03"),
    "late_safe": ("goes_safe and S05", "ECU-S05"),
    "slow_tracking": ("tracks_gap_ref", "ECU-M02"),
    "babble": ("answers_every", "ECU-T01"),
}


@pytest.mark.slow
@pytest.mark.parametrize("defect", list(TIMING_DEFECTS))
def test_timing_defects_fail_in_real_time(tmp_path, defect):
    """The allowance the machine gives is no excuse for an ECU that is late by design: each timing
    defect FAILs its requirement in real time on the embedded bus (a run the bench itself could
    not keep the pace of is not judged: tried again, up to three times)."""
    select, requirement = TIMING_DEFECTS[defect]
    for attempt in range(3):
        doc = _hil_test("--clock", "realtime", "--rt", "--defect", defect, "-k", select,
                        "--out", str(tmp_path / str(attempt)))
        if doc["checks"]:
            break
    else:
        pytest.skip(f"{defect}: no real-time run the bench kept the pace of, in 3 tries")
    assert requirement in doc["failed_requirements"], doc["checks"]
    relaxed = [c for c in doc["checks"] if c["name"] == requirement and "real time" in (c["note"] or "")]
    if requirement in ("ECU-T02", "ECU-S05"):       # failed against the machine's allowance
        assert relaxed and all("bare 1 kHz loop" in c["note"] for c in relaxed)
