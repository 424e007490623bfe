"""`hil replay` (issue 24): a recorded `hil run` replayed into the same emulated ECU gives the same
answers; into each seeded defect, the first divergence is named by tick and signal; a foreign
log (python-can's writers, other ids, another time base, TICKs offset, a gap) is replayed and
reported; an external ECU on a bus is replayed into in lockstep; bad input exits 2 in one line.

One lockstep `hil run` with three GAP_CMD faults (bad CRCs, a frozen counter, silence) is the
recording: its ECU goes SAFE three times and back, and the bump at 0.225 s makes the controller
command the valve, so every defect has something to break.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import can
import pytest
from bench_helpers import HIL, hub, node

from firmware_sim.defects import DEFECT_NAMES
from hil.cli import main
from hil.config import load
from hil.contract import e2e
from hil.contract.codec import Codec, load_database
from hil.contract.enums import EcuState
from hil.testing.divergence import answers
from hil.testing.recording import read

DURATION = 0.35
FAULTS = """faults:
  - {kind: crc, message: GAP_CMD, start: 0.03, duration: 0.02}
  - {kind: counter, message: GAP_CMD, mode: freeze, start: 0.08, duration: 0.02}
  - {kind: stop, message: GAP_CMD, start: 0.13, duration: 0.03}
"""
TICKS = round(DURATION / load().bench.tick)


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("replay")
    (tmp / "faults.yaml").write_text(FAULTS)
    out = tmp / "run"
    proc = subprocess.run([*HIL, "run", "--clock", "lockstep", "--duration", str(DURATION),
                           "--faults", str(tmp / "faults.yaml"), "--out", str(out), "--no-figures",
                           "--no-compare", "-q"], capture_output=True, text=True, timeout=240)
    # (its verdict is not the point: a run that completed is a recording, PASS or FAIL)
    metrics = json.loads((out / "metrics.json").read_text())
    assert proc.returncode in (0, 1) and metrics["exit_reason"] == "completed", proc.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec(load_database())


def replay_json(capsys, *argv: str) -> tuple[int, dict, str]:
    """`hil replay ARGV --json` in this process: (exit code, the JSON document, stderr)."""
    rc = main(["replay", *argv, "--json"])
    out, err = capsys.readouterr()
    assert out.strip(), f"exit {rc}, nothing on stdout; stderr: {err[-2000:]}"
    return rc, json.loads(out), err


def test_same_ecu_gives_the_same_answers(run_folder, tmp_path, capsys):
    rc, doc, _ = replay_json(capsys, str(run_folder), "--out", str(tmp_path))
    cmp = doc["comparison"]
    assert rc == 0 and doc["passed"]
    assert cmp["divergences"] == 0 and cmp["first"] is None
    # every tick, but the last if the log ended before its answer
    assert cmp["ticks_compared"] == TICKS - doc["log"]["unanswered_end"]
    assert cmp["recorded_answers"] == cmp["replayed_answers"] == cmp["ticks_compared"]
    # the recording's E2E faults went out as recorded: the ECU dropped them again, went SAFE alike
    assert doc["log"]["bad_crc"] == {"GAP_CMD": 20}
    assert doc["log"]["counter_steps"]["GAP_CMD"] >= 19
    html = (tmp_path / "report.html").read_text()
    assert "verdict: <b>PASS</b>" in html and "data:image/png;base64," in html
    # the replay's own log replays into the same ECU alike
    rc, again, _ = replay_json(capsys, doc["replayed_log"], "--no-report")
    assert rc == 0 and again["comparison"]["replayed_answers"] == TICKS


def _first_ticks(run_folder: Path, codec: Codec) -> dict[str, int]:
    """Ticks where the recorded ECU's answers say a defect must first show."""
    rec = answers(read(run_folder, codec).log.frames)
    cfg = load()
    state = {k: int(a[0].values["STATE"]) for k, a in rec.by_tick.items()}
    gap = {k: a[0].values["GAP"] for k, a in rec.by_tick.items()}
    safe = [k for k in sorted(state) if state[k] == EcuState.SAFE]
    back = next(k for k in sorted(state) if k > safe[0] and state[k] == EcuState.ACTIVE)
    freeze = next(k for k in safe if k >= 80)
    moved = next(k for k in sorted(gap) if abs(gap[k] - cfg.damper.gap_max) > cfg.replay.gap_tolerance)
    return {"safe": safe[0], "back": back, "freeze_safe": freeze, "gap_moves": moved}


def test_each_defect_is_found_and_named(run_folder, codec, capsys):
    rc, doc, _ = replay_json(capsys, str(run_folder), "--defects")
    assert rc == 0 and doc["total"] == len(DEFECT_NAMES)
    rows = doc["defects"]
    assert rows["(clean)"]["divergences"] == 0
    at = _first_ticks(run_folder, codec)
    expected = {
        "accept_bad_crc": (at["safe"], "ECU_STATUS.STATE"),      # uses the bad-CRC commands
        "late_safe": (at["safe"], "ECU_STATUS.STATE"),           # its watchdog 4x late
        "ignore_frozen_counter": (at["freeze_safe"], "ECU_STATUS.STATE"),
        "stuck_safe": (at["back"], "ECU_STATUS.STATE"),          # never back to active
        "gap_stuck": (at["gap_moves"], "ECU_STATUS.GAP"),
        "slow_tracking": (at["gap_moves"], "ECU_STATUS.GAP"),
        "wrong_data_id": (0, "ECU_STATUS.E2E_CRC"),
        "late_answer": (0, "ECU_STATUS.TICK"),
        "babble": (0, "ECU_STATUS.TICK"),
        "wrong_heartbeat_cycle": (50, "HEARTBEAT_ECU"),          # an extra one 50 ms in
        "never_safe": (at["safe"], "ECU_STATUS.STATE"),
        "crash": (0, "ECU_STATUS.TICK"),                         # no answer from the first tick
    }
    # (the diagnostic defects need diagnostic requests, which a bench run's log does not hold)
    got = {d: (r["first"]["tick"], r["first"]["signal"]) for d, r in rows.items() if d in expected}
    assert got == expected
    assert doc["found"] >= len(expected)
    assert at["safe"] > 30 and at["gap_moves"] > 200    # inside the crc fault, after the bump


def test_one_defect_exits_1_naming_the_first_divergence(run_folder, tmp_path, capsys):
    rc, doc, err = replay_json(capsys, str(run_folder), "--defect", "slow_tracking", "--out",
                               str(tmp_path))
    first = doc["comparison"]["first"]
    assert rc == 1 and not doc["passed"]
    assert first["signal"] == "ECU_STATUS.GAP" and f"tick {first['tick']}:" in err
    assert abs(first["replayed"] - first["recorded"]) > load().replay.gap_tolerance
    assert "Traceback" not in err
    html = (tmp_path / "report.html").read_text()
    assert "verdict: <b>FAIL</b>" in html and first["text"].split(":")[0] in html


def _retick(msg: can.Message, codec: Codec, offset: int) -> can.Message:
    """``msg`` with its TICK moved by ``offset``, re-protected as another tool would (a failing
    CRC failing alike)."""
    name = codec.name_of(msg)
    m = codec.message(name) if name else None
    if m is None or "TICK" not in [s.name for s in m.signals] or len(msg.data) != m.length:
        return msg
    raw = m.decode(bytes(msg.data), decode_choices=False, scaling=False)
    raw["TICK"] += offset
    data = bytearray(m.encode(raw, scaling=False, padding=False, strict=False))
    data_id = codec.data_id(name)
    good = bytearray(msg.data)
    e2e.protect(good, data_id, e2e.counter(msg.data))
    e2e.protect(data, data_id, e2e.counter(msg.data))
    data[0] ^= msg.data[0] ^ good[0]
    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                       is_extended_id=msg.is_extended_id, is_fd=msg.is_fd,
                       bitrate_switch=msg.bitrate_switch, data=bytes(data))


@pytest.mark.parametrize("suffix", [".blf", ".log"])
def test_foreign_log(run_folder, codec, tmp_path, capsys, suffix):
    """The run's frames through python-can's writer of another format: on an epoch time base,
    every TICK 1000 on, ticks 60-79 cut out (a gap, answers too), two ids the DBC does not know
    (one extended) in between."""
    frames = list(can.LogReader(str(run_folder / "bus.asc")))
    gap_start, gap_len, offset = 60, 20, 1000
    plant = codec.message("PLANT_STATE").frame_id
    out, cut = [], False
    for i, msg in enumerate(frames):
        decoded = codec.decode(msg)
        if decoded is not None and msg.arbitration_id == plant:
            cut = gap_start <= int(decoded[1]["TICK"]) < gap_start + gap_len
        if cut:       # PLANT_STATE 60 up to PLANT_STATE 80: the answers to 60-79 too
            continue
        msg = _retick(msg, codec, offset)
        msg.timestamp += 1.7e9
        out.append(msg)
        if i % 7 == 0:
            out.append(can.Message(timestamp=msg.timestamp, arbitration_id=0x123,
                                   is_extended_id=False, data=bytes(8)))
        if i % 50 == 0:
            out.append(can.Message(timestamp=msg.timestamp, arbitration_id=0x18FF0001,
                                   is_extended_id=True, data=b"\x01\x02"))
    path = tmp_path / f"foreign{suffix}"
    with can.Logger(str(path)) as writer:
        for msg in out:
            writer.on_message_received(msg)
    rc, doc, err = replay_json(capsys, str(path), "--no-report")
    log = doc["log"]
    assert log["unknown_ids"].keys() == {"0x123", "0x18ff0001"}
    assert log["gaps"] == [{"after_tick": gap_start - 1, "missing_ticks": gap_len}]
    assert log["tick_offset"] == offset
    assert any("gap: 20 ticks missing after tick 59" in n for n in doc["notes"])
    cmp = doc["comparison"]
    assert cmp["ticks_compared"] == TICKS - gap_len - log["unanswered_end"]
    assert rc == 0 and cmp["divergences"] == 0, cmp["first"]


def test_run_folder_mf4(run_folder, tmp_path, capsys):
    """The MF4 bus log of the run (python-can's MF4 reader, absolute timestamps) replays alike."""
    rc, doc, _ = replay_json(capsys, str(run_folder / "bus.mf4"), "--no-report")
    assert rc == 0 and doc["comparison"]["replayed_answers"] == TICKS - doc["log"]["unanswered_end"]


def test_external_ecu_on_a_bus(run_folder, tmp_path, capsys):
    """`--ecu external --bus SPEC`: the ECU a process of its own (here `hil ecu`), the replay in
    lockstep on the wall clock, each tick waiting for its answer: the same answers."""
    with hub() as spec, node("ecu", "--bus", spec, "--clock", "lockstep", log=tmp_path / "ecu.log"):
        rc, doc, err = replay_json(capsys, str(run_folder), "--ecu", "external", "--bus", spec,
                                   "--no-report")
    assert rc == 0, err
    assert doc["comparison"]["divergences"] == 0
    assert doc["comparison"]["replayed_answers"] == TICKS - doc["log"]["unanswered_end"]


def test_bad_input_exits_2_in_one_line(tmp_path, run_folder, capsys):
    (tmp_path / "notes.txt").write_text("not a log")
    empty = tmp_path / "other.log"
    with can.Logger(str(empty)) as w:
        w.on_message_received(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8),
                                          timestamp=1.0))
    cases = [([str(tmp_path / "missing")], "no such file"),
             ([str(tmp_path / "notes.txt")], "not a bus log"),
             ([str(empty)], "no PLANT_STATE"),
             ([str(run_folder), "--ecu", "external"], "--ecu external needs --bus"),
             ([str(run_folder), "--defect", "late_safe", "--ecu", "external", "--bus", "vcan9"],
              "--defect needs --ecu emulated")]
    for argv, says in cases:
        rc = main(["replay", *argv, "--json"])
        out, err = capsys.readouterr()
        assert rc == 2, (argv, err)
        assert says in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert out == ""
