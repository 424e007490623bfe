"""The diagnostic interface as stated: the ISO-TP frames in the DBC and the codec, the
description (hil/contract/diagnostics.yaml) and its generated ICD tables, the bus load."""

from __future__ import annotations

import can
import pytest
import yaml

from hil.config import load
from hil.contract import diag_icd
from hil.contract.busload import bus_load, fd_frame_time
from hil.contract.codec import PDU, Codec, Receiver, load_database
from hil.contract.diagnostics import DescriptionError, load_description, parse

DESC = load_description()


def test_diagnostic_frames_in_the_dbc():
    """ECU-D01: physical 0x7E0 and functional 0x7DF requests, response 0x7E8, 64-byte CAN FD
    frames without E2E; the codec carries their bytes and accepts every CAN FD length up to 64."""
    db = load_database()
    codec = Codec(db)
    ids = {n: db.get_message_by_name(n) for n in (DESC.request_physical, DESC.request_functional,
                                                  DESC.response)}
    assert {n: m.frame_id for n, m in ids.items()} == {"DIAG_REQ_PHYS": 0x7E0, "DIAG_REQ_FUNC": 0x7DF,
                                                       "DIAG_RESP": 0x7E8}
    assert all(m.is_fd and m.length == DESC.frame_length == 64 for m in ids.values())
    assert ids["DIAG_RESP"].senders == ["ECU"] and ids["DIAG_REQ_PHYS"].senders == ["TESTER"]
    rx = Receiver(codec, ["DIAG_REQ_PHYS"])
    for n in (1, 8, 12, 20, 48, 64):
        frame = codec.encode("DIAG_REQ_PHYS", {PDU: bytes([0x10] + [0xCC] * (n - 1))})
        assert frame.arbitration_id == 0x7E0 and frame.is_fd and len(frame.data) == n
        assert rx.update(frame, 0.0) == "DIAG_REQ_PHYS"
        assert rx.values("DIAG_REQ_PHYS") == {PDU: bytes(frame.data), "N_PCI_TYPE": 1}
    for n in (9, 13, 65):
        with pytest.raises(ValueError):
            codec.encode("DIAG_REQ_PHYS", {PDU: bytes(n)})
        bad = can.Message(arbitration_id=0x7E0, is_extended_id=False, is_fd=True, data=bytes(n))
        assert rx.update(bad, 0.0) is None
    assert rx.stats()["malformed"] == 3 and rx.stats()["crc_errors"] == 0


def test_diagnostic_traffic_in_the_worst_case_bus_load():
    """ECU-D30: each diagnostic frame counted at 64 bytes once per GenMsgDelayTime; the ECU's
    flow control asks the tester for the same gap (STmin)."""
    cfg = load()
    report = bus_load(load_database(), cfg.bus)
    rows = {r["name"]: r for r in report["messages"]}
    frame = fd_frame_time(64, cfg.bus.bitrate, cfg.bus.data_bitrate)
    for name, gap_ms in (("DIAG_REQ_PHYS", DESC.stmin_ms), ("DIAG_RESP", DESC.stmin_ms),
                         ("DIAG_REQ_FUNC", 10)):
        assert rows[name]["event"] and rows[name]["cycle_ms"] == gap_ms
        assert rows[name]["load"] == pytest.approx(frame / (gap_ms / 1000))
    assert report["total"] < cfg.bus.max_load
    diag = sum(rows[n]["load"] for n in ("DIAG_REQ_PHYS", "DIAG_RESP", "DIAG_REQ_FUNC"))
    assert diag > 0.15


def test_description_and_its_icd_tables():
    """ECU-D20: the DTCs one per fault, codes unique; the services the server serves are the
    description's; the committed ICD has the generated tables."""
    from pathlib import Path

    from hil.contract.enums import EcuFault
    from hil.contract.icd import splice

    faults = {f.name.lower() for f in EcuFault if f.name != "NONE"}
    names = {d.name for d in DESC.dtcs}
    assert faults <= names and {"gap_tracking", "e2e_gap_cmd", "e2e_plant_state"} <= names
    assert DESC.dtc("command_timeout").label == "C1001-87"
    doc = (Path(__file__).resolve().parents[1] / "docs" / "ecu_interface.md").read_text(encoding="utf-8")
    assert splice(doc, diag_icd.render(DESC), diag_icd.BEGIN, diag_icd.END) == doc, "run `hil dbc doc`"
    table = doc.split(diag_icd.BEGIN)[1]
    for d in DESC.dtcs:
        assert f"| {d.label} | 0x{d.code:06X} | {d.name} |" in table
    for did in DESC.dids.values():
        assert f"| 0x{did.id:04X} | {did.name} |" in table


def test_a_broken_description_is_refused():
    from importlib import resources

    doc = yaml.safe_load(resources.files("hil.contract").joinpath("diagnostics.yaml").read_text())
    doc["timing"]["p2"] = 3.0                   # above P2*
    with pytest.raises(DescriptionError):
        parse(doc)
    doc = yaml.safe_load(resources.files("hil.contract").joinpath("diagnostics.yaml").read_text())
    doc["dtcs"].append(dict(doc["dtcs"][0]))
    with pytest.raises(DescriptionError):
        parse(doc)
    doc = yaml.safe_load(resources.files("hil.contract").joinpath("diagnostics.yaml").read_text())
    del doc["security"]
    with pytest.raises(DescriptionError):
        parse(doc)


def test_every_diagnostic_statement_is_mapped_to_tests_that_exist():
    """docs/diagnostics.md: each ECU-D statement there (those no run judges; the ICD has the
    others) in its traceability table, each test there; none stated in both documents."""
    import ast
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    text = (root / "docs" / "diagnostics.md").read_text(encoding="utf-8")
    stated = set(re.findall(r"\*\*(ECU-D\d\d)\*\*", text))
    table = dict(re.findall(r"^\| (ECU-D\d\d) \| (.+) \|$", text, flags=re.M))
    assert len(stated) >= 5 and stated == set(table)
    icd = (root / "docs" / "ecu_interface.md").read_text(encoding="utf-8")
    assert not stated & set(re.findall(r"\*\*(ECU-D\d\d)\*\*", icd))
    for ident, refs in table.items():
        for ref in refs.split("; "):
            file, _, func = ref.partition("::")
            tree = ast.parse((root / "tests" / file).read_text(encoding="utf-8"))
            assert func in {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}, (ident, ref)


def test_a_tester_on_the_bus_is_no_foreign_traffic():
    """hil run beside hil diag: the tester's ISO-TP frames (any CAN FD length up to 64, no E2E)
    are frames their DBC sender may send; a 13-byte one is not."""
    from hil.bench.foreign import foreign_kind

    codec = Codec(load_database())
    for n in (3, 8, 20, 64):
        frame = codec.encode("DIAG_REQ_PHYS", {PDU: bytes([0x02, 0x3E, 0x00] + [0xCC] * (n - 3))})
        assert foreign_kind(codec, frame, "DIAG_REQ_PHYS") is None
    odd = can.Message(arbitration_id=0x7E0, is_extended_id=False, is_fd=True, data=bytes(13))
    assert foreign_kind(codec, odd, "DIAG_REQ_PHYS") == "unexpected_senders"
