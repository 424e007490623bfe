"""The machine probe and watch (hil.testing.machine) and the real-time limits of the acceptance
suite: exact in lockstep, the machine's stalls during each run taken out in real time, runs the
bench could not judge run again, and the seeded timing defects still failing."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from hil.bench.observers import answer_cycle_violations
from hil.runtime.realtime import rt_cpus
from hil.runtime.timing import LATE_FRACTION
from hil.testing.bench import Bench, BenchError, NotJudged, until_judged
from hil.testing.machine import (
    MARGIN,
    SPARE,
    LoopLatency,
    MachineWatch,
    RunMachine,
    machine_share,
    probe,
    rivals,
)

TICK = 1e-3


def _loop(late: int, ticks: int = 2000) -> LoopLatency:
    return LoopLatency(ticks, late, TICK, 0.0, 0.0, "SCHED_FIFO", (0,))


def test_allowance_grows_with_the_late_wakeups_of_the_bare_loop():
    assert _loop(0).allowance(350) == SPARE
    # 8 late in 2000 (0.4 %): MARGIN x the 1.4 expected in 350 cycles, rounded down, plus SPARE
    assert _loop(8).allowance(350) == int(MARGIN * 8 / 2000 * 350) + SPARE
    assert _loop(8).allowance(350, per_late=2) == 2 * _loop(8).allowance(350)
    assert _loop(80).allowance(350) > _loop(8).allowance(350) > _loop(0).allowance(350)
    assert "0.4 % of 2000 wake-ups" in RunMachine(_loop(8), ()).describe()


@pytest.mark.parametrize("rt", [False, True])
def test_probe_runs_a_bare_loop_under_the_ecus_scheduling(rt):
    m = probe(0.2, TICK, rt=rt)
    assert m.ticks == 200 and 0 <= m.late <= m.ticks and m.period == TICK
    assert 0.0 <= m.p99_s <= m.worst_s
    # a wake-up counted late was later than LATE_FRACTION of a period: then so was the worst
    assert m.late == 0 or m.worst_s > LATE_FRACTION * TICK
    assert m.cpu_us_per_tick is not None and m.cpu_us_per_tick > 0   # its own CPU, from the OS
    if not rt:
        assert m.policy == "SCHED_OTHER"
    elif m.policy == "SCHED_FIFO" and rt_cpus() is not None:
        assert m.cpus == (rt_cpus()[0],)     # the emulated ECU's CPU


def test_an_answer_keeps_only_its_time_outside_the_machines_stalls():
    # stalls at 0.1002-0.1022 s and 0.2000-0.2001 s
    m = RunMachine(_loop(0), ((0.1002, 0.1022), (0.2, 0.2001)))
    asked = {100: 0.100, 101: 0.101, 200: 0.200}
    answers = {100: 0.0025, 101: 0.0015, 200: 0.0003}
    own = machine_share(asked, answers, m)
    assert own[100] == pytest.approx(0.0025 - 0.0020)    # the whole stall inside its window
    assert own[101] == pytest.approx(0.0015 - 0.0012)    # the part after its question
    assert own[200] == pytest.approx(0.0002)
    assert machine_share(asked, answers, RunMachine(_loop(0), ())) == answers
    # the late answer breaks two periods; without the stall none
    assert answer_cycle_violations(answers | {99: 0.0003, 102: 0.0003}, TICK) == 3
    assert answer_cycle_violations(own | {99: 0.0003, 102: 0.0003}, TICK) == 0


def test_a_real_time_process_that_may_take_the_ecus_cpu_is_a_rival():
    """What the watch cannot see: a SCHED_FIFO process at the ECU's priority or above that may run
    on its CPU. Lower priorities, other CPUs and the session's own processes are not rivals."""
    cpu = min(os.sched_getaffinity(0))
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        try:
            os.sched_setaffinity(proc.pid, {cpu})
            os.sched_setscheduler(proc.pid, os.SCHED_FIFO, os.sched_param(12))
        except PermissionError:
            pytest.skip("SCHED_FIFO not permitted to this user (RLIMIT_RTPRIO 0, not root)")
        mine = [r for r in rivals(cpu, 12, ours=set()) if r.split()[0] == str(proc.pid)]
        assert len(mine) == 1 and mine[0].endswith(" prio 12")
        assert not [r for r in rivals(cpu, 13, ours=set()) if r.split()[0] == str(proc.pid)]
        assert not [r for r in rivals(cpu, 12, ours={proc.pid}) if r.split()[0] == str(proc.pid)]
        others = set(os.sched_getaffinity(0)) - {cpu}
        if others:
            os.sched_setaffinity(proc.pid, others)
            assert not [r for r in rivals(cpu, 12, ours=set()) if r.split()[0] == str(proc.pid)]
    finally:
        proc.kill()
        proc.wait()


def test_a_run_after_which_a_rival_could_take_the_ecus_cpu_is_not_judged():
    rival = RunMachine(_loop(0), (), ("4242 python3 prio 12",))
    with pytest.raises(NotJudged, match="another real-time process .* 4242 python3 prio 12"):
        Bench(clock="realtime")._check_machine(rival)
    Bench(clock="realtime")._check_machine(RunMachine(_loop(0), ()))     # none: judged


def test_the_watch_sees_a_stall_of_its_cpu_where_it_was():
    """A stopped watch process is a stall of the machine as it sees it: reported between the
    reports around it, at the time it happened, as long as it lasted."""
    watch = MachineWatch(TICK / 2)
    try:
        watch.report()
        t0 = time.time()
        time.sleep(0.05)
        stop = time.time()
        os.kill(watch.proc.pid, signal.SIGSTOP)
        time.sleep(0.03)
        os.kill(watch.proc.pid, signal.SIGCONT)
        cont = time.time()
        time.sleep(0.05)
        m = watch.report(t0)
        after = watch.report()
    finally:
        watch.close()
    assert watch.proc.returncode == 0
    assert m.loop.ticks > 100 and m.loop.late >= 1
    worst = max(m.stalls, key=lambda s: s[1] - s[0])
    assert worst[1] - worst[0] >= 0.025
    # (SCHED_OTHER under load: the wake-up the stop held may have been late already)
    assert stop - t0 - 0.01 <= worst[0] and worst[1] <= cont - t0 + 0.01
    assert m.stalled(worst[0], worst[1]) >= worst[1] - worst[0]
    assert all(b - a < 0.025 for a, b in after.stalls)    # each report starts afresh


def test_only_a_run_not_judged_is_run_again():
    calls = []

    def run(outcomes):
        def once():
            calls.append(1)
            outcome = outcomes[len(calls) - 1]
            if isinstance(outcome, Exception):
                raise outcome
            return outcome
        return once

    assert until_judged(run([NotJudged("late"), "result"]), 3) == ("result", 2)
    calls.clear()
    with pytest.raises(NotJudged, match="in each of 2 attempts"):
        until_judged(run([NotJudged("late")] * 3), 2)
    assert len(calls) == 2
    calls.clear()
    with pytest.raises(BenchError, match="no READY"):      # not a pace miss: not run again
        until_judged(run([BenchError("no READY"), "result"]), 3)
    assert len(calls) == 1


def test_the_pace_gate_counts_the_answers_the_plant_never_had_against_the_ecu():
    from hil.testing.bench import Bench
    from hil.testing.realbus import PaceStats

    bench = Bench(clock="realtime")
    # wrong_data_id: every answer refused by the plant, every wait expired; the log (ending with
    # the run's time) saw 151 of the 200 ticks the waiting plant ran
    refused = PaceStats(answer_timeouts=199, late_ticks=199, ticks=200, unanswered=200)
    bench._check_pace(refused, {"answers_s": {}, "unanswered": 151})
    # the same waits with every answer in: the bench's own
    with pytest.raises(NotJudged, match="expired answer waits"):
        bench._check_pace(PaceStats(199, 199, 200, 0), {"answers_s": {0: 3e-4}, "unanswered": 0})


def test_a_bench_silent_longer_than_the_ecus_plant_watchdog_is_not_judged():
    """A stall of the bench's thread longer than the ECU's plant watchdog takes the ECU SAFE
    (plant_timeout), its timer answering on the last TICK: seen in a judged real-time clean run,
    PLANT_STATE 226 7.9 ms after 225, 8 late ticks of 350 (2.3 %, within the late-tick limit),
    3 extra answers (ECU-T01). Not the ECU's doing: not judged; in lockstep there is no watchdog."""
    from hil.testing.realbus import PaceStats

    bench = Bench(clock="realtime")
    tick, watchdog = bench.tick, bench.cfg.bench.safe_after_cycles
    answered = {"answers_s": {k: 3e-4 for k in range(350)}, "unanswered": 0}
    bench._check_pace(PaceStats(0, 8, 350, 0, silent_s=(watchdog - 1) * tick), answered)
    with pytest.raises(NotJudged, match=f"longest silence: measured 7.9 ticks, limit <= {watchdog} ticks"):
        bench._check_pace(PaceStats(0, 8, 350, 0, silent_s=7.9 * tick), answered)
    Bench(clock="lockstep")._check_pace(PaceStats(0, 0, 350, 0, silent_s=2.0), answered)


def _hil_test(*args: str, timeout: float = 300) -> dict:
    """``hil test --json ARGS``: its JSON document. Its suite draws no figures (its own
    ``--hil-no-figures``, through pytest's ``PYTEST_ADDOPTS``): no test here reads the report's
    PNGs, and drawing them took a second of each run."""
    env = {**os.environ, "PYTEST_ADDOPTS": "--hil-no-figures"}
    proc = subprocess.run([sys.executable, "-m", "hil", "test", "--json", *args],
                          capture_output=True, text=True, timeout=timeout, env=env)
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
#: (in real time a repeated ECU_STATUS is an extra answer to its PLANT_STATE: ECU-T01), and one
#: whose every answer the plant refuses (its E2E), so that the plant waits at every tick: the
#: ECU's doing, judged, not a run the bench could not judge.
RT_DEFECTS = {
    "late_answer": ("answers_every", "ECU-T02"),
    "wrong_heartbeat_cycle": ("heartbeat", "ECU-T03"),
    "late_safe": ("goes_safe and S05", "ECU-S05"),
    "slow_tracking": ("tracks_gap_ref", "ECU-M02"),
    "babble": ("answers_every", "ECU-T01"),
    "wrong_data_id": ("own_frames", "ECU-E01"),
}


@pytest.mark.slow
@pytest.mark.parametrize("defect", list(RT_DEFECTS))
def test_timing_defects_fail_in_real_time(tmp_path, defect):
    """The allowance the machine gives is no excuse for an ECU that is late by design: each timing
    defect FAILs its requirement in real time on the embedded bus (a run the bench itself could
    not keep the pace of is not judged: `hil test` runs it again, up to three attempts)."""
    select, requirement = RT_DEFECTS[defect]
    doc = _hil_test("--clock", "realtime", "--rt", "--defect", defect, "-k", select,
                    "--out", str(tmp_path))
    if not doc["checks"]:
        pytest.skip(f"{defect}: no real-time run the bench kept the pace of, in 3 attempts: "
                    f"{[t['reason'] for t in doc['tests']]}")
    assert requirement in doc["failed_requirements"], doc["checks"]
    relaxed = [c for c in doc["checks"] if c["name"] == requirement and "real time" in (c["note"] or "")]
    if requirement in ("ECU-T02", "ECU-S05"):       # failed against the machine's allowance
        assert relaxed and all("the machine during the run" in c["note"] for c in relaxed)
    if requirement == "ECU-T02":                    # late by design, not by the machine
        late = re.search(r"(\d+) of (\d+) late answers attributed", relaxed[0]["note"])
        assert int(late.group(2)) - int(late.group(1)) == relaxed[0]["measured"] > relaxed[0]["limit"]
    # a FAIL is never run again: each test's runs took the attempts the table says, the last judged
    assert all(t["attempts"] for t in doc["tests"] if t["outcome"] != "skipped")


class _FirstNotJudged(Bench):
    """A bench whose first run is not judged, as a machine too busy for the bench makes it: the
    run happens, then its pace gate refuses it."""

    refused = False

    def _check_pace(self, pace, latency):
        if not self.refused:
            self.refused = True
            raise NotJudged("not judged on purpose (the test's)")
        super()._check_pace(pace, latency)


@pytest.mark.slow
def test_a_run_again_after_one_not_judged_is_judged_as_a_first_run():
    """The run again of the acceptance suite's clean run (same stimulus, same length) once its
    first attempt was not judged: the ECU ran on between them, SAFE plant_timeout, its timer
    answering on the first attempt's last TICK (a `hil test --rt` FAILed ECU-T01 with 2 extra
    answers and ECU-M02 with 0.3 s). The run again must begin with the bench's START and hold
    only answers to its own PLANT_STATEs, one each, as a first run does."""
    from hil import Step
    from hil.testing import realbus
    from hil.transport.connect import embedded_bus

    with embedded_bus() as bus:
        try:
            bench = _FirstNotJudged(bus=bus.spec, clock="realtime", rt=True)
            bench.stimulate(gap_ref=Step(at=0.05, before=150e-6, after=200e-6))
            try:
                r = bench.run(0.35)
            except NotJudged as exc:
                pytest.skip(f"no attempt after the first was judged either (the machine): {exc}")
        finally:
            realbus.close_all()
    assert r.attempts >= 2
    frames = r.log.frames
    assert frames[0].name == "BENCH_CONTROL"
    lat = r.observations.latency
    assert (lat["extra"], lat["unanswered"]) == (0, 0)
    asked: set[int] = set()
    for f in frames:            # in bus order: every answer after its PLANT_STATE
        if f.name == "PLANT_STATE":
            asked.add(int(f.values["TICK"]))
        elif f.name == "ECU_STATUS":
            assert int(f.values["TICK"]) in asked, f
