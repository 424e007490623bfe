"""The bench on SocketCAN (vcan0), with Linux's own CAN tools beside it.

Every test here is marked ``socketcan``: where this kernel has no SocketCAN it runs in the lane's
QEMU guest (tests/socketcan_lane.py), where Python is an order of magnitude slower, so each run is
short (``DURATION`` simulated seconds) and the READY wait is the guest's
(``bench.startup_timeout``). The runs of a case are made once for the module.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from bench_helpers import HIL, end, frames_so_far, hil_json, node

from hil.contract import e2e
from hil.contract.codec import Codec, load_database

pytestmark = [pytest.mark.socketcan, pytest.mark.slow]

DURATION = "0.3"            # simulated seconds of each lockstep run (300 ticks)
TICKS = 300
# In the guest a node's start is tens of seconds of CPU, not one: READY may take minutes; and a
# node starved of the guest's CPU may take seconds for an answer the host gives in a millisecond
# (bench.lockstep_timeout, 2 s: three expired waits end a lockstep run).
GUEST = ["--set", "bench.startup_timeout=600", "--set", "bench.lockstep_timeout=60"]
TIMEOUT = 1500.0            # the longest a command of this module may take, in the guest
CASES = ("passive", "active1", "active2")


def codec() -> Codec:
    return Codec(load_database())


def run_vcan(vcan: str, out: Path, *args: str) -> tuple[int, dict, str]:
    code, m, err = hil_json("run", "--bus", vcan, "--clock", "lockstep", "--duration", DURATION,
                            "--out", str(out), "--no-figures", "--no-mf4", *GUEST, *args,
                            timeout=TIMEOUT)
    assert m is not None, err[-3000:]
    return code, m, err


@pytest.fixture(scope="module")
def vcan_runs(tmp_path_factory):
    """``vcan_runs(case)``: a lockstep ``hil run`` of ``case`` on vcan0, once for the module. The
    run of active2 has ``candump -L`` and python-can's ``can.logger`` recording beside it."""
    runs: dict[str, tuple[Path, dict, Path]] = {}

    def run(case: str):
        if case in runs:
            return runs[case]
        if not os.path.exists("/sys/class/net/vcan0"):
            pytest.fail("no vcan0 (the socketcan lane's guest makes it)")
        out = tmp_path_factory.mktemp(f"vcan-{case}")
        tools = []
        if case == "active2":
            tools = [subprocess.Popen(["candump", "-L", "vcan0"], stdout=open(out / "candump.log", "w"),
                                      stderr=subprocess.STDOUT),
                     subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "socketcan", "-c",
                                       "vcan0", "--fd", "-f", str(out / "logger.asc")],
                                      stdout=subprocess.DEVNULL, stderr=open(out / "logger.err", "w"))]
            wait_listening(tools[1], out / "logger.asc")
        try:
            code, m, err = run_vcan("vcan0", out / "run", "--case", case)
        finally:
            time.sleep(0.5)             # the tools read the last frames
            for proc in tools:
                end(proc)
        assert code == 0, err[-3000:]
        runs[case] = out / "run", m, out
        record_startup(case, m)
        return runs[case]
    return run


STARTUP = Path(__file__).resolve().parents[1] / "runs" / "socketcan-lane-startup.json"


def record_startup(case: str, m: dict) -> None:
    """Each node's CPU to READY in this run, for the lane's summary (the checkout is shared with
    the host: runs/socketcan-lane-startup.json)."""
    doc = json.loads(STARTUP.read_text()) if STARTUP.exists() else {}
    doc[case] = {role: (r or {}).get("startup_cpu_s") for role, r in m["nodes"].items()}
    STARTUP.parent.mkdir(exist_ok=True)
    STARTUP.write_text(json.dumps(doc))


def wait_listening(proc: subprocess.Popen, path: Path, limit: float = 300.0) -> None:
    """python-can's logger starts slowly in the guest: wait until it opened its file."""
    end_at = time.monotonic() + limit
    while not path.exists():
        assert proc.poll() is None, f"can.logger ended: {path.with_suffix('.err').read_text()}"
        assert time.monotonic() < end_at, "can.logger did not start"
        time.sleep(0.2)
    time.sleep(2.0)


@pytest.mark.parametrize("case", CASES)
def test_lockstep_on_vcan0_equals_the_single_process_bench(case, vcan, vcan_runs):
    _, m, _ = vcan_runs(case)
    assert m["bus"] == "vcan0" and m["exit_reason"] == "completed"
    assert m["ticks"] == TICKS and m["ticks_recorded"] == TICKS
    assert m["frames_lost"] == 0 and m["e2e_errors"] == 0 and m["answer_timeouts"] == 0
    assert m["rms_body_m"] > 1e-6
    assert m["rms_body_m"] == pytest.approx(m["mil_rms_body_m"], rel=1e-9)


def test_lockstep_on_vcan0_equals_the_embedded_bus(vcan, vcan_runs, tmp_path):
    _, m, _ = vcan_runs("active2")
    code, ref, err = hil_json("run", "--clock", "lockstep", "--duration", DURATION, "--case",
                              "active2", "--out", str(tmp_path), "--no-figures", "--no-mf4",
                              "--no-compare", *GUEST, timeout=TIMEOUT)
    assert code == 0, err[-3000:]
    assert ref["bus"].startswith("udp_loopback:")
    assert m["rms_body_m"] == pytest.approx(ref["rms_body_m"], rel=1e-9)
    assert m["rms_wheel_m"] == pytest.approx(ref["rms_wheel_m"], rel=1e-9)


def frames(reader) -> list[tuple]:
    """The frames of a log as (id, extended, data, fd, brs, esi, error, remote), in order."""
    return [(f.arbitration_id, f.is_extended_id, bytes(f.data), f.is_fd, f.bitrate_switch,
             f.error_state_indicator, f.is_error_frame, f.is_remote_frame) for f in reader]


def split_own(log: list[tuple]) -> tuple[list[tuple], list[tuple]]:
    """A log's frames apart: the runner's own (BENCH_CONTROL, which its log records as it sends
    them, not as the kernel delivers them to the others) and every other frame."""
    own = codec().message("BENCH_CONTROL").frame_id
    return [f for f in log if f[0] == own], [f for f in log if f[0] != own]


def contiguous(haystack: list[tuple], needle: list[tuple]) -> bool:
    """``needle`` is a contiguous stretch of ``haystack``, in order."""
    n = len(needle)
    return any(haystack[i:i + n] == needle for i, f in enumerate(haystack) if f == needle[0])


def assert_same_frames(bench: list[tuple], other: list[tuple]) -> None:
    """The frames of the bench's log are a contiguous stretch of ``other``'s, in the kernel's
    order; the runner's own BENCH_CONTROL frames are there too, in their own order."""
    (own, rest), (other_own, other_rest) = split_own(bench), split_own(other)
    assert contiguous(other_rest, rest)
    assert contiguous(other_own, own)


def test_candump_records_the_frames_of_the_bus_log(vcan, vcan_runs):
    folder, m, out = vcan_runs("active2")
    bench = frames(can.ASCReader(folder / "bus.asc"))
    dumped = frames(can.CanutilsLogReader(out / "candump.log"))
    assert len(bench) == m["frames_logged"] > TICKS * 3
    # candump ran before the bench's first frame and after its last: ids, data, FD flags, order.
    assert_same_frames(bench, dumped)
    assert all(f[3] and f[4] for f in bench), "every bench frame is CAN FD with bit-rate switch"


def test_python_can_logger_records_a_running_bench(vcan, vcan_runs):
    folder, _, out = vcan_runs("active2")
    assert_same_frames(frames(can.ASCReader(folder / "bus.asc")),
                       frames(can.ASCReader(out / "logger.asc")))


def test_hil_test_against_an_ecu_process_on_vcan0(vcan, tmp_path):
    """The acceptance suite against `hil ecu --bus vcan0` started as its own process: all PASS."""
    with node("ecu", "--bus", vcan, "--clock", "lockstep", *GUEST, log=tmp_path / "ecu.log"):
        code, doc, err = hil_json("test", "--ecu", "external", "--bus", vcan, "--clock",
                                  "lockstep", "--out", str(tmp_path / "report"), *GUEST,
                                  timeout=TIMEOUT)
    assert doc is not None, err[-3000:]
    failed = [c["name"] for c in doc["checks"] if c["verdict"] != "PASS"]
    assert code == 0 and doc["passed"] and not failed, (failed, err[-3000:])
    assert len(doc["checks"]) >= 20


#: A representative subset of the seeded defects on vcan0, each with the tests that catch it:
#: the frame path (a bad CRC accepted) and the bus load (a babbling ECU) are what SocketCAN
#: carries differently from the embedded bus; the full table runs on the embedded bus.
DEFECTS = {"accept_bad_crc": ("e2e or crc", "ECU-E01"), "babble": ("answers_every", "ECU-T01")}


@pytest.mark.parametrize("defect", DEFECTS)
def test_seeded_defect_is_caught_on_vcan0(defect, vcan, tmp_path):
    expr, requirement = DEFECTS[defect]
    code, doc, err = hil_json("test", "--bus", vcan, "--clock", "lockstep", "--defect", defect,
                              "-k", expr, "--out", str(tmp_path), *GUEST, timeout=TIMEOUT)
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
    before the run to after it; once it runs, ``cansend`` injects a GAP_CMD with a bad CRC, then
    a valid one twice (a frozen counter), and a raw socket sends three error frames."""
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
        for msg in (bad, good, good):
            subprocess.run(["cansend", "vcan0", cansend_arg(msg)], check=True)
        with can.Bus(interface="socketcan", channel="vcan0", fd=True) as bus:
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
        subprocess.run(["cangen", vcan, "-I", f"{FLOOD_ID:X}", "-L", "8", "-D", "i", "-g", "0",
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


def test_link_state_and_bit_timing_are_checked_before_a_run(vcan, tmp_path):
    """vcan0 down: the run refuses to start in one line naming the link; a vcan link has no bit
    timing, which the check says instead of a mismatch."""
    from hil.transport.linkcheck import check_link, link_info

    info = link_info(vcan)
    assert info.kind == "vcan" and info.up and info.mtu == 72
    assert check_link(vcan, bitrate=1_000_000, data_bitrate=5_000_000, fd=True) == []
    subprocess.run(["ip", "link", "set", vcan, "down"], check=True)
    try:
        code, m, err = hil_json("run", "--bus", vcan, "--duration", DURATION, "--out",
                                str(tmp_path), timeout=TIMEOUT)
    finally:
        subprocess.run(["ip", "link", "set", vcan, "up"], check=True)
    assert code == 1 and m is None
    assert f"{vcan} is down" in err and "Traceback" not in err, err


def test_shutil_tools_are_there():
    """The can-utils the lane uses."""
    for tool in ("candump", "cansend", "cangen", "canplayer"):
        assert shutil.which(tool), tool
