"""docs/ecu_interface.md against the DBC, the README, the tests and the firmware: one contract."""

from __future__ import annotations

import ast
import re
import shutil
import time
from pathlib import Path

import can
import pytest
from test_ecu import logic_ecu

from firmware_sim.defects import DEFECT_NAMES
from hil.cli import main
from hil.contract import e2e
from hil.contract.codec import Codec, load_database
from hil.contract.enums import EcuState, Mode, NodeState
from hil.contract.icd import BEGIN, END, ecu_messages, render, splice
from hil.runtime.node import Runtime

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ecu_interface.md"
TEXT = DOC.read_text(encoding="utf-8")


def test_committed_document_has_the_dbc_tables():
    """The generated section equals what the DBC gives now: signals, units, ranges, cycles,
    DataIDs and every DBC comment are the document's."""
    assert splice(TEXT, render(load_database())) == TEXT, "run `hil dbc doc` and commit"


def test_document_covers_every_frame_and_signal_of_the_ecu():
    db = load_database()
    rx, tx = ecu_messages(db)
    assert {m.name for m in rx} == {"BENCH_CONTROL", "PLANT_STATE", "GAP_CMD", "DIAG_REQ_PHYS",
                                    "DIAG_REQ_FUNC"}
    assert {m.name for m in tx} == {"ECU_STATUS", "HEARTBEAT_ECU", "DIAG_RESP"}
    generated = TEXT.split(BEGIN)[1].split(END)[0]
    for m in rx + tx:
        assert f"#### {m.name}" in generated
        for s in m.signals:
            assert f"| {s.name} |" in generated
            if s.name not in ("E2E_CRC", "E2E_COUNTER") and m.name in ("GAP_CMD", "ECU_STATUS"):
                assert s.comment, f"{m.name}.{s.name} has no meaning in the DBC"


def _tests_in(file: str) -> set[str]:
    tree = ast.parse((ROOT / "tests" / file).read_text(encoding="utf-8"))
    return {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}


SUITE = ROOT / "hil" / "testing" / "suite"
IDENT = re.compile(r"^ECU-[A-Z]\d\d$")


def suite_checks(files: dict[str, str] | None = None) -> dict[str, set[str]]:
    """``"file::test" -> the requirement ids it checks`` for every test of the acceptance suite:
    the ids written in its body, and those of the module-level tables it reads (the parameters of
    a parametrized test). ``files``: name -> source, default the suite's own files."""
    if files is None:
        files = {f.name: f.read_text(encoding="utf-8") for f in sorted(SUITE.glob("test_*.py"))}
    out: dict[str, set[str]] = {}
    for name, text in files.items():
        tree = ast.parse(text)

        def ids(node: ast.AST) -> set[str]:
            return {c.value for c in ast.walk(node) if isinstance(c, ast.Constant)
                    and isinstance(c.value, str) and IDENT.match(c.value)}

        tables = {t.id: ids(n.value) for n in tree.body if isinstance(n, ast.Assign)
                  for t in n.targets if isinstance(t, ast.Name)}
        for n in tree.body:
            if isinstance(n, ast.FunctionDef) and n.name.startswith("test_"):
                found = ids(n)
                for c in ast.walk(n):
                    if isinstance(c, ast.Name) and c.id in tables:
                        found |= tables[c.id]
                out[f"{name}::{n.name}"] = found
    return out


def _table(text: str) -> dict[str, tuple[list[str], list[str]]]:
    rows = re.findall(r"^\| (ECU-[A-Z]\d\d) \| (.+?) \| (.+?) \|$", text, flags=re.M)
    return {i: ([r for r in acc.split("; ") if r != "—"], [r for r in unit.split("; ") if r != "—"])
            for i, acc, unit in rows}


def untraced(text: str, checks: dict[str, set[str]]) -> list[str]:
    """What is wrong with the traceability of ``text`` against the suite's ``checks``: each
    statement without an acceptance test, each listed test that is not in the suite or does not
    check that statement's id, each statement absent from the table or the table's absent from
    the statements."""
    stated = set(re.findall(r"\*\*(ECU-[A-Z]\d\d)\*\*", text))
    table = _table(text)
    problems = [f"{i}: stated, not in the table" for i in sorted(stated - set(table))]
    problems += [f"{i}: in the table, not stated" for i in sorted(set(table) - stated)]
    for ident, (acceptance, _) in sorted(table.items()):
        if not acceptance:
            problems.append(f"{ident}: no acceptance test")
        for test in acceptance:
            if test not in checks:
                problems.append(f"{ident}: {test} is not a test of the suite")
            elif ident not in checks[test]:
                problems.append(f"{ident}: {test} checks no {ident}")
    return problems


def test_every_statement_is_judged_by_an_acceptance_test():
    """Each numbered statement: at least one acceptance test of `hil test` that checks its id
    (a requirement check that can fail for it), as the table says; and the table is complete."""
    stated = set(re.findall(r"\*\*(ECU-[A-Z]\d\d)\*\*", TEXT))
    assert len(stated) >= 36
    assert untraced(TEXT, suite_checks()) == []


def test_traceability_fails_for_a_statement_without_an_acceptance_test():
    checks = suite_checks()
    assert untraced(TEXT.replace("| ECU-S08 | test_ecu_acceptance.py::test_power_up_and_stop |",
                                 "| ECU-S08 | — |"), checks) == ["ECU-S08: no acceptance test"]
    # the test listed exists, but no longer checks the id: a check removed from the suite
    no_s08 = {t: ids - {"ECU-S08"} for t, ids in checks.items()}
    assert untraced(TEXT, no_s08) == [
        "ECU-S08: test_ecu_acceptance.py::test_power_up_and_stop checks no ECU-S08"]
    new = TEXT.replace("## Commands", "- **ECU-C99** A new statement.\n\n## Commands")
    assert untraced(new, checks) == ["ECU-C99: stated, not in the table"]
    parametrized = suite_checks({"t.py": 'T = {"ECU-X01": 1}\ndef test_a(r):\n    T[r]\n'})
    assert parametrized == {"t.py::test_a": {"ECU-X01"}}


def test_every_unit_test_listed_exists():
    for ident, (_, units) in _table(TEXT).items():
        for ref in units:
            file, _, func = ref.partition("::")
            assert (ROOT / "tests" / file).exists(), (ident, ref)
            if func:
                assert func in _tests_in(file), (ident, ref)


def test_the_suite_names_every_statement():
    """The verdict table's statements (hil.testing.requirements) are the document's, and every
    id the suite checks is one of them."""
    from hil.testing.requirements import REQUIREMENTS

    stated = set(re.findall(r"\*\*(ECU-[A-Z]\d\d)\*\*", TEXT))
    assert set(REQUIREMENTS) == stated
    assert set().union(*suite_checks().values()) <= stated


def test_seeded_defects_are_the_firmware_s():
    section = TEXT.split("### Seeded defects")[1]
    listed = re.findall(r"^\| (\w+) \| ECU-", section, flags=re.M)
    assert tuple(listed) == DEFECT_NAMES


def test_no_contradiction_on_the_answer_tick():
    """ECU_STATUS.TICK is the PLANT_STATE tick it answers: DBC, README, document, firmware."""
    db = load_database()
    status = db.get_message_by_name("ECU_STATUS")
    assert "PLANT_STATE" in status.comment and "PLANT_STATE" in status.get_signal_by_name("TICK").comment
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    firmware = (ROOT / "firmware_sim" / "ecu.py").read_text(encoding="utf-8")
    dbc = (ROOT / "hil" / "contract" / "active_damper.dbc").read_text(encoding="utf-8")
    section = readme.split("## With the real ECU")[1].split("\n## ")[0]
    for text in (readme, TEXT, firmware, dbc):
        assert "GAP_CMD tick it answers" not in text
    for text in (section, firmware):
        assert "answer_ticks" not in text                     # the ECU knows no bench setting
    assert "docs/ecu_interface.md" in section and "PLANT_STATE" in section


def test_hil_dbc_doc_check(tmp_path, capsys):
    copy = tmp_path / "icd.md"
    shutil.copy(DOC, copy)
    assert main(["dbc", "doc", "--check", "--out", str(copy)]) == 0
    copy.write_text(TEXT.replace("| ECU_STATUS | 0x120", "| ECU_STATUS | 0x121"), encoding="utf-8")
    assert main(["dbc", "doc", "--check", "--out", str(copy)]) == 1
    assert main(["dbc", "doc", "--out", str(copy)]) == 0
    assert copy.read_text(encoding="utf-8") == TEXT
    copy.write_text("no markers", encoding="utf-8")
    assert main(["dbc", "doc", "--out", str(copy)]) == 2
    assert "generated section" in capsys.readouterr().err


def test_heartbeat_counts_every_dropped_frame():
    """ECU-E09: a bad CRC, a repeated counter and a wrong length are three E2E errors."""
    codec = Codec(load_database())
    ecu, _, _ = logic_ecu()
    with can.Bus(interface="virtual", channel="icd") as a, can.Bus(interface="virtual", channel="icd") as b:
        runtime = Runtime(ecu, a, codec, clock="lockstep")
        good = codec.encode("GAP_CMD", {"TICK": 0, "MODE": Mode.ACTIVE, "GAP_REF": 1e-4,
                                        "C_OPT": 0.0})
        bad = bytearray(good.data)
        bad[e2e.CRC_BYTE] ^= 1
        frames = [good, good, *(can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                                            is_fd=True, data=d) for d in (bad, good.data[:8]))]
        for msg in frames:
            runtime.receiver.update(msg, 0.0)
        runtime.heartbeat()
        hb = b.recv(timeout=1.0)
    assert hb is not None
    assert codec.decode(hb)[1]["E2E_ERRORS"] == 3


@pytest.mark.parametrize("name", ["ECU_STATUS", "GAP_CMD", "PLANT_STATE"])
def test_dbc_comment_of_every_cyclic_ecu_frame_states_its_tick(name):
    assert "TICK" in load_database().get_message_by_name(name).comment


def test_heartbeat_every_cycle_init_then_ready():
    """ECU-T03: HEARTBEAT_ECU at its GenMsgCycleTime, STATE init before power-up is done, then
    ready (counted against the run's own wall time: the machine may be loaded)."""
    codec = Codec(load_database())
    cycle = codec.cycle_time("HEARTBEAT_ECU")
    ecu, _, _ = logic_ecu()
    ecu.state = NodeState.INIT
    ecu.ecu_state = EcuState.INIT
    with can.Bus(interface="virtual", channel="hb") as a, can.Bus(interface="virtual", channel="hb") as b:
        runtime = Runtime(ecu, a, codec, clock="lockstep")
        t0 = time.perf_counter()
        runtime.run(max_seconds=3.5 * cycle)
        wall = time.perf_counter() - t0
        beats = []
        while (msg := b.recv(timeout=0.0)) is not None:
            decoded = codec.decode(msg)
            if decoded and decoded[0] == "HEARTBEAT_ECU":
                beats.append(decoded[1]["STATE"])
    due = int(wall / cycle) + 1                 # at 0, cycle, 2 cycle, ... while running
    # plus the one sent on the way out; a stall of the machine may skip one, never add one
    assert due - 2 <= len(beats) - 1 <= due
    assert beats[0] == NodeState.INIT and set(beats[1:]) == {NodeState.READY}
