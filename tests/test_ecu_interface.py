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
    assert {m.name for m in rx} == {"BENCH_CONTROL", "PLANT_STATE", "GAP_CMD"}
    assert {m.name for m in tx} == {"ECU_STATUS", "HEARTBEAT_ECU"}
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


def test_every_statement_is_mapped_to_a_test_that_exists():
    stated = set(re.findall(r"\*\*(ECU-[A-Z]\d\d)\*\*", TEXT))
    table = dict(re.findall(r"^\| (ECU-[A-Z]\d\d) \| (.+) \|$", TEXT, flags=re.M))
    assert len(stated) >= 30 and stated == set(table)
    for ident, refs in table.items():
        for ref in refs.split("; "):
            if ref == "acceptance":
                continue
            file, _, func = ref.partition("::")
            assert (ROOT / "tests" / file).exists(), (ident, ref)
            if func:
                assert func in _tests_in(file), (ident, ref)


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
