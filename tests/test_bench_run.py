"""The bench as a user runs it: `hil run` on the embedded bus, separate node processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import can
import pytest
from bench_helpers import HIL, end, frames_so_far, hil_json, hub, node

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    """``lockstep_run(case)``: a 1 s lockstep ``hil run`` of ``case`` (its folder and metrics), run
    once for the module: the equivalence, the artefact and the external-ECU tests read the same.
    Only the default case's run writes the MF4 logs (the MF4 tests read that one)."""
    runs = {}

    def run(case: str = "active2"):
        if case not in runs:
            out = tmp_path_factory.mktemp(f"lockstep-{case}")
            code, m, err = hil_json("run", "--clock", "lockstep", "--case", case, "--duration", "1.0",
                                    "--out", str(out), "--no-figures",
                                    *([] if case == "active2" else ["--no-mf4"]))
            assert code == 0, err[-2000:]
            runs[case] = out, m
        return runs[case]
    return run


@pytest.mark.parametrize("case", ["passive", "active1", "active2"])
def test_lockstep_equals_single_process_simulation(case, lockstep_run):
    _, m = lockstep_run(case)
    assert m["exit_reason"] == "completed"
    assert m["ticks"] == 1000 and m["ticks_recorded"] == 1000
    assert m["frames_lost"] == 0 and m["e2e_errors"] == 0
    assert m["answer_timeouts"] == 0
    assert m["rms_body_m"] > 1e-5
    assert m["rms_body_m"] == pytest.approx(m["mil_rms_body_m"], rel=1e-6)


def test_external_ecu_gives_the_emulated_result(tmp_path, lockstep_run):
    _, ref = lockstep_run("active2")
    with hub() as spec, node("ecu", "--bus", spec, "--clock", "lockstep",
                            log=tmp_path / "ecu.log") as ecu:
        code, m, err = hil_json("run", "--bus", spec, "--ecu", "external", "--clock",
                                "lockstep", "--case", "active2", "--duration", "1.0",
                                "--out", str(tmp_path / "external"), "--no-figures", "--no-compare",
                                "--no-mf4")
        assert code == 0, err[-2000:]
        ecu.wait(10)   # BENCH_CONTROL stop ends the ECU too
        assert ecu.returncode == 0
    assert m["ecu"] == "external"
    assert m["rms_body_m"] == pytest.approx(ref["rms_body_m"], rel=1e-6)


# Long enough for the emulated plant and controller to report READY on a loaded machine (their
# start-up is 1-3 s here, numba caches warm: the lockstep runs before compiled them; twice the
# worst of it), so that the ECU alone is named; the run waits all of it.
NO_ECU_TIMEOUT = "6"


def test_external_ecu_that_never_answers_fails_clearly(tmp_path):
    """No ECU on the bus: exit 1 naming it; and an old result in the reused folder is replaced by
    this run's failure, not left to read as this run's."""
    (tmp_path / "metrics.json").write_text(json.dumps({"exit_reason": "completed", "verdict": "PASS"}))
    code, m, err = hil_json("run", "--ecu", "external", "--duration", "1", "--out", str(tmp_path),
                            "--startup-timeout", NO_ECU_TIMEOUT, "--no-figures")
    assert code == 1
    assert m is None
    assert "no READY heartbeat from ecu" in err and "real ECU" in err
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert doc["verdict"]["verdict"] == "FAIL" and "no READY heartbeat" in doc["exit_reason"]


def test_killed_node_ends_the_run(tmp_path):
    proc = subprocess.Popen([*HIL, "run", "--clock", "realtime", "--duration", "30", "--out",
                             str(tmp_path), "--no-figures"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        pids = None
        while time.monotonic() < deadline and proc.poll() is None:
            hb = tmp_path / "plant.npz"
            if (tmp_path / "nodes.json").exists() and frames_so_far(tmp_path) > 1200:
                pids = json.loads((tmp_path / "nodes.json").read_text())
                break
            time.sleep(0.2)
        assert pids is not None and not hb.exists(), "the run did not get going"
        os.kill(pids["controller"], signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
    finally:
        end(proc)
    assert proc.returncode == 1
    assert "node controller died" in err
    frames = list(can.ASCReader(str(tmp_path / "bus.asc")))
    assert len(frames) > 1000
    # The run stops the bench within 2 s of the death, on its own log's clock (the wall time to
    # write the run folder afterwards is the machine's, not asserted): from the controller's
    # last frame to the STOP the runner sends.
    from hil.contract.codec import Codec, load_database
    from hil.contract.enums import Command

    codec = Codec(load_database())
    controller = {codec.message(n).frame_id for n in ("GAP_CMD", "HEARTBEAT_CONTROLLER")}
    control = codec.message("BENCH_CONTROL").frame_id
    died = max(f.timestamp for f in frames if f.arbitration_id in controller)
    stops = [f.timestamp for f in frames if f.arbitration_id == control and f.timestamp >= died
             and codec.decode(f)[1]["COMMAND"] == Command.STOP]
    assert stops and stops[0] - died < 2.0
    assert "node controller died" in json.loads((tmp_path / "metrics.json").read_text())["exit_reason"]


def test_missing_socketcan_is_a_clear_error(tmp_path):
    code, m, err = hil_json("run", "--bus", "vcan0", "--duration", "1", "--out", str(tmp_path))
    from hil.transport.connect import socketcan_available
    if socketcan_available():
        pytest.skip("SocketCAN is present here: the error path cannot be shown")
    assert code == 1 and m is None
    assert "no SocketCAN" in err and "ip link add dev vcan0 type vcan" in err
    assert not any(tmp_path.iterdir())   # nothing written before the bus opens


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] == "Z"   # a zombie has ended
    except FileNotFoundError:
        return True


def test_ctrl_c_stops_every_process(tmp_path):
    proc, pids = _running(tmp_path, "--clock", "realtime", mf4=True)
    try:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        end(proc)
    assert proc.returncode == 1
    assert "interrupted" in out
    assert all(_gone(pid) for pid in pids.values()), pids


def test_nodes_and_hub_end_when_the_runner_dies(tmp_path):
    proc, pids = _running(tmp_path, "--clock", "realtime", mf4=True)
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


# --- artefacts (issue 11) ----------------------------------------------------------------------

def test_bus_log_is_in_order_with_tx_and_rx_from_the_runner(lockstep_run):
    from hil.contract.codec import Codec, load_database

    out, m = lockstep_run()
    frames = list(can.LogReader(str(out / "bus.asc")))
    assert len(frames) == m["frames_logged"]
    t = [f.timestamp for f in frames]
    assert all(b >= a for a, b in zip(t, t[1:], strict=False))
    codec = Codec(load_database())
    control = codec.message("BENCH_CONTROL").frame_id
    sent = [f for f in frames if f.arbitration_id == control]
    assert sent and all(not f.is_rx for f in sent)
    assert all(f.is_rx for f in frames if f.arbitration_id != control)


def test_mf4_bus_log_decodes_by_dbc_name_on_the_bench_time_base(lockstep_run):
    from importlib import resources

    from asammdf import MDF

    out, m = lockstep_run()
    frames = [f for f in can.LogReader(str(out / "bus.asc")) if f.arbitration_id == 0x100]
    with resources.as_file(resources.files("hil.contract").joinpath("active_damper.dbc")) as dbc:
        decoded = MDF(str(out / "bus.mf4")).extract_bus_logging({"CAN": [(str(dbc), 0)]})
    ys = decoded.get("PLANT_STATE.YS")
    assert ys.unit == "m" and len(ys.samples) == len(frames) == m["ticks"]
    # The log and the MF4 share the time axis up to one offset: the first frame's bench time.
    offset = ys.timestamps[0]
    span_log = frames[-1].timestamp - frames[0].timestamp
    assert ys.timestamps[-1] - ys.timestamps[0] == pytest.approx(span_log, abs=1e-5)
    assert 0.0 < offset < ys.timestamps[-1] < m["wall_s"]
    signals = MDF(str(out / "signals.mf4"))
    body = signals.get("ys")
    assert body.unit == "m" and body.timestamps[0] == 0.0
    assert body.timestamps[-1] == pytest.approx((m["ticks"] - 1) * 1e-3)
    assert signals.get("ecu_state").samples.dtype.kind == "i"
    # Both files start at the bench's time zero (the wall clock when the run began).
    bus_start = MDF(str(out / "bus.mf4")).header.start_time
    assert abs((bus_start - signals.header.start_time).total_seconds()) < 1e-3


def test_blf_log_is_offered(tmp_path):
    code, m, err = hil_json("run", "--clock", "lockstep", "--duration", "0.3", "--out", str(tmp_path),
                            "--no-figures", "--log-format", "blf", "--no-mf4", "--no-compare")
    assert code == 0, err[-2000:]
    assert len(list(can.LogReader(str(tmp_path / "bus.blf")))) == m["frames_logged"]
    assert not (tmp_path / "bus.mf4").exists()


def test_plant_and_controller_left_to_the_bus(tmp_path):
    with hub() as spec, \
            node("plant", "--bus", spec, "--clock", "lockstep", "--duration", "1.0",
                 log=tmp_path / "plant.log") as plant, \
            node("controller", "--bus", spec, "--clock", "lockstep",
                 log=tmp_path / "controller.log"):
        code, m, err = hil_json("run", "--bus", spec, "--plant", "external",
                                "--controller", "external", "--clock", "lockstep",
                                "--duration", "1.0", "--out", str(tmp_path / "run"), "--no-figures",
                                "--no-compare", "--no-mf4")
        # The plant's report stays with it: late ticks come from its heartbeat, the answer waits
        # are not judged (and say so), and a clean lockstep run passes.
        assert code == 0 and m["verdict"]["verdict"] == "PASS", err[-2000:]
        assert m["late_ticks"] == 0
        assert any("external plant" in n for n in m["verdict"]["not_judged"])
        assert m["exit_reason"] == "completed", err[-2000:]
        plant.wait(10)
    assert (m["plant"], m["controller"]) == ("external", "external")
    assert m["ticks_recorded"] == 1000 and set(m["nodes"]) == {"ecu"}


# --- hostile peers and faults (issue 12) -------------------------------------------------------

def _running(cmd_out, *extra, duration="30", mf4=False):
    """A 30 s ``hil run`` (``extra`` its options), once its nodes run and its bus log grows."""
    proc = subprocess.Popen([*HIL, "run", "--duration", duration, "--out", str(cmd_out),
                             "--no-figures", *([] if mf4 else ["--no-mf4"]), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (cmd_out / "nodes.json").exists() and frames_so_far(cmd_out) > 600:
            return proc, json.loads((cmd_out / "nodes.json").read_text())
        time.sleep(0.1)
    end(proc)
    raise AssertionError("the run did not get going")


def test_a_foreign_bench_control_ends_the_run(tmp_path):
    from hil.config import load
    from hil.contract.codec import Codec, load_database
    from hil.contract.enums import Clock, Command, scenario_of
    from hil.transport.connect import open_bus

    with hub() as spec:
        proc, _ = _running(tmp_path, "--bus", spec, "--clock", "lockstep")
        try:
            codec = Codec(load_database())
            with open_bus(spec, load().bus) as bus:
                bus.send(codec.encode("BENCH_CONTROL", {"COMMAND": Command.STOP,
                                                        "SCENARIO": scenario_of("active2"),
                                                        "CLOCK": Clock.LOCKSTEP}))
                out, err = proc.communicate(timeout=30)
        finally:
            end(proc)
    assert proc.returncode == 1 and "Traceback" not in err
    assert "did not send" in out, err[-2000:]
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["verdict"]["verdict"] == "FAIL" and "did not send" in m["exit_reason"]


def test_a_second_plant_ends_the_run(tmp_path):
    with hub() as spec, node("plant", "--bus", spec, "--clock", "realtime", "--duration",
                             "30", log=tmp_path / "second.log"):
        code, _, err = hil_json("run", "--bus", spec, "--duration", "5", "--out",
                                str(tmp_path / "run"), "--no-figures", "--no-mf4")
    assert code == 1 and "Traceback" not in err
    # Found from the heartbeats already, before the start, or from PLANT_STATE after it.
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["verdict"]["verdict"] == "FAIL" and "two senders of" in m["exit_reason"]


def test_sigterm_is_reported_with_the_time_simulated(tmp_path):
    proc, _ = _running(tmp_path)
    try:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        end(proc)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert proc.returncode == 1 and "Traceback" not in err
    assert m["exit_reason"] == "terminated by SIGTERM"
    assert 0 < m["simulated_s"] < 30 and f"{m['simulated_s']:g} of 30 s simulated" in out


def test_deleted_run_folder_ends_the_run_with_its_results(tmp_path):
    import shutil

    out = tmp_path / "run"
    proc, _ = _running(out)
    try:
        shutil.rmtree(out)
        t = time.monotonic()
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - t
    finally:
        end(proc)
    assert proc.returncode == 1 and "Traceback" not in err
    # Ended within 2 s; then the nodes get 3 s to stop; the rest is margin for a loaded machine.
    assert took < 2.0 + 3.0 + 3.0
    m = json.loads((out / "metrics.json").read_text())
    assert m["verdict"]["verdict"] == "FAIL"
    assert "folder was deleted" in m["exit_reason"]
    assert (out / "bus.asc").stat().st_size > 100_000


def test_full_disk_ends_the_run_in_one_line(tmp_path):
    import resource

    def small_files():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # write() then fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    proc = subprocess.Popen([*HIL, "run", "--clock", "lockstep", "--duration", "20", "--out",
                             str(tmp_path), "--no-figures"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=small_files)
    try:
        out, err = proc.communicate(timeout=240)
    finally:
        end(proc)
    assert proc.returncode == 1 and "Traceback" not in err
    assert "File too large" in out + err


def test_ctrl_c_during_start_up(tmp_path):
    proc = subprocess.Popen([*HIL, "run", "--duration", "5", "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "nodes.json").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        pids = json.loads((tmp_path / "nodes.json").read_text())
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        end(proc)
    assert proc.returncode == 1 and "Traceback" not in err
    assert "interrupted (Ctrl-C) during start-up" in out + err
    assert all(_gone(pid) for pid in pids.values()), pids
