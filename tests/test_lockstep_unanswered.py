"""In lockstep, answers that do not come are a finding: an external ECU that answers three ticks
late (tests/late_ecu.py) ends `hil run` and the acceptance suite at once, FAIL, naming the ECU
and the ticks, instead of waiting out ``bench.lockstep_timeout`` at every tick."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.config import load
from hil.runtime.process import terminate
from hil.transport.connect import embedded_bus

LATE_ECU = Path(__file__).with_name("late_ecu.py")
#: What the failure must say: the message, its sender, the ticks it left unanswered.
SAYS = "no ECU_STATUS from ECU answering ticks 0, 1, 2"


@pytest.fixture
def late_ecu():
    """The bus spec of an ECU three ticks late, READY on it; ended by pid afterwards."""
    with embedded_bus() as bus:
        proc = subprocess.Popen([sys.executable, str(LATE_ECU), bus.spec, "3", str(os.getpid())],
                                stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
        try:
            assert "ready" in proc.stderr.readline()
            yield bus.spec
        finally:
            terminate(proc, 2.0)
            proc.stderr.close()


@pytest.mark.slow
def test_hil_run_ends_fail_naming_the_ecu_and_the_ticks(late_ecu, tmp_path):
    limit = load().bench.lockstep_expired_max
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "hil", "run", "--ecu", "external", "--bus", late_ecu,
                           "--clock", "lockstep", "--duration", "2", "--no-mf4", "--no-figures",
                           "--json", "--out", str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=120)
    wall = time.monotonic() - t0
    doc = json.loads(proc.stdout)
    assert proc.returncode == 1 and doc["verdict"]["verdict"] == "FAIL"
    assert SAYS in doc["exit_reason"] and f"{limit} answer waits" in doc["exit_reason"]
    assert doc["ticks"] == limit                  # the plant stopped at the limit, not at 2000
    assert "Traceback" not in proc.stderr
    assert wall < 60.0, wall                      # not 2000 ticks x 2 s


@pytest.mark.slow
def test_the_acceptance_suite_against_it_ends_within_a_minute(late_ecu, tmp_path):
    """Its first run is judged (ECU-T01 FAILs, naming the silence); every later test fails at
    once with the plant's line naming the ECU and the ticks, without waiting again."""
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "hil", "test", "--ecu", "external", "--bus", late_ecu,
                           "--clock", "lockstep", "--json", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    wall = time.monotonic() - t0
    doc = json.loads(proc.stdout)
    assert proc.returncode == 1 and not doc["passed"] and "ECU-T01" in doc["failed_requirements"]
    # every test failed, but those that judge real time only (skipped in lockstep, at once) and
    # those that judge only diagnostics of the first run (ECU-D: its UDS answers, which the late
    # ECU_STATUS does not touch)
    judged = {}
    for c in doc["checks"]:
        judged.setdefault(c["test"], set()).add(c["name"])
    others = [t for t in doc["tests"] if t["outcome"] != "failed"]
    assert all((t["outcome"] == "skipped" and "real time only" in t["reason"])
               or (t["outcome"] == "passed" and judged.get(t["test"])
                   and all(n.startswith("ECU-D") for n in judged[t["test"]]))
               for t in others), others
    failed = [t for t in doc["tests"] if t["outcome"] == "failed"]
    assert failed
    reasons = [t["reason"] for t in failed]
    assert all(SAYS in r or "stopped answering" in r for r in reasons), reasons
    assert any(SAYS in r for r in reasons)
    assert wall < 60.0, wall
