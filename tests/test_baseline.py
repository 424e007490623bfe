"""`hil test --baseline DIR` (issue 24): each check's measured value against a baseline run's, what
moved beyond regression.tolerance_pct reported even where both PASS, in the JSON, the JUnit XML
and the HTML report."""

from __future__ import annotations

import json
import subprocess
import xml.etree.ElementTree as ET

from bench_helpers import HIL

from hil.cli import main
from hil.testing.baseline import compare, junit_properties

SELECT = "goes_safe and S05"      # one suite test: a GAP_CMD silence, SAFE and the valve open


def _check(name, measured, verdict="PASS", test="t", unit="s"):
    return {"name": name, "test": test, "unit": unit, "measured": measured, "verdict": verdict}


def test_values_matched_by_test_requirement_unit_and_order():
    base = [_check("ECU-M02", 1.1e-3), _check("ECU-S06", 1.0, unit=""), _check("ECU-S06", 0.0, unit=""),
            _check("ECU-T01", 0.0, unit="extra"), _check("ECU-X", 1.0, test="gone")]
    now = [_check("ECU-M02", 1.6e-3), _check("ECU-S06", 1.0, unit=""), _check("ECU-S06", 0.5, unit=""),
           _check("ECU-T01", None, "FAIL", unit="extra"), _check("ECU-Y", 1.0, test="new")]
    reg = compare(base, now, 10.0, "base")
    moved = {(m.name, m.baseline, m.measured) for m in reg.moved}
    assert moved == {("ECU-M02", 1.1e-3, 1.6e-3), ("ECU-S06", 0.0, 0.5), ("ECU-T01", 0.0, None)}
    assert reg.compared == 4 and reg.only_baseline == ["ECU-X (gone)"] and reg.only_now == ["ECU-Y (new)"]
    m02 = next(m for m in reg.moved if m.name == "ECU-M02")
    assert m02.text == "ECU-M02 1.1 ms → 1.6 ms (+31 %, PASS → PASS, t)"
    # within the tolerance nothing moves
    assert compare([_check("ECU-M02", 1.00)], [_check("ECU-M02", 1.09)], 10.0).moved == []


def test_a_defect_that_still_passes_a_check_moves_its_value(tmp_path, capsys):
    """slow_tracking (the reference through a 10 ms lag) still PASSes ECU-S06 (the valve open in
    SAFE) but opens it less far than the clean ECU did: reported at a tolerance of 0.5 %."""
    base = tmp_path / "base"
    proc = subprocess.run([*HIL, "test", "-k", SELECT, "--out", str(base), "-q"], capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = tmp_path / "new"
    proc = subprocess.run([*HIL, "test", "-k", SELECT, "--defect", "slow_tracking", "--baseline",
                           str(base), "--set", "regression.tolerance_pct=0.5", "--out", str(out),
                           "--json"], capture_output=True, text=True, timeout=240)
    doc = json.loads(proc.stdout)
    reg = doc["regression"]
    assert reg["tolerance_pct"] == 0.5 and reg["compared"] == len(doc["checks"])
    opened = [m for m in reg["moved"] if m["name"] == "ECU-S06" and m["unit"] == ""]
    assert opened, reg["moved"]
    m = opened[0]
    assert m["verdicts"] == ["PASS", "PASS"] and m["measured"] < m["baseline"]
    assert f"{m['change_pct']:+.0f} %" in m["text"]
    cases = {c.get("name"): c for c in ET.parse(out / "junit.xml").getroot().iter("testcase")}
    props = [p.get("value") for p in cases[m["test"]].iter("property") if p.get("name") == "hil_moved"]
    assert m["text"] in props
    html = (out / "report.html").read_text()
    assert "Against the baseline" in html and "ECU-S06" in html
    assert json.loads((out / "verdicts.json").read_text())["regression"]["moved"] == reg["moved"]


def test_junit_properties_leave_a_file_without_the_test_alone(tmp_path):
    path = tmp_path / "junit.xml"
    path.write_text('<testsuites><testsuite name="s"><testcase name="other"/></testsuite></testsuites>')
    reg = compare([_check("ECU-M02", 1.0)], [_check("ECU-M02", 2.0)], 10.0, "b")
    junit_properties(path, reg)
    root = ET.parse(path).getroot()
    assert {p.get("name") for p in root.iter("property")} == {
        "hil.baseline", "hil.baseline.tolerance_pct", "hil.baseline.compared", "hil.baseline.moved"}
    junit_properties(tmp_path / "missing.xml", reg)          # nothing written, no error


def test_a_baseline_that_is_not_one_exits_2(tmp_path, capsys):
    (tmp_path / "verdicts.json").write_text("{}")
    for where in (tmp_path / "nowhere", tmp_path):
        rc = main(["test", "--baseline", str(where), "--out", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert rc == 2 and "--baseline" in err and "Traceback" not in err
