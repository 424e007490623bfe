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
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from bench_helpers import end, hil_json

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
            for proc in tools:          # each ends on Ctrl-C, its file written out (candump on
                proc.send_signal(signal.SIGINT)     # SIGTERM too; python-can only on SIGINT)
                try:
                    proc.wait(120)
                except subprocess.TimeoutExpired:
                    pass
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


def frames(reader) -> list[tuple]:
    """The frames of a log as (id, extended, data, fd, brs, esi, error, remote), in order."""
    return [(f.arbitration_id, f.is_extended_id, bytes(f.data), f.is_fd, f.bitrate_switch,
             f.error_state_indicator, f.is_error_frame, f.is_remote_frame) for f in reader]


def by_id(log: list[tuple]) -> dict[int, list[tuple]]:
    """A log's frames per id, each in the order logged."""
    out: dict[int, list[tuple]] = {}
    for f in log:
        out.setdefault(f[0], []).append(f)
    return out


def contiguous(haystack: list[tuple], needle: list[tuple]) -> bool:
    """``needle`` is a contiguous stretch of ``haystack``, in order."""
    n = len(needle)
    return any(haystack[i:i + n] == needle for i, f in enumerate(haystack) if f == needle[0])


def assert_same_frames(bench: list[tuple], other: list[tuple]) -> None:
    """Every message's frames in the bench's log are a contiguous stretch of ``other``'s frames of
    that id: the same frames (data, FD flags), none missing, none added, in their sender's order.
    Across senders vcan gives no one order: two senders on two CPUs deliver to each socket in
    turn, so two sockets may see simultaneous frames of two ids either way round."""
    theirs = by_id(other)
    for ident, frames_of_id in by_id(bench).items():
        assert contiguous(theirs.get(ident, []), frames_of_id), hex(ident)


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
