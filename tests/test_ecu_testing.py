"""Stimuli, scenario files, observers, verdicts, the Bench API and `hil test` (virtual time)."""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from hil import Bench, Check, Ramp, Sine, Step, Table, Verdict, load_scenario
from hil.bench.stimuli import profile_from_dict
from hil.bench.verdicts import judge_run
from hil.config import ConfigError
from hil.contract.enums import EcuFault, EcuState


def test_profiles():
    assert Step(0.1, 1.0, 2.0)(0.099) == 1.0 and Step(0.1, 1.0, 2.0)(0.1) == 2.0
    assert Ramp(0.0, 1.0, 0.0, 10.0)(0.25) == pytest.approx(2.5)
    assert Sine(1.0, 2.0, 1.0)(0.25) == pytest.approx(3.0)
    assert Table((0.0, 1.0), (0.0, 4.0))(0.5) == pytest.approx(2.0)
    assert profile_from_dict(3)(9.0) == 3.0


def test_csv_profile(tmp_path):
    (tmp_path / "ref.csv").write_text("t,gap\n0,1e-4\n0.1,5e-4\n")
    prof = profile_from_dict({"kind": "csv", "file": "ref.csv"}, tmp_path)
    assert prof(0.05) == pytest.approx(3e-4)


def test_scenario_file(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("duration: 0.3\nstimulus:\n  gap_ref: {kind: step, at: 0.05, before: 2.0e-4, "
                 "after: 7.0e-4}\nfaults:\n  - {kind: stop, message: GAP_CMD, start: 0.1, "
                 "duration: 0.02}\n")
    sc = load_scenario(p)
    assert sc.duration == 0.3 and sc.faults[0].kind == "stop" and sc.stimulus["gap_ref"](0.06) == 7e-4


def test_scenario_bench_runs_the_file(tmp_path, cfg):
    from hil import scenario_bench

    p = tmp_path / "s.yaml"
    p.write_text("duration: 0.06\nstimulus:\n  gap_ref: 1.5e-4\nfaults:\n"
                 "  - {kind: crc, message: GAP_CMD, start: 0.02, duration: 0.02}\n")
    r = scenario_bench(p, cfg=cfg).run()
    assert r.duration == 0.06 and r.observations.reactions[0]["safe_after_s"] == pytest.approx(5e-3)
    assert r.observations.e2e["GAP_CMD"]["crc_errors"] == 20


@pytest.mark.parametrize("text, where, what", [
    ("durashun: 1\n", ":1", "unknown key"),
    ("faults:\n  - kind: stop\n    message: GAP_CMD\n  - kind: drop\n    message: GAP_CMD\n"
     "    probability: 3\n", ":6", "must be in"),
    ("faults:\n  - {kind: stop, message: NOPE}\n", ":2", "unknown message"),
    ("stimulus:\n  gap_ref: {kind: steep}\n", ":2", "unknown profile kind"),
    ("faults:\n  - {kind: counter, message: GAP_CMD, mode: freeze, coun: 3}\n", ":2", "unknown param"),
])
def test_scenario_errors_name_file_and_line(tmp_path, text, where, what):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_scenario(p)
    assert f"{p}{where}" in str(exc.value) and what in str(exc.value)


def test_check_and_verdict():
    ok, bad = Check("a", 1.0, 2.0), Check("b", 3.0, 2.0, unit="ms")
    assert ok.passed and not bad.passed and not Check("c", None, 1.0).passed
    v = Verdict([ok, bad])
    assert not v.passed and v.reason() == "invalid: b: measured 3 ms, limit <= 2 ms"


def test_judge_run_names_each_limit(cfg):
    metrics = {"exit_reason": "completed", "late_fraction": 0.465, "answer_timeouts": 190, "ticks": 8000,
               "frames_lost": 0, "e2e_errors": 0, "rms_body_diff_pct": 1.0, "ecu_safe_entries": 2}
    v = judge_run(metrics, cfg.verdict)
    assert [c.name for c in v.failures] == ["late ticks", "expired answer waits",
                                            "unexpected SAFE entries"]
    clean = {**metrics, "late_fraction": 0.0, "answer_timeouts": 0, "ecu_safe_entries": 0}
    assert judge_run(clean, cfg.verdict).passed
    # The budget of expired waits is a share of the ticks: 8 of 8000 is within 0.1 %, 9 is not.
    assert judge_run({**clean, "answer_timeouts": 8}, cfg.verdict).passed
    assert not judge_run({**clean, "answer_timeouts": 9}, cfg.verdict).passed


def test_a_silent_bench_not_the_ecu_is_named_for_a_plant_timeout_safe(cfg):
    """Real time: a bench silent longer than the ECU's plant watchdog (the machine stalled) fails
    on that silence, and the ECU's plant_timeout SAFE entry, its right reaction, is not counted;
    a silence within the watchdog leaves the same entry unexpected; other entries always count."""
    watchdog = cfg.bench.safe_after_cycles

    def run(longest_ms: float, *faults: str) -> dict:
        return {"exit_reason": "completed", "late_fraction": 0.006, "answer_timeouts": 1,
                "ticks": 3000, "frames_lost": 0, "e2e_errors": 0, "ecu_safe_entries": len(faults),
                "ecu_state": {"safe_entries": [{"t": 2.77, "fault": f} for f in faults]},
                "cycle_times": {"PLANT_STATE": {"cycle_ms": 1.0, "period_ms": {"max": longest_ms}}}}

    stalled = judge_run(run(watchdog + 0.8, "plant_timeout"), cfg.verdict, watchdog)
    assert [c.name for c in stalled.failures] == ["the bench's longest silence"]
    assert stalled.reason() == (f"invalid: the bench's longest silence: measured {watchdog + 0.8:g} "
                                f"ticks, limit <= {watchdog} ticks")
    assert next(c for c in stalled.checks if c.name == "unexpected SAFE entries").measured == 0
    paced = judge_run(run(watchdog - 0.5, "plant_timeout"), cfg.verdict, watchdog)
    assert [c.name for c in paced.failures] == ["unexpected SAFE entries"]
    both = judge_run(run(watchdog + 0.8, "plant_timeout", "command_timeout"), cfg.verdict, watchdog)
    assert [c.name for c in both.failures] == ["the bench's longest silence", "unexpected SAFE entries"]
    # lockstep: no watchdog, no silence judged, every entry counts
    lockstep = judge_run(run(watchdog + 0.8, "plant_timeout"), cfg.verdict)
    assert [c.name for c in lockstep.failures] == ["unexpected SAFE entries"]


@pytest.fixture(scope="module")
def stop_run(cfg):
    bench = Bench(cfg)
    bench.stimulate(gap_ref=Step(at=0.02, before=2e-4, after=2.5e-4))
    bench.inject("stop", 0.06, "GAP_CMD", duration=0.02)
    return bench.run(0.12)


def test_bench_signals_on_the_bench_time_base(stop_run):
    t, gap = stop_run.signal("ECU_STATUS.GAP")
    assert len(t) == 120 and np.allclose(np.diff(t), 1e-3)
    assert gap[(t > 0.015) & (t < 0.02)] == pytest.approx(2e-4, rel=1e-3)
    assert stop_run["GAP_CMD.GAP_REF"].size == 120 - 20      # 20 ticks stopped


def test_observers_see_the_injected_fault(stop_run, cfg):
    obs = stop_run.observations
    entry = obs.ecu["safe_entries"][0]
    assert entry["fault"] == "command_timeout" and 0.06 < entry["t"] <= 0.06 + 6e-3
    assert obs.reactions[0]["safe_after_s"] == pytest.approx(entry["t"] - 0.06)
    assert obs.cycles["GAP_CMD"]["violations"]["slow"] == 1
    # the wrapper sits after the sender, whose counter ran on: one jump when frames return
    assert obs.e2e["GAP_CMD"]["jumps"] == 1 and obs.e2e["GAP_CMD"]["crc_errors"] == 0
    assert obs.latency["unanswered"] == 0
    assert obs.ecu["time_in_safe_s"] > 0.01
    _, state = stop_run.signal("ECU_STATUS.STATE")
    _, fault = stop_run.signal("ECU_STATUS.FAULT")
    assert set(fault[state == EcuState.SAFE]) == {EcuFault.COMMAND_TIMEOUT}


def test_bench_refuses_faults_on_the_ecu(cfg):
    from hil.bench.faults import FaultError

    with pytest.raises(FaultError, match="ECU under test"):
        Bench(cfg).inject("drop", 0.0, "ECU_STATUS")


USER_TEST = '''
from hil import Step

def test_gap_step(bench, hil):
    bench.stimulate(gap_ref=Step(at=0.02, before=200e-6, after=250e-6))
    r = bench.run(0.05)
    t, gap = r.signal("ECU_STATUS.GAP")
    hil.check("MY-1", gap[-1], {limit}, ">=", unit="m")
'''


@pytest.mark.parametrize("limit, outcome", [(240e-6, "passed"), (260e-6, "failed")])
def test_plugin_user_test(pytester, limit, outcome):
    pytester.makepyfile(USER_TEST.format(limit=limit))
    result = pytester.runpytest_inprocess(f"--junitxml={pytester.path}/j.xml")
    result.assert_outcomes(**{outcome: 1})
    if outcome == "failed":
        result.stdout.fnmatch_lines(["*MY-1: measured 0.00025 m, limit >= 0.00026 m*"])
    props = list(ET.parse(pytester.path / "j.xml").getroot().iter("property"))
    assert any(p.get("name") == "hil_requirement" and json.loads(p.get("value"))["name"] == "MY-1"
               for p in props)
    # its one run, judged at the first attempt (lockstep: there is no other)
    assert [p.get("value") for p in props if p.get("name") == "hil_attempts"] == ["1"]


pytest_plugins = ["pytester"]


@pytest.mark.slow
def test_hil_test_clean_ecu_cli(tmp_path):
    """`hil test`: the verdict table, JUnit XML and one HTML file; exit 0 only if all PASS."""
    proc = subprocess.run([sys.executable, "-m", "hil", "test", "--out", str(tmp_path), "--json"],
                          capture_output=True, text=True, timeout=300)
    doc = json.loads(proc.stdout)
    assert proc.returncode == (0 if doc["passed"] else 1)
    assert {c["name"] for c in doc["checks"]} >= {"ECU-T01", "ECU-T02", "ECU-M02", "ECU-S05",
                                                  "ECU-E01", "ECU-B01"}
    suites = ET.parse(tmp_path / "junit.xml").getroot()
    assert int(next(suites.iter("testsuite")).get("tests")) >= 10
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 5 and "src=\"http" not in html


def test_bus_log_marks_fault_edges(stop_run, tmp_path):
    """The ASC log keeps every frame (python-can reads it back) and each fault edge as an event
    line at its bench time; the sidecar has the same edges."""
    import can

    path = stop_run.save(tmp_path / "run")
    lines = [ln for ln in path.read_text().splitlines() if "hil fault" in ln]
    assert [ln.split()[0] for ln in lines] == ["0.060000", "0.080000"]
    assert sum(1 for _ in can.LogReader(str(path))) == len(stop_run.log.messages)
    edges = json.loads((tmp_path / "run.faults.json").read_text())
    assert [e["edge"] for e in edges] == ["start", "end"]


@pytest.mark.slow
def test_bus_lockstep_equals_in_process(cfg, stop_run):
    """The ECU as a process of its own on the embedded bus, in lockstep: the same frames' values
    and the same SAFE reaction as the whole bench in one process."""
    from hil.testing import realbus
    from hil.transport.connect import embedded_bus

    with embedded_bus() as bus:
        try:
            bench = Bench(cfg, bus=bus.spec)
            bench.stimulate(gap_ref=Step(at=0.02, before=2e-4, after=2.5e-4))
            bench.inject("stop", 0.06, "GAP_CMD", duration=0.02)
            r = bench.run(0.12)
        finally:
            realbus.close_all()
    assert r.observations.pace["answer_timeouts"] == 0
    assert r.observations.reactions[0]["safe_after_s"] == stop_run.observations.reactions[0]["safe_after_s"]
    np.testing.assert_allclose(r["ECU_STATUS.GAP"], stop_run["ECU_STATUS.GAP"], rtol=0, atol=1e-9)


def test_paused_controller_takes_the_ecu_safe_and_resumes(cfg):
    bench = Bench(cfg)
    bench.stimulate(gap_ref=2e-4)
    fault = bench.inject("node_pause", 0.03, duration=0.02, node="controller")
    r = bench.run(0.08)
    start, end = r.fault_window(fault.label)
    assert (start, end) == (0.03, 0.05)
    assert r.observations.reactions[0]["safe_after_s"] <= 6e-3
    t, _ = r.signal("GAP_CMD.GAP_REF")
    assert not np.any((t >= start + 1e-3) & (t < end))       # the paused node sent nothing
    assert r.observations.ecu["safe_entries"][0]["left_t"] <= end + 2e-3


@pytest.mark.parametrize("args, why", [
    (["--bus", "nonsense::"], "unknown python-can interface"),
    (["--ecu", "external"], "needs --bus"),
    (["--ecu", "external", "--bus", "vcan0", "--defect", "late_safe"], "needs --ecu emulated"),
    (["--clock", "realtime", "--attempts", "0"], "--attempts 0: at least 1"),
])
def test_hil_test_bad_input_exits_2(args, why):
    proc = subprocess.run([sys.executable, "-m", "hil", "test", *args], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and why in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_every_seeded_defect_is_caught(tmp_path):
    """Proof that the suite can fail: each seeded defect fails a requirement the clean ECU
    passes, and the clean ECU passes every one (`hil test --defects`)."""
    try:
        from firmware_sim.defects import DEFECT_NAMES
    except ImportError:
        pytest.skip("this firmware_sim has no seeded defects")
    proc = subprocess.run([sys.executable, "-m", "hil", "test", "--defects", "--json", "--out",
                           str(tmp_path)], capture_output=True, text=True, timeout=900)
    doc = json.loads(proc.stdout)
    assert set(doc["defects"]) == set(DEFECT_NAMES)       # every one of the firmware's defects
    assert doc["clean_failed"] == []
    assert {d: r["caught_by"] for d, r in doc["defects"].items() if not r["caught_by"]} == {}
    assert proc.returncode == 0


class _Checks:
    """A stand-in for the plugin's checker: records the checks instead of failing the test."""

    def __init__(self) -> None:
        self.checks: list[Check] = []

    def check(self, requirement, measured, limit, op="<=", unit="", note=""):
        c = Check(requirement, None if measured is None else float(measured), float(limit), op, unit, note)
        self.checks.append(c)
        return c


@pytest.mark.slow
def test_a_crashed_ecu_on_a_bus_is_named_within_seconds(cfg):
    """ECU-T01, ECU-T02: an ECU process that stops at its first PLANT_STATE (seeded defect crash)
    on the embedded bus in lockstep: the run ends after 3 expired waits of
    bench.lockstep_timeout, not after one per tick; the suite's gate FAILs ECU-T01 naming the
    silence; the next run of the session says at once that the ECU's process is gone."""
    import time

    from hil.testing import realbus
    from hil.testing.bench import BenchError
    from hil.testing.suite.gates import answering
    from hil.transport.connect import embedded_bus

    with embedded_bus() as bus:
        try:
            t0 = time.monotonic()
            r = Bench(cfg, bus=bus.spec, defect="crash").run(0.2)
            first = time.monotonic() - t0
            t1 = time.monotonic()
            with pytest.raises(BenchError, match="stopped answering"):
                Bench(cfg, bus=bus.spec, defect="crash").run(0.2)
            second = time.monotonic() - t1
        finally:
            realbus.close_all()
    waits = cfg.bench.lockstep_expired_max * cfg.bench.lockstep_timeout
    assert r.observations.pace["answer_timeouts"] == cfg.bench.lockstep_expired_max
    assert first < waits + 20.0 and second < 2.0          # (the ECU process starts in the first)
    gate = _Checks()
    answering(r, gate)
    [c] = gate.checks
    assert c.name == "ECU-T01" and not c.passed and "stopped answering" in c.note


def test_s07_fails_for_an_ecu_that_never_enters_safe(tmp_path):
    """ECU-S07 cannot pass for an ECU that never went SAFE (seeded defect never_safe): it has
    nothing to leave, the check is measured as none, a FAIL; the clean ECU passes it."""
    verdicts = {}
    for defect in ([], ["--defect", "never_safe"]):
        proc = subprocess.run([sys.executable, "-m", "hil", "test", "-k", "leaves_safe", "--json",
                               "--out", str(tmp_path), *defect], capture_output=True, text=True,
                              timeout=120)
        [s07] = [c for c in json.loads(proc.stdout)["checks"] if c["name"] == "ECU-S07"]
        verdicts[bool(defect)] = (s07["verdict"], s07["measured"], s07["note"])
    assert verdicts[False][0] == "PASS"
    assert verdicts[True][:2] == ("FAIL", None) and "never entered" in verdicts[True][2]
