"""`hil test`'s reports name the device under test (issue 22): the ECU's identification read
over UDS, the contract's and the bench's versions, date and machine, in verdicts.json, the JUnit
properties and the HTML report; an ECU that does not answer is said to."""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET

from hil.contract.diagnostics import load_description
from hil.testing.traceability import identification_doc

DESC = load_description()


def _hil_test(tmp_path, *args):
    proc = subprocess.run([sys.executable, "-m", "hil", "test", "-k", "identification", "--json",
                           "--out", str(tmp_path), *args], capture_output=True, text=True, timeout=300)
    return proc, json.loads(proc.stdout)


def test_reports_carry_the_identification_read_over_uds(tmp_path):
    proc, doc = _hil_test(tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    trace = doc["traceability"]
    assert trace["ecu"] == {"answered": True, "part_number": DESC.part_number,
                            "software_version": "0.1", "serial": DESC.serial}
    assert trace["dbc"]["version"] == "active_damper 1.0" and len(trace["bench"]["config_sha256"]) == 16
    assert trace["date"] and trace["machine"]["host"]
    assert json.loads((tmp_path / "verdicts.json").read_text())["traceability"] == trace
    props = {p.get("name"): p.get("value") for p in ET.parse(tmp_path / "junit.xml").iter("property")}
    assert props["hil.ecu.part_number"] == DESC.part_number and props["hil.ecu.serial"] == DESC.serial
    assert props["hil.dbc.version"] == "active_damper 1.0"
    html = (tmp_path / "report.html").read_text()
    assert f"part {DESC.part_number}, software 0.1, serial {DESC.serial}" in html


def test_an_ecu_that_does_not_answer_is_said_so(tmp_path):
    proc, doc = _hil_test(tmp_path, "--defect", "crash")
    assert doc["traceability"]["ecu"] == {"answered": False, "why": "the ECU did not answer over UDS"}
    assert "no identification: the ECU did not answer over UDS" in (tmp_path / "report.html").read_text()


def test_identification_doc():
    assert identification_doc({0xF187: {"text": "P"}, 0xF189: {"major": 2, "minor": 7},
                               0xF18C: {"text": "S"}}) == {"answered": True, "part_number": "P",
                                                           "software_version": "2.7", "serial": "S"}
    assert identification_doc(None, "why")["why"] == "why"
