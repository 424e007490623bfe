"""``hil diag`` (udsoncan's client on can-isotp) against ``hil ecu`` on the embedded bus, and
without an ECU: JSON, exit codes, one-line errors naming the NRC or the missing answer."""

from __future__ import annotations

import time

import pytest
from bench_helpers import hil_json, hub, node

from hil.cli import main
from hil.contract.diagnostics import load_description
from hil.runtime.node import version_parts

DESC = load_description()


@pytest.fixture(scope="module")
def ecu_bus(tmp_path_factory):
    """``hil ecu`` alone on a fresh embedded bus, READY; yields the bus spec."""
    log = tmp_path_factory.mktemp("diag") / "ecu.log"
    with hub() as spec, node("ecu", "--bus", spec, "--max-seconds", "120", log=log) as proc:
        deadline = time.monotonic() + 30
        while "ready on" not in log.read_text() and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()
            time.sleep(0.1)
        yield spec


def test_identification_against_hil_ecu_on_the_embedded_bus(ecu_bus):
    """ECU-D11 over the bus: the identification DIDs, the version of HEARTBEAT_ECU."""
    code, doc, err = hil_json("diag", "identification", "--bus", ecu_bus, timeout=30)
    assert code == 0, err
    major, minor = version_parts()
    assert doc == {"ok": True, "part_number": {"text": DESC.part_number},
                   "software_version": {"major": major, "minor": minor},
                   "serial_number": {"text": DESC.serial}}


@pytest.mark.slow
def test_calibration_write_routine_and_dtcs_over_the_bus(ecu_bus):
    code, doc, err = hil_json("diag", "write", "safe_watchdog", "value=6", "--bus", ecu_bus, timeout=30)
    assert code == 0 and doc["written"], err
    code, doc, _ = hil_json("diag", "read", "safe_watchdog", "--bus", ecu_bus, timeout=30)
    assert doc["safe_watchdog"] == {"value": 6}
    code, doc, err = hil_json("diag", "routine", "valve_self_test", "--bus", ecu_bus, timeout=30)
    assert code == 0 and doc["status"] == "passed" and doc["steps_done"] == 10, (doc, err)
    code, doc, _ = hil_json("diag", "dtc", "--bus", ecu_bus, timeout=30)
    assert code == 0 and len(doc["dtcs"]) == len(DESC.dtcs)
    assert all(d["status"] == "0x50" and d["occurrences"] == 0 for d in doc["dtcs"])


def test_a_negative_response_names_its_code_and_exits_1(ecu_bus):
    code, doc, err = hil_json("diag", "read", "0x0200", "--bus", ecu_bus, timeout=30)
    assert code == 0
    code, doc, err = hil_json("diag", "clear", "--dtc", "0x123456", "--bus", ecu_bus, timeout=30)
    assert code == 1 and doc == {"ok": False, "error": doc["error"]}
    assert "0x31 RequestOutOfRange" in err and len(err.strip().splitlines()) == 1


def test_no_ecu_is_no_answer_within_p2_and_exit_1():
    with hub() as spec:
        code, doc, err = hil_json("diag", "identification", "--bus", spec, timeout=30)
    assert code == 1 and doc["ok"] is False
    assert "no answer from the ECU within P2" in err and "Traceback" not in err


def test_bad_input_exits_2(capsys):
    assert main(["diag", "read", "no_such_did", "--bus", "udp_loopback:239.74.163.2:1"]) == 2
    assert "unknown DID" in capsys.readouterr().err
    assert main(["diag", "identification"]) == 2


def test_kernel_stack_needs_socketcan(capsys):
    assert main(["diag", "identification", "--bus", "udp_loopback:239.74.163.2:1",
                 "--stack", "kernel"]) == 2
    assert "SocketCAN only" in capsys.readouterr().err
