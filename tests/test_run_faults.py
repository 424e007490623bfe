"""`hil run --faults`: the timeline on the multi-process bench, its marks, reactions and verdict."""

from __future__ import annotations

import json

import can
import pytest
from bench_helpers import hil_json

from hil.bench.control import SenderWatch
from hil.bench.faults import (
    FaultEvent,
    FaultyBus,
    PlantTime,
    RunFaults,
    expects_safe,
    fault_windows,
    make_fault,
    withholds,
    write_timeline,
)
from hil.bench.observers import fault_reactions
from hil.bench.scenario import load_timeline
from hil.bench.verdicts import judge_run
from hil.cli import main
from hil.config import ConfigError
from hil.contract.codec import Codec, load_database
from hil.contract.enums import EcuFault, EcuState, Mode, label

STOP = "faults:\n  - {kind: stop, message: GAP_CMD, start: 0.2, duration: 0.02}\n"
STATE = {"YS": 0.0, "YR": 0.0, "DYS": 0.0, "DYR": 0.0, "VX": 0.0, "DEFLECTION": 0.0,
         "ACC_BODY": 0.0, "ACC_WHEEL": 0.0}


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec(load_database())


def _file(tmp_path, text: str, name: str = "faults.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("text, line, words", [
    ("faults:\n  - {kind: stop, message: GAP_CMD}\n  - {kind: drop, message: ECU_STATUS}\n", 3,
     "sent by the ECU under test"),
    ("faults:\n  - {kind: node_pause, node: hub, start: 0.1, duration: 0.1}\n", 2, "no node 'hub'"),
    ("stimulus:\n  mode: 1\nfaults: []\n", 1, "not for hil run"),
    ("faults:\n  - {kind: stop, mesage: GAP_CMD}\n", 2, "unknown parameter"),
])
def test_a_bad_faults_file_names_file_and_line(tmp_path, codec, text, line, words) -> None:
    path = _file(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_timeline(path, codec)
    assert f"{path}:{line})" in str(exc.value) and words in str(exc.value)


def test_hil_run_with_a_bad_faults_file_exits_2_in_one_line_and_makes_no_folder(tmp_path, capsys):
    path = _file(tmp_path, "faults:\n  - {kind: crc, message: HEARTBEAT_ECU, start: 0.1}\n")
    out = tmp_path / "run"
    assert main(["run", "--faults", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{path}:2" in err and "Traceback" not in err
    assert not out.exists()


def test_the_timeline_a_run_writes_reads_back(tmp_path, codec) -> None:
    faults = [make_fault("counter", 0.1, "GAP_CMD", count=10, codec=codec, mode="freeze"),
              make_fault("babble", 0.2, duration=0.01, id=0x7F0, rate=2000.0),
              make_fault("node_pause", 0.3, duration=0.05, node="controller")]
    write_timeline(tmp_path / "faults.yaml", faults)
    assert load_timeline(tmp_path / "faults.yaml", codec) == faults


def _plant_state(codec: Codec, k: int) -> can.Message:
    return codec.encode("PLANT_STATE", {"TICK": k, **STATE})


def test_a_node_times_its_faults_by_the_plant_ticks_it_sees(codec) -> None:
    """The controller's bus: GAP_CMD k answers PLANT_STATE k; with the stop on ticks 200..219
    exactly those 20 commands are missing, whatever the wall clock did."""
    hub = can.Bus(interface="virtual", channel="runfaults-t", receive_own_messages=False)
    ctrl = can.Bus(interface="virtual", channel="runfaults-t", receive_own_messages=False)
    tick = 1e-3
    t = PlantTime(codec, tick)
    bus = FaultyBus(ctrl, codec, [make_fault("stop", 0.2, "GAP_CMD", duration=0.02)], t.now, watch=t.see)
    sent = []
    try:
        for k in range(300):
            hub.send(_plant_state(codec, k))
            msg = bus.recv(1.0)
            assert codec.name_of(msg) == "PLANT_STATE"
            bus.send(codec.encode("GAP_CMD", {"TICK": k, "MODE": Mode.ACTIVE, "GAP_REF": 3e-4,
                                              "C_OPT": 1000.0}))
            got = hub.recv(0.0)
            if got is not None:
                sent.append(int(codec.decode(got)[1]["TICK"]))
    finally:
        bus.shutdown()
        hub.shutdown()
    assert sorted(set(range(300)) - set(sent)) == list(range(200, 220))
    assert [(e.edge, e.t) for e in bus.events] == [("start", 0.2), ("end", pytest.approx(0.22))]


def test_one_sender_resuming_after_a_burst_is_one_sender(codec) -> None:
    """A stopped message comes back with its counter advanced: one chain, not two senders."""
    frames = [_plant_state(codec, k) for k in range(200)]
    watch = SenderWatch(codec)
    kept = frames[:50] + frames[70:]
    assert all(watch.offer("PLANT_STATE", f) is None for f in kept)


def test_which_faults_must_trip_the_ecu(codec) -> None:
    tick, n = 1e-3, 5
    trips = [make_fault("stop", 0.1, "GAP_CMD", duration=0.02),
             make_fault("crc", 0.1, "GAP_CMD", count=20),
             make_fault("counter", 0.1, "GAP_CMD", duration=0.05, mode="freeze"),
             make_fault("node_pause", 0.1, duration=0.05, node="controller")]
    not_trips = [make_fault("stop", 0.1, "GAP_CMD", duration=0.004),   # shorter than the watchdog
                 make_fault("drop", 0.1, "GAP_CMD", duration=0.05, every=2),
                 make_fault("delay", 0.1, "GAP_CMD", duration=0.05, delay=1e-4),
                 make_fault("stop", 0.1, "PLANT_ROAD", duration=0.05)]
    assert all(expects_safe(f, tick, n) for f in trips)
    assert not any(expects_safe(f, tick, n) for f in not_trips)


def test_the_lockstep_plant_knows_which_answers_a_fault_withholds() -> None:
    tick = 1e-3
    timeline = [make_fault("stop", 0.2, "GAP_CMD", duration=0.02),
                make_fault("crc", 0.3, "PLANT_STATE", count=3),
                make_fault("signal_override", 0.1, "GAP_CMD", duration=0.5, signal="C_OPT", value=0.0),
                make_fault("node_pause", 0.35, duration=0.01, node="ecu")]
    stopped = [k for k in range(400) if withholds(timeline, "GAP_CMD", k * tick, tick)]
    assert stopped == list(range(200, 220))           # a changed signal still arrives: waited for
    assert [k for k in range(400) if withholds(timeline, "PLANT_STATE", k * tick, tick)] == [300, 301, 302]
    paused = [k for k in range(400) if withholds(timeline, "ECU_STATUS", k * tick, tick, "ecu")]
    assert paused == list(range(350, 360))
    assert not withholds(timeline, "ECU_STATUS", 0.355, tick)    # not without its sender's name


def test_the_plant_cannot_be_paused(codec) -> None:
    with pytest.raises(ValueError, match="bench's clock"):
        RunFaults(codec, [make_fault("node_pause", 0.1, duration=0.01, node="plant")], 1e-3, 5)


def _metrics(codec, safe_entries: list[dict], fault=None) -> dict:
    fault = fault or make_fault("stop", 0.2, "GAP_CMD", duration=0.02)
    events = [FaultEvent(0.2, "start", fault.label, fault.kind),
              FaultEvent(0.22, "end", fault.label, fault.kind)]
    windows = fault_windows(codec, [fault], events, 0.5, 1e-3, 5)
    return {"exit_reason": "completed", "late_fraction": 0.0, "answer_timeouts": 20,
            "frames_lost": 3, "e2e_errors": 0, "ecu_safe_entries": len(safe_entries),
            "ecu_state": {"safe_entries": safe_entries}, "faults": windows,
            "fault_reactions": fault_reactions(windows, safe_entries)}


def test_verdict_expects_the_safe_a_fault_causes_and_fails_when_it_does_not_come(cfg, codec) -> None:
    timeout = label(EcuFault.COMMAND_TIMEOUT)
    good = _metrics(codec, [{"t": 0.205, "fault": timeout, "left_t": 0.221}])
    v = judge_run(good, cfg.verdict)
    assert v.passed, v.reason()
    assert good["fault_reactions"][0]["safe_after_ms"] == pytest.approx(5.0)
    assert good["fault_reactions"][0]["left_safe_after_ms"] == pytest.approx(1.0)
    assert any("frames lost" in n for n in v.not_judged)
    never = judge_run(_metrics(codec, []), cfg.verdict)
    assert [c.name for c in never.failures] == ["SAFE after stop GAP_CMD", "left SAFE after stop GAP_CMD"]
    late = judge_run(_metrics(codec, [{"t": 0.22, "fault": timeout, "left_t": 0.23}]), cfg.verdict)
    assert [c.name for c in late.failures] == ["SAFE after stop GAP_CMD", "left SAFE after stop GAP_CMD"]
    stuck = judge_run(_metrics(codec, [{"t": 0.205, "fault": timeout}]), cfg.verdict)
    assert [c.name for c in stuck.failures] == ["left SAFE after stop GAP_CMD"]
    stray = judge_run(_metrics(codec, [{"t": 0.205, "fault": timeout, "left_t": 0.221},
                                       {"t": 0.4, "fault": timeout, "left_t": 0.41}]), cfg.verdict)
    assert [c.name for c in stray.failures] == ["unexpected SAFE entries"]


# --- the bench: processes ---------------------------------------------------------------------
def _run(tmp_path, *extra: str):
    faults = _file(tmp_path, STOP)
    return hil_json("run", "--clock", "lockstep", "--duration", "0.4", "--faults", str(faults),
                    "--out", str(tmp_path / "run"), "--no-compare", "--no-figures", "--no-mf4", *extra)


@pytest.mark.slow
def test_lockstep_run_with_gap_cmd_stopped(tmp_path, cfg):
    code, doc, err = _run(tmp_path)
    assert doc is not None, err
    assert code == (0 if doc["verdict"]["verdict"] == "PASS" else 1), err
    assert doc["verdict"]["verdict"] == "PASS", doc["verdict"]["reason"]
    tick, n = cfg.bench.tick, cfg.bench.safe_after_cycles
    [w] = doc["faults"]
    assert (w["target"], w["transmitter"], w["start_s"], w["ended"]) == ("GAP_CMD", "CONTROLLER", 0.2, True)
    assert w["end_s"] == pytest.approx(0.22)
    [r] = doc["fault_reactions"]
    assert 0 < r["safe_after_ms"] <= (n + 1) * tick * 1e3
    assert r["reason"] == label(EcuFault.COMMAND_TIMEOUT)
    assert 0 < r["left_safe_after_ms"] <= (n + 1) * tick * 1e3
    assert doc["ecu_state"]["state_sequence"][-2:] == [label(EcuState.SAFE), label(EcuState.ACTIVE)]
    # the lockstep plant knew the timeline: it waited for none of the 20 withheld commands
    assert doc["answer_timeouts"] == 0 and doc["nodes"]["plant"]["answers_withheld_by_faults"] == 20
    run = tmp_path / "run"
    codec = Codec(load_database())
    # the bus log as python-can reads it (the marks skipped): no GAP_CMD of the stopped ticks
    ticks = [int(codec.decode(m)[1]["TICK"]) for m in can.LogReader(str(run / "bus.asc"))
             if codec.name_of(m) == "GAP_CMD"]
    assert not set(ticks) & set(range(200, 220)) and set(range(100, 200)) <= set(ticks)
    marks = [line for line in (run / "bus.asc").read_text().splitlines() if "hil fault" in line]
    assert [m.split("hil fault ")[1].split(":")[0] for m in marks] == ["start", "end"]
    events = json.loads((run / "bus.faults.json").read_text())
    assert [(e["edge"], e["label"]) for e in events] == [("start", "stop GAP_CMD"), ("end", "stop GAP_CMD")]


@pytest.mark.slow
def test_a_node_killed_by_a_fault_dies_at_its_tick(tmp_path, cfg):
    """node_kill of the controller in lockstep: the node kills itself before it answers the start
    tick, the run goes on as the fault wants (not "a node died"), the ECU's watchdog counts
    safe_after_cycles ticks from there — the same whatever the machine's load."""
    faults = _file(tmp_path, "faults:\n  - {kind: node_kill, start: 0.2, node: controller}\n")
    code, doc, err = hil_json("run", "--clock", "lockstep", "--duration", "0.3", "--faults",
                              str(faults), "--out", str(tmp_path / "run"), "--no-compare",
                              "--no-figures", "--no-mf4")
    assert doc is not None and code == 0, err
    assert doc["exit_reason"] == "completed" and doc["verdict"]["verdict"] == "PASS"
    [r] = doc["fault_reactions"]
    assert r["safe_after_ms"] == pytest.approx(cfg.bench.safe_after_cycles * cfg.bench.tick * 1e3)
    codec = Codec(load_database())
    ticks = [int(codec.decode(m)[1]["TICK"]) for m in can.LogReader(str(tmp_path / "run" / "bus.asc"))
             if codec.name_of(m) == "GAP_CMD"]
    assert max(ticks) == 199


@pytest.mark.slow
def test_an_ecu_that_reacts_too_late_fails_the_run(tmp_path):
    code, doc, err = _run(tmp_path, "--ecu-defect", "late_safe")
    assert doc is not None, err
    assert code == 1 and doc["verdict"]["verdict"] == "FAIL"
    failed = [c["name"] for c in doc["verdict"]["checks"] if c["verdict"] == "FAIL"]
    assert "SAFE after stop GAP_CMD" in failed, doc["verdict"]["reason"]
    assert "SAFE after stop GAP_CMD" in err


@pytest.mark.slow
def test_runner_faults_from_python(tmp_path):
    """RunOptions.faults: the runner babbles (its bus log has the frames) and pauses the
    controller by pid; the ECU goes SAFE for the pause and no other time."""
    import signal

    from hil.bench.busrecorder import read_signals
    from hil.bench.session import BenchRun, RunOptions
    from hil.config import load

    cfg = load()
    faults = [make_fault("babble", 0.1, duration=0.01, id=0x7F0, rate=2000.0),
              make_fault("node_pause", 0.2, duration=0.03, node="controller")]
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        bench = BenchRun(cfg, RunOptions(case="active2", clock="lockstep", duration=0.3,
                                         out=tmp_path / "run", mf4=False, progress=False,
                                         faults=faults))
        m = bench.execute()
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    m.judge(read_signals(bench.stream.csv_path), cfg.verdict)
    assert m.exit_reason == "completed"
    babble, pause = m.faults
    assert (babble["transmitter"], babble["start_s"], babble["end_s"]) == ("RUNNER", 0.1, pytest.approx(0.11))
    assert pause["expects_safe"] and pause["start_s"] == 0.2
    babbled = [msg for msg in can.LogReader(str(tmp_path / "run" / "bus.asc")) if msg.arbitration_id == 0x7F0]
    assert len(babbled) == pytest.approx(2000.0 * 0.01, abs=1)
    reaction = next(r for r in m.fault_reactions if r["fault"] == pause["label"])
    assert 0 < reaction["safe_after_ms"] <= pause["reaction_limit_s"] * 1e3
    # The controller stops itself before it answers the start tick, whatever the machine's load:
    # the ECU's watchdog then counts safe_after_cycles PLANT_STATE frames without a command.
    assert reaction["safe_after_ms"] == pytest.approx(cfg.bench.safe_after_cycles * cfg.bench.tick * 1e3)
    assert m.passed, m.verdict["reason"]


def test_count_ended_fault_gets_its_end_marked_in_the_asc_log(tmp_path, codec) -> None:
    """A fault ended after N frames ends where its transmitter counted them: that end goes into
    the bus log after the run, in time order, from the fault's own start mark."""
    from hil.bench.faults import mark_count_ends

    counted = make_fault("drop", 0.010, "GAP_CMD", count=3)
    timed = make_fault("stop", 0.012, "PLANT_STATE", duration=0.002)
    path = tmp_path / "bus.asc"
    writer = can.ASCWriter(str(path))
    epoch = 1_700_000_000.0
    for k in range(20):
        t = k * 1e-3
        for f in (counted, timed):      # the live marks (EdgeMarks): starts and timed ends
            if abs(t - f.start) < 1e-9:
                writer.log_event(f"hil fault start: {f.label} (bench time {t:.6f} s)", epoch + t)
        if abs(t - 0.014) < 1e-9:
            writer.log_event(f"hil fault end: {timed.label} (bench time {t:.6f} s)", epoch + t)
        writer.on_message_received(can.Message(arbitration_id=0x100, data=bytes(8), timestamp=epoch + t))
    writer.stop()
    events = [FaultEvent(0.010, "start", counted.label, counted.kind),
              FaultEvent(0.0125, "end", counted.label, counted.kind),
              FaultEvent(0.012, "start", timed.label, timed.kind),
              FaultEvent(0.014, "end", timed.label, timed.kind)]
    assert mark_count_ends(path, [counted, timed], events) == 1
    lines = path.read_text().splitlines()
    marks = [ln.split("hil fault ")[1] for ln in lines if "hil fault" in ln]
    assert marks == [f"start: {counted.label} (bench time 0.010000 s)",
                     f"start: {timed.label} (bench time 0.012000 s)",
                     f"end: {counted.label} (bench time 0.012500 s)",
                     f"end: {timed.label} (bench time 0.014000 s)"]
    end = next(ln for ln in lines if f"end: {counted.label}" in ln)
    assert float(end.split()[0]) == pytest.approx(0.0125)
    before = lines[lines.index(end) - 1]
    assert float(before.split()[0]) <= 0.0125 < float(lines[lines.index(end) + 1].split()[0])
    assert len(list(can.LogReader(str(path)))) == 20      # python-can still reads every frame
