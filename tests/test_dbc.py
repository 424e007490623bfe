"""The DBC contract and `hil dbc check`."""

from __future__ import annotations

import json

import pytest

from hil.cli import main
from hil.commands.dbc import check
from hil.config import load
from hil.contract.busload import bus_load, classic_frame_bits, fd_frame_time
from hil.contract.codec import Codec, is_protected, load_database

SIGNALS = {
    "BENCH_CONTROL": {"COMMAND", "SCENARIO", "CLOCK"},
    "PLANT_STATE": {"TICK", "YS", "YR", "DYS", "DYR", "VX", "DEFLECTION", "ACC_BODY", "ACC_WHEEL"},
    "PLANT_ROAD": {"TICK", "ROAD_HEIGHT", "ROAD_VELOCITY", "DISTANCE"},
    "GAP_CMD": {"MODE", "TICK", "GAP_REF", "C_OPT"},
    "ECU_STATUS": {"STATE", "FAULT", "TICK", "GAP", "F_VALVE", "F_PZT"},
    **{f"HEARTBEAT_{n}": {"STATE", "VERSION_MAJOR", "VERSION_MINOR", "E2E_ERRORS", "LOST_FRAMES",
                          "LATE_TICKS"} for n in ("PLANT", "CONTROLLER", "ECU")},
}
#: The diagnostic ISO-TP frames (docs/diagnostics.md): event frames, no E2E, one signal.
TRANSPORT = {"DIAG_REQ_FUNC": 0x7DF, "DIAG_REQ_PHYS": 0x7E0, "DIAG_RESP": 0x7E8}


def test_messages_signals_and_e2e():
    db = load_database()
    codec = Codec(db)
    assert {m.name for m in db.messages} == set(SIGNALS) | set(TRANSPORT)
    for m in db.messages:
        if m.name in TRANSPORT:
            assert codec.transport(m.name) and m.frame_id == TRANSPORT[m.name]
            assert m.is_fd and m.length == 64 and not m.cycle_time and codec.data_id(m.name) is None
            assert [s.name for s in m.signals] == ["N_PCI_TYPE"]
            continue
        assert {s.name for s in m.signals} == SIGNALS[m.name] | {"E2E_CRC", "E2E_COUNTER"}
        assert m.is_fd and not m.is_extended_frame and m.cycle_time
        assert is_protected(m) and codec.data_id(m.name)
    protected = [n for n in codec.names if not codec.transport(n)]
    assert len({codec.data_id(n) for n in protected}) == len(protected)


def test_resolution_requirements():
    db = load_database()
    ps = db.get_message_by_name("PLANT_STATE")
    assert ps.get_signal_by_name("VX").scale <= 1e-6
    # quantization noise (step / sqrt 12) well under 0.5 % of a 1 mm RMS
    assert ps.get_signal_by_name("YS").scale / 12 ** 0.5 < 0.005 * 1e-3 / 10
    for msg, sig in (("GAP_CMD", "GAP_REF"), ("ECU_STATUS", "GAP")):
        assert db.get_message_by_name(msg).get_signal_by_name(sig).scale <= 1e-9


def test_frame_length_bounds():
    assert classic_frame_bits(8) == 135            # Davis et al. 2007, 11-bit id, 8 bytes
    assert classic_frame_bits(0) == 55
    # 8-byte FD frame: 34 nominal bits + 113 data bits
    assert fd_frame_time(8, 1e6, 5e6) == pytest.approx(34e-6 + 113 / 5e6)
    assert fd_frame_time(20, 1e6, 5e6) - fd_frame_time(16, 1e6, 5e6) > 32 / 5e6   # CRC21


def test_default_load_under_limit():
    cfg = load()
    report = bus_load(load_database(), cfg.bus)
    assert 0.2 < report["total"] < cfg.bus.max_load


def test_check_passes_on_defaults(capsys):
    assert main(["dbc", "check", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["problems"] == [] and all(r["ok"] for r in doc["ranges"])


def test_check_fails_on_overload(capsys):
    assert main(["dbc", "check", "--set", "bus.bitrate=125000"]) == 1
    assert "exceeds bus.max_load" in capsys.readouterr().out


def test_check_fails_when_range_not_covered():
    cfg = load(None, ["road.bumps.0.height=0.2"])
    problems = check(load_database(), cfg)["problems"]
    assert any(p.startswith("PLANT_STATE.YS") for p in problems)
