"""SocketCAN tests written and not yet run through the lane's guest: run them by hand.

They need what tests/test_socketcan.py needs (vcan0, can-utils); where this kernel has no
SocketCAN the session runs them in the lane's guest as it does those::

    .venv/bin/python -m pytest -q -rs tests/pending_socketcan.py

They are outside the suite (the file name is no ``test_*.py``) until a run in the guest has shown
each of them: the embedded bus in the guest, the acceptance suite against an ECU process, the
seeded defects, the README's commands, the outside senders beside one run, the link set down.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from bench_helpers import HIL, end, frames_so_far, hil_json, node
from test_socketcan import DURATION, GUEST, TIMEOUT, codec, vcan_runs  # noqa: F401 (a fixture)

from hil.contract import e2e

pytestmark = [pytest.mark.socketcan, pytest.mark.slow]


def test_lockstep_on_vcan0_equals_the_embedded_bus(vcan, vcan_runs, tmp_path):  # noqa: F811
    _, m, _ = vcan_runs("active2")
    code, ref, err = hil_json("run", "--clock", "lockstep", "--duration", DURATION, "--case",
                              "active2", "--out", str(tmp_path), "--no-figures", "--no-mf4",
                              "--no-compare", *GUEST, timeout=TIMEOUT)
    assert code == 0, err[-3000:]
    assert ref["bus"].startswith("udp_loopback:")
    assert m["rms_body_m"] == pytest.approx(ref["rms_body_m"], rel=1e-9)
    assert m["rms_wheel_m"] == pytest.approx(ref["rms_wheel_m"], rel=1e-9)


def test_hil_test_against_an_ecu_process_on_vcan0(vcan, tmp_path):
    """The acceptance suite against `hil ecu --bus vcan0` started as its own process: all PASS."""
    with node("ecu", "--bus", vcan, "--clock", "lockstep", *GUEST, log=tmp_path / "ecu.log"):
        code, doc, err = hil_json("test", "--ecu", "external", "--bus", vcan, "--clock",
                                  "lockstep", "--out", str(tmp_path / "report"), *GUEST,
                                  timeout=TIMEOUT)
    assert doc is not None, err[-3000:]
    failed = [c["name"] for c in doc["checks"] if c["verdict"] == "FAIL"]
    assert code == 0 and doc["passed"] and not failed, (failed, err[-3000:])
    assert len(doc["checks"]) >= 20


#: A representative subset of the seeded defects on vcan0, each with the tests that catch it:
#: the frame path (a bad CRC accepted) and the bus load (a babbling ECU) are what SocketCAN
#: carries differently from the embedded bus; the full table runs on the embedded bus.
DEFECTS = {"accept_bad_crc": "ECU-E06", "babble": "ECU-T01"}    # as `hil test --defects` names them


@pytest.mark.parametrize("defect", DEFECTS)
def test_seeded_defect_is_caught_on_vcan0(defect, vcan, tmp_path):
    requirement = DEFECTS[defect]
    code, doc, err = hil_json("test", "--bus", vcan, "--clock", "lockstep", "--defect", defect,
                              "--out", str(tmp_path), *GUEST, timeout=TIMEOUT)
    assert doc is not None, err[-3000:]
    assert code == 1 and not doc["passed"]
    assert requirement in doc["failed_requirements"], doc["failed_requirements"]


def test_readme_real_ecu_commands_run_on_vcan0(vcan, tmp_path):
    """README, "With the real ECU and a real bus", each command in its own shell: `hil ecu
    --bus vcan0` in one, `hil run --bus vcan0 --ecu external` in another."""
    with node("ecu", "--bus", vcan, *GUEST, log=tmp_path / "ecu.log") as ecu:
        code, m, err = hil_json("run", "--bus", vcan, "--ecu", "external", "--duration", DURATION,
                                "--clock", "lockstep", "--out", str(tmp_path / "run"),
                                "--no-figures", "--no-mf4", "--no-compare", *GUEST,
                                timeout=TIMEOUT)
        assert code == 0 and m["ecu"] == "external", err[-3000:]
        ecu.wait(60)        # BENCH_CONTROL stop ends the ECU too
        assert ecu.returncode == 0


def gap_cmd_frames() -> tuple[can.Message, can.Message]:
    """A GAP_CMD with a bad CRC, and one valid GAP_CMD (sent twice: a frozen counter)."""
    c = codec()
    good = c.encode("GAP_CMD", c.initial_values("GAP_CMD"))
    bad = bytearray(good.data)
    bad[0] ^= 0xFF
    assert not e2e.check(bytes(bad), c.data_id("GAP_CMD"))
    return can.Message(arbitration_id=good.arbitration_id, data=bad, is_fd=True,
                       bitrate_switch=True, is_extended_id=False), good


def cansend_arg(msg: can.Message) -> str:
    """``cansend``'s frame syntax for a CAN FD frame with BRS: ``ID##1DATA``."""
    return f"{msg.arbitration_id:03X}##{1 if msg.bitrate_switch else 0}{bytes(msg.data).hex().upper()}"


def start_run(vcan: str, out: Path, duration: str) -> subprocess.Popen:
    """A lockstep ``hil run --json`` on ``vcan`` in the background, its output piped."""
    return subprocess.Popen([*HIL, "run", "--bus", vcan, "--clock", "lockstep", "--duration",
                             duration, "--out", str(out), "--no-figures", "--no-mf4",
                             "--no-compare", "--json", *GUEST],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_running(proc: subprocess.Popen, out: Path, frames: int = 400) -> None:
    """Until the run has logged ``frames`` frames: READY passed, its ticks go."""
    end_at = time.monotonic() + TIMEOUT
    while frames_so_far(out) < frames:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < end_at, "the run did not get going"
        time.sleep(0.5)


FOREIGN_CANGEN, FOREIGN_PLAYER = 0x7F0, 0x7F1     # ids the DBC does not define


@pytest.fixture(scope="module")
def disturbed_run(tmp_path_factory):
    """A lockstep run on vcan0 with Linux's tools and python-can's beside it: ``cangen`` babbling
    a foreign id (200 frames/s) and ``can.player`` playing a log of another (1 frame/s), both from
    before the run to after it; once it runs, ``cansend`` injects a GAP_CMD with a bad CRC, a raw
    socket the same valid GAP_CMD three times back to back (a frozen counter) and three error
    frames."""
    if not os.path.exists("/sys/class/net/vcan0"):
        pytest.fail("no vcan0 (the socketcan lane's guest makes it)")
    tmp = tmp_path_factory.mktemp("disturbed")
    played = tmp / "foreign.asc"
    with can.ASCWriter(played) as writer:
        for i in range(600):
            writer.on_message_received(can.Message(timestamp=float(i), arbitration_id=FOREIGN_PLAYER,
                                                   data=bytes([i % 256] * 8), is_extended_id=False))
    tools = [subprocess.Popen(["cangen", "vcan0", "-I", f"{FOREIGN_CANGEN:X}", "-L", "8", "-D", "i",
                               "-g", "5"], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT),
             subprocess.Popen([sys.executable, "-m", "can.player", "-i", "socketcan", "-c", "vcan0",
                               str(played)], stdout=subprocess.DEVNULL,
                              stderr=open(tmp / "player.err", "w"))]
    bad, good = gap_cmd_frames()
    out = tmp / "run"
    proc = start_run("vcan0", out, "3.0")
    try:
        wait_running(proc, out)
        subprocess.run(["cansend", "vcan0", cansend_arg(bad)], check=True)
        with can.Bus(interface="socketcan", channel="vcan0", fd=True) as bus:
            for _ in range(3):      # back to back: a frozen counter, between no other GAP_CMD
                bus.send(good)
            for bits in (0x004, 0x004, 0x080):      # CAN_ERR_CRTL twice, CAN_ERR_BUSERROR once
                bus.send(can.Message(arbitration_id=bits, is_error_frame=True, data=bytes(8),
                                     is_extended_id=False))
        stdout, stderr = proc.communicate(timeout=TIMEOUT)
    finally:
        end(proc)
        for tool in tools:
            end(tool)
    return proc.returncode, json.loads(stdout), stderr, out


def test_cansend_bad_crc_and_frozen_counter_are_dropped_and_counted(vcan, disturbed_run):
    """The ECU drops and counts each injected GAP_CMD; the run fails saying so."""
    code, m, stderr, _ = disturbed_run
    ecu = m["nodes"]["ecu"]["rx"]
    assert ecu["crc_errors"] >= 1 and ecu["repeated"] >= 1, ecu
    assert code == 1 and m["e2e_errors"] >= 2
    assert m["foreign"]["unexpected_senders"]["count"] >= 1
    assert "E2E errors" in m["verdict"]["reason"], m["verdict"]["reason"]


def test_error_frames_are_counted_by_class(vcan, disturbed_run):
    code, m, stderr, _ = disturbed_run
    assert m["error_frames"] == {"controller": 2, "bus_error": 1}, m["error_frames"]
    for role in ("plant", "controller", "ecu"):
        assert m["nodes"][role]["rx"]["error_frames"] == {"controller": 2, "bus_error": 1}, role
    assert "error frames: measured 3" in m["verdict"]["reason"], m["verdict"]["reason"]


def test_cangen_and_can_player_beside_a_run_are_survived_and_counted(vcan, disturbed_run):
    """Foreign ids from cangen and can.player: the kernel's filters keep them from the nodes, the
    run goes to its end and counts every one it logged as foreign."""
    code, m, stderr, out = disturbed_run
    assert m["exit_reason"] == "completed" and m["ticks"] == 3000
    logged = [f.arbitration_id for f in can.ASCReader(out / "bus.asc")]
    cangen, player = logged.count(FOREIGN_CANGEN), logged.count(FOREIGN_PLAYER)
    assert cangen > 10 and player >= 1, (cangen, player)
    assert m["foreign"]["unknown_ids"]["count"] == cangen + player
    for role in ("plant", "controller", "ecu"):
        assert m["nodes"][role]["rx"]["unknown"] == 0, role      # filtered in the kernel


FLOOD_ID, FLOOD_FRAMES = 0x7F2, 20_000


def test_cangen_at_full_rate_is_filtered_by_the_kernel_and_judged_by_its_rate(vcan, tmp_path):
    """``cangen -g 0``: frames of a foreign id as fast as the guest sends them. The nodes' kernel
    filters take them out (the run goes to its end, every tick); the runner reads every one and
    judges their peak rate against verdict.foreign_rate_max_per_s, naming the traffic if above."""
    from hil.bench.verdicts import FOREIGN_RATE
    from hil.config import load

    out = tmp_path / "run"
    proc = start_run(vcan, out, "3.0")
    try:
        wait_running(proc, out)
        subprocess.run(["cangen", vcan, "-I", f"{FLOOD_ID:X}", "-L", "8", "-D", "i", "-g", "0", "-p", "100",
                        "-n", str(FLOOD_FRAMES)], check=True, timeout=TIMEOUT)
        stdout, stderr = proc.communicate(timeout=TIMEOUT)
    finally:
        end(proc)
    m = json.loads(stdout)
    assert m["exit_reason"] == "completed" and m["ticks"] == 3000, m["exit_reason"]
    for role in ("plant", "controller", "ecu"):
        assert m["nodes"][role]["rx"]["unknown"] == 0, role
    unknown = m["foreign"]["unknown_ids"]
    logged = sum(f.arbitration_id == FLOOD_ID for f in can.ASCReader(out / "bus.asc"))
    assert unknown["count"] == logged > 0
    over = unknown["peak_per_s"] > load().verdict.foreign_rate_max_per_s
    (rate,) = [c for c in m["verdict"]["checks"] if c["name"] == FOREIGN_RATE]
    assert (rate["verdict"] == "FAIL") is over, (unknown, rate)
    if over:
        assert proc.returncode == 1
        assert m["verdict"]["reason"].startswith("the bus carried"), m["verdict"]["reason"]


def test_link_down_mid_run_fails_naming_the_bus_and_keeps_the_logs(vcan, tmp_path):
    out = tmp_path / "run"
    proc = start_run(vcan, out, "3.0")
    try:
        wait_running(proc, out)
        subprocess.run(["ip", "link", "set", vcan, "down"], check=True)
        stdout, stderr = proc.communicate(timeout=TIMEOUT)
    finally:
        subprocess.run(["ip", "link", "set", vcan, "up"], check=True)
        end(proc)
    m = json.loads(stdout)
    assert proc.returncode == 1
    assert "Traceback" not in stderr
    assert f"{vcan} is down" in m["verdict"]["reason"] or f"{vcan} is down" in m["exit_reason"], m
    assert (out / "bus.asc").stat().st_size > 0 and (out / "metrics.json").exists()
    assert m["frames_logged"] >= 400

