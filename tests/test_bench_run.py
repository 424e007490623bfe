"""The bench as a user runs it: `hil run` on the embedded bus, separate node processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import can
import pytest
from bench_helpers import HIL, end, hil_json, hub, node

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("case", ["passive", "active1", "active2"])
def test_lockstep_equals_single_process_simulation(case, tmp_path):
    code, m, err = hil_json("run", "--clock", "lockstep", "--case", case, "--duration", "1.0",
                            "--out", str(tmp_path), "--no-figures")
    assert code == 0, err[-2000:]
    assert m["exit_reason"] == "completed"
    assert m["ticks"] == 1000 and m["ticks_recorded"] == 1000
    assert m["frames_lost"] == 0 and m["e2e_errors"] == 0
    assert m["answer_timeouts"] == 0
    assert m["rms_body_m"] > 1e-5
    assert m["rms_body_m"] == pytest.approx(m["mil_rms_body_m"], rel=1e-6)


STALE_BUDGET = 0.05   # a run whose answers were stale for more ticks measured the machine


def test_realtime_run_close_to_simulation(tmp_path):
    """A 3 s real-time run within 5 % of the simulation. The run says itself whether the machine
    let it keep real time (ticks run on a stale answer because the wait for it expired); one that
    did not is run once more and the one with fewer stale ticks is judged, saying so."""
    best = None
    for attempt in range(2):
        out = tmp_path / f"run{attempt}"
        code, m, err = hil_json("run", "--clock", "realtime", "--case", "active2", "--duration", "3",
                                "--out", str(out))
        # a loaded machine may make the run invalid (late ticks): then exit 1, saying so
        assert code == (0 if m["verdict"]["verdict"] == "PASS" else 1), err[-2000:]
        if best is None or m["stale_status"] < best[0]["stale_status"]:
            best = m, out
        if m["stale_status"] <= STALE_BUDGET * m["ticks"]:
            break
        print(f"run {attempt + 1}: {m['stale_status']} of {m['ticks']} ticks on a stale answer "
              f"(late {m['late_fraction']:.0%}): the machine did not give real time, measuring again")
    m, out = best
    assert m["ticks"] == 3000
    assert m["frames_lost"] == 0 and m["e2e_errors"] == 0
    assert abs(m["rms_body_diff_pct"]) < 5.0, (
        f"{m['rms_body_diff_pct']:.2f} %: stale answers {m['stale_status']}, answer timeouts "
        f"{m['answer_timeouts']}, late {m['late_fraction']:.0%}, stalls {m['tick_stalls']}")
    assert m["loop_latency_us"]["p50"] is not None
    for name in ("bus.asc", "signals.csv", "metrics.json", "config.yaml", "signals.png"):
        assert (out / name).exists(), name
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["rms_body_m"] == m["rms_body_m"]


def test_external_ecu_gives_the_emulated_result(tmp_path):
    emulated = tmp_path / "emulated"
    code, ref, err = hil_json("run", "--clock", "lockstep", "--case", "active2", "--duration", "1.0",
                              "--out", str(emulated), "--no-figures")
    assert code == 0, err[-2000:]
    with hub() as spec, node("ecu", "--bus", spec, "--clock", "lockstep",
                            log=tmp_path / "ecu.log") as ecu:
        code, m, err = hil_json("run", "--bus", spec, "--ecu", "external", "--clock",
                                "lockstep", "--case", "active2", "--duration", "1.0",
                                "--out", str(tmp_path / "external"), "--no-figures")
        assert code == 0, err[-2000:]
        ecu.wait(10)   # BENCH_CONTROL stop ends the ECU too
        assert ecu.returncode == 0
    assert m["ecu"] == "external"
    assert m["rms_body_m"] == pytest.approx(ref["rms_body_m"], rel=1e-6)


def test_external_ecu_that_never_answers_fails_clearly(tmp_path):
    code, m, err = hil_json("run", "--ecu", "external", "--duration", "1", "--out", str(tmp_path),
                            "--startup-timeout", "20", "--no-figures")
    assert code == 1
    assert m is None
    assert "no READY heartbeat from ecu" in err and "real ECU" in err


def test_killed_node_ends_the_run(tmp_path):
    proc = subprocess.Popen([*HIL, "run", "--clock", "realtime", "--duration", "30", "--out",
                             str(tmp_path), "--no-figures"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        pids = None
        while time.monotonic() < deadline and proc.poll() is None:
            hb = tmp_path / "plant.npz"
            if (tmp_path / "nodes.json").exists() and (tmp_path / "bus.asc").stat().st_size > 200_000:
                pids = json.loads((tmp_path / "nodes.json").read_text())
                break
            time.sleep(0.2)
        assert pids is not None and not hb.exists(), "the run did not get going"
        os.kill(pids["controller"], signal.SIGKILL)
        killed = time.monotonic()
        out, err = proc.communicate(timeout=30)
        took = time.monotonic() - killed
    finally:
        end(proc)
    assert proc.returncode == 1
    assert "node controller died" in err
    assert took < 2.0 + 3.0   # the run ends within 2 s; the rest is writing the run folder
    frames = list(can.ASCReader(str(tmp_path / "bus.asc")))
    assert len(frames) > 1000
    assert "node controller died" in json.loads((tmp_path / "metrics.json").read_text())["exit_reason"]


def test_missing_socketcan_is_a_clear_error(tmp_path):
    code, m, err = hil_json("run", "--bus", "vcan0", "--duration", "1", "--out", str(tmp_path))
    from hil.transport.connect import socketcan_available
    if socketcan_available():
        pytest.skip("SocketCAN is present here: the error path cannot be shown")
    assert code == 1 and m is None
    assert "no SocketCAN" in err and "ip link add dev vcan0 type vcan" in err


def _start_run(tmp_path):
    proc = subprocess.Popen([*HIL, "run", "--clock", "realtime", "--duration", "30", "--out",
                             str(tmp_path), "--no-figures"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        log = tmp_path / "bus.asc"
        if (tmp_path / "nodes.json").exists() and log.exists() and log.stat().st_size > 100_000:
            return proc, json.loads((tmp_path / "nodes.json").read_text())
        time.sleep(0.2)
    end(proc)
    raise AssertionError("the run did not get going")


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] == "Z"   # a zombie has ended
    except FileNotFoundError:
        return True


def test_ctrl_c_stops_every_process(tmp_path):
    proc, pids = _start_run(tmp_path)
    try:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        end(proc)
    assert proc.returncode == 1
    assert "interrupted" in out
    assert all(_gone(pid) for pid in pids.values()), pids


def test_nodes_and_hub_end_when_the_runner_dies(tmp_path):
    proc, pids = _start_run(tmp_path)
    try:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not all(_gone(p) for p in pids.values()):
            time.sleep(0.1)
        left = {n: p for n, p in pids.items() if not _gone(p)}
    finally:
        end(proc)
        for pid in pids.values():
            if not _gone(pid):
                os.kill(pid, signal.SIGKILL)
    assert not left, f"still running after the runner died: {left}"


def test_bad_bus_spec_is_a_usage_error(tmp_path):
    code, m, err = hil_json("run", "--bus", "foo:bar", "--out", str(tmp_path))
    assert code == 2 and m is None
    assert "unknown python-can interface 'foo'" in err
