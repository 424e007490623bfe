"""Issue 12's attacks on the old hub, replayed against a `hil run` of today (items 1-3).

One lockstep run on an embedded bus this test owns, with a hostile neighbour on it: a member that
joined before the start and never reads (a paused ``can.logger``: the old hub froze the bench
after ~15 s of one), and, mid-run, datagrams that made the old hub allocate hundreds of MB or
relay frames no CAN bus carries. While it runs, every bench process's sockets are read from
/proc: not one listens on TCP (the old hub served files over HTTP). The run must complete with
every tick, nothing lost, each hostile datagram refused and counted, no process's memory grown.
"""

from __future__ import annotations

import json
import select
import subprocess
import time
from pathlib import Path

import can
import pytest
from bench_helpers import HIL, end, frames_so_far
from datagrams import inject, record

from hil.config import load
from hil.contract.codec import Codec, load_database
from hil.transport.connect import embedded_bus, open_bus

pytestmark = pytest.mark.slow

DURATION = 3.0
TCP_LISTEN = "0A"      # st of a listening socket in /proc/net/tcp{,6}


GAP_CMD_ID = Codec(load_database()).message("GAP_CMD").frame_id   # the ECU reads it
HOSTILE = [
    b"\xdd\xff\xff\xff\xff" + bytes(5),         # a header claiming a 4 G-element array
    b"\xc6\xff\xff\xff\xff",                    # ... a 4 GB binary
    bytes(60000),                               # a datagram far over any CAN frame
    record(arbitration_id=GAP_CMD_ID, dlc=100, data=bytes(100)),   # a CAN frame over 64 bytes
    record(arbitration_id=GAP_CMD_ID, dlc=8, data=bytes(4)),       # DLC != length
]


def socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = fd.readlink().name
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def tcp_listeners(pids: list[int]) -> list[str]:
    """The listening TCP sockets (v4 and v6) of ``pids``, as /proc/net lines."""
    mine = set().union(*(socket_inodes(p) for p in pids))
    found = []
    for table in ("tcp", "tcp6"):
        path = Path(f"/proc/{pids[0]}/net/{table}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            cols = line.split()
            if cols[3] == TCP_LISTEN and cols[9] in mine:
                found.append(f"{table}: {line.strip()}")
    return found


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for {pid}")


@pytest.fixture(scope="module")
def hostile_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay")
    with embedded_bus() as hub:
        stalled = open_bus(hub.spec, load().bus)     # joins, never reads during the run
        proc = subprocess.Popen([*HIL, "run", "--bus", hub.spec, "--clock", "lockstep", "--case",
                                 "active2", "--duration", f"{DURATION:g}", "--out", str(out),
                                 "--no-figures", "--no-mf4", "--no-compare", "--json"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        seen: dict = {"listeners": [], "checks": 0}
        try:
            deadline = time.monotonic() + 180
            pids = None
            while time.monotonic() < deadline and proc.poll() is None:
                if pids is None and (out / "nodes.json").exists():
                    pids = [proc.pid, *json.loads((out / "nodes.json").read_text()).values()]
                if pids is not None:
                    try:
                        seen["listeners"] += tcp_listeners(pids)
                        seen["checks"] += 1
                    except FileNotFoundError:     # a process ended meanwhile: the run is over
                        break
                    if "rss_before" not in seen and frames_so_far(out) > 1700:
                        seen["rss_before"] = {p: rss_mb(p) for p in pids}
                        for payload in HOSTILE:
                            inject(hub.spec, payload)
                        time.sleep(0.5)
                        seen["rss_after"] = {p: rss_mb(p) for p in pids}
                time.sleep(0.05)
            stdout, stderr = proc.communicate(timeout=120)
        finally:
            end(proc)
        queued = 0
        while select.select([stalled], [], [], 0.0)[0]:   # what the kernel kept for it ...
            queued += stalled.recv(0.0) is not None       # (None: a refused datagram)
        with open_bus(hub.spec, load().bus) as poke:   # ... and, with the next frame, its drops
            poke.send(can.Message(arbitration_id=1, data=b"end", is_extended_id=False))
        assert stalled.recv(1.0) is not None
        seen["stalled"] = {"queued": queued, "dropped": stalled.dropped}
        stalled.shutdown()
    return proc.returncode, json.loads(stdout) if stdout.strip() else None, stderr, seen, out


def test_the_run_completes_beside_a_member_that_never_reads(hostile_run):
    """Item 2: the stalled member loses its own frames (the kernel's count), the bench none."""
    code, m, err, seen, _ = hostile_run
    assert code == 0 and m["exit_reason"] == "completed", err[-2000:]
    assert m["ticks"] == m["ticks_recorded"] == round(DURATION / 1e-3)
    assert m["frames_lost"] == 0 and m["e2e_errors"] == 0 and m["answer_timeouts"] == 0
    assert seen["stalled"]["dropped"] > 0, seen["stalled"]    # it did fall behind
    assert seen["stalled"]["queued"] < m["frames_logged"]


def test_no_bench_process_listens_on_tcp(hostile_run):
    """Item 1: nothing during the run could serve a file: no listening TCP socket at all."""
    *_, seen, _ = hostile_run
    assert seen["checks"] >= 10           # looked at all through the run
    assert seen["listeners"] == []


def test_hostile_datagrams_are_refused_counted_and_not_logged(hostile_run):
    """Item 3: bounded before allocation, refused (counted by the runner, which reads every
    id), never in the bus log; no process's memory grew."""
    code, m, err, seen, out = hostile_run
    assert "rss_before" in seen, "the run ended before the injection"
    assert m["bus_counts"]["runner"]["rejected"] == len(HOSTILE)
    for pid, before in seen["rss_before"].items():
        assert seen["rss_after"][pid] - before < 20.0, (pid, before, seen["rss_after"][pid])
    frames = list(can.ASCReader(str(out / "bus.asc")))
    assert len(frames) == m["frames_logged"]
    assert all(len(f.data) <= 64 and len(f.data) == f.dlc for f in frames)


def test_a_node_that_stops_is_found_by_its_silent_heartbeat(tmp_path):
    """Item 2: a node that hangs (SIGSTOP: alive, silent) ends the run within about a second,
    naming it; the old bench ran on with the ECU in SAFE and ended "completed"."""
    import os
    import signal

    from hil.bench.session import HEARTBEAT_SILENCE_CYCLES

    proc = subprocess.Popen([*HIL, "run", "--clock", "lockstep", "--duration", "60", "--out",
                             str(tmp_path), "--no-figures", "--no-mf4", "--no-compare"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pids = None
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (tmp_path / "nodes.json").exists() and frames_so_far(tmp_path) > 1700:
                pids = json.loads((tmp_path / "nodes.json").read_text())
                break
            time.sleep(0.05)
        assert pids is not None, "the run did not get going"
        os.kill(pids["ecu"], signal.SIGSTOP)
        stopped = time.monotonic()
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - stopped
    finally:
        if pids is not None:
            try:
                os.kill(pids["ecu"], signal.SIGCONT)
            except ProcessLookupError:
                pass
        end(proc)
    assert proc.returncode == 1 and "Traceback" not in err
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["exit_reason"].startswith("no heartbeat from ecu for "), m["exit_reason"]
    assert m["exit_reason"] in err
    assert 0 < m["simulated_s"] < 60
    # Found after HEARTBEAT_SILENCE_CYCLES cycles (1 s); the rest is the nodes' 3 s grace to end.
    assert took < HEARTBEAT_SILENCE_CYCLES * 0.1 + 1.0 + 3.0 + 3.0
