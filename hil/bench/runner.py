"""``hil run``: the hub, the three node processes, the scenario, the bus log and the summary.

The runner is the RUNNER node of the DBC: it sends BENCH_CONTROL, listens to everything, logs
every frame (ASC, flushed every 100 ms so a crash loses at most that), records the signals per
plant tick and watches heartbeats and child processes. A node that dies ends the run within a
second or so, with its name and exit code.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from hil.bench.recorder import Recorder
from hil.config import Config, dump
from hil.contract.codec import Codec, Receiver, load_database
from hil.contract.enums import Clock, Command, scenario_of
from hil.runtime.node import FAULT, READY, STOPPED
from hil.runtime.process import terminate
from hil.transport.connect import EmbeddedBus, embedded_bus, open_bus

HEARTBEATS = {"plant": "HEARTBEAT_PLANT", "controller": "HEARTBEAT_CONTROLLER", "ecu": "HEARTBEAT_ECU"}


class RunError(RuntimeError):
    """The run could not be carried out (exit code 1); the message says why."""


@dataclass
class RunOptions:
    case: str
    clock: str = "realtime"
    duration: float | None = None
    bus: str | None = None
    ecu: str = "emulated"            # emulated | external
    out: Path | None = None
    startup_timeout: float = 60.0    # first start compiles the numba kernels
    progress: bool = True
    extra_node_args: list[str] = field(default_factory=list)


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path
    report: Path

    def tail(self, lines: int = 5) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class BenchRun:
    def __init__(self, cfg: Config, opts: RunOptions) -> None:
        self.cfg, self.opts = cfg, opts
        self.duration = opts.duration or cfg["simulation"]["duration"]
        self.tick = cfg["bench"]["tick"]
        self.n_ticks = int(round(self.duration / self.tick))
        self.out = opts.out or Path("runs") / time.strftime(f"%Y%m%d-%H%M%S-{opts.case}-{opts.clock}")
        self.out.mkdir(parents=True, exist_ok=True)
        self.codec = Codec(load_database())
        self.receiver = Receiver(self.codec, ["PLANT_STATE", "GAP_CMD", "ECU_STATUS", "PLANT_ROAD",
                                              *HEARTBEATS.values()])
        self.recorder = Recorder(self.n_ticks, self.tick)
        self.heartbeat_ids = {self.codec.message(n).frame_id for n in HEARTBEATS.values()}
        self.plant_state_id = self.codec.message("PLANT_STATE").frame_id
        self.frames_seen: list[can.Message] = []
        self.plant_frames = 0
        self.children: list[Child] = []
        self.heartbeat: dict[str, dict] = {}
        self.hub: EmbeddedBus | None = None
        self.exit_reason = "not started"

    # --- processes ---------------------------------------------------------------------------
    def _spawn(self, name: str, spec: str, cfg_path: Path) -> Child:
        log, report = self.out / f"{name}.log", self.out / f"{name}.json"
        cmd = [sys.executable, "-m", "hil", name, "--bus", spec, "--config", str(cfg_path),
               "--clock", self.opts.clock, "--report", str(report), "--parent", str(os.getpid()),
               *self.opts.extra_node_args]
        if name == "plant":
            cmd += ["--duration", str(self.duration)]
        fh = open(log, "w")  # noqa: SIM115  (the child owns it until it exits)
        # A session of its own: Ctrl-C reaches the runner only, which stops the nodes in order;
        # should the runner die, each node notices (--parent) and ends.
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
        fh.close()
        return Child(name, proc, log, report)

    def _stop_children(self, grace: float = 3.0) -> None:
        for c in self.children:
            if c.proc.poll() is None:
                os.kill(c.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace   # all were told at once: one grace for all
        for c in self.children:
            terminate(c.proc, max(0.0, deadline - time.monotonic()))

    def _dead_child(self) -> Child | None:
        for c in self.children:
            code = c.proc.poll()
            if code is not None and not (code == 0 and self._finished()):
                return c
        return None

    def _finished(self) -> bool:
        hb = self.heartbeat.get("HEARTBEAT_PLANT")
        return hb is not None and hb["STATE"] == STOPPED and self._started

    # --- bus ---------------------------------------------------------------------------------
    def _control(self, command: int) -> None:
        msg = self.codec.encode("BENCH_CONTROL", {"COMMAND": command,
                                                  "SCENARIO": scenario_of(self.opts.case),
                                                  "CLOCK": Clock[self.opts.clock.upper()]})
        msg.timestamp = time.time()
        self.bus.send(msg)
        self.writer.on_message_received(msg)

    def _pump(self, timeout: float) -> None:
        """Log every frame; decode only heartbeats now (the rest after the run, off the clock)."""
        msg = self.bus.recv(timeout)
        while msg is not None:
            self.writer.on_message_received(msg)
            self.frames += 1
            if msg.arbitration_id in self.heartbeat_ids:
                name = self.receiver.update(msg, time.perf_counter())
                if name is not None:
                    self.heartbeat[name] = self.receiver.values(name)
            else:
                self.frames_seen.append(msg)
                if msg.arbitration_id == self.plant_state_id:
                    self.plant_frames += 1
            msg = self.bus.recv(0.0)

    def _decode_recorded(self) -> None:
        """Feed the frames of the run through the receiver (E2E, counters) into the recorder."""
        for msg in self.frames_seen:
            name = self.receiver.update(msg, msg.timestamp)
            if name is not None:
                self.recorder.add(name, self.receiver.values(name))

    def _wait_heartbeats(self, names: list[str], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._pump(0.05)
            missing = [n for n in names if self.heartbeat.get(HEARTBEATS[n], {}).get("STATE") != READY]
            if not missing:
                return
            dead = self._dead_child()
            if dead is not None:
                raise RunError(f"{dead.name} exited with code {dead.proc.returncode} during start-up:\n"
                               f"{dead.tail()}")
        external = " (is the real ECU powered and on this bus?)" if "ecu" in missing and \
            self.opts.ecu == "external" else ""
        raise RunError(f"no READY heartbeat from {', '.join(missing)} within {timeout:.0f} s{external}")

    # --- the run -----------------------------------------------------------------------------
    def execute(self) -> dict:
        cfg_path = self.out / "config.yaml"
        cfg_path.write_text(dump(self.cfg))
        spec = self.opts.bus
        if spec is None:
            self.hub = embedded_bus()
            spec = self.hub.spec
        self.spec = spec
        try:
            self.bus = open_bus(spec, self.cfg["bus"])
        except BaseException:
            if self.hub is not None:
                self.hub.stop()
            raise
        self.writer = can.ASCWriter(str(self.out / "bus.asc"))
        self.frames, self._started = 0, False
        t_start = time.monotonic()
        try:
            nodes = ["plant", "controller"] + (["ecu"] if self.opts.ecu == "emulated" else [])
            self.children = [self._spawn(n, spec, cfg_path) for n in nodes]
            pids = {c.name: c.proc.pid for c in self.children}
            if self.hub is not None and self.hub.pid is not None:
                pids["hub"] = self.hub.pid
            (self.out / "nodes.json").write_text(json.dumps(pids))
            _say(f"hil run: {self.opts.case}, {self.opts.clock} clock, {self.duration:g} s on {spec}; "
                 f"waiting for {', '.join(HEARTBEATS)} heartbeats ...")
            self._wait_heartbeats(list(HEARTBEATS), self.opts.startup_timeout)
            self._control(Command.START)
            self._started = True
            self.exit_reason = self._monitor()
        except KeyboardInterrupt:
            self.exit_reason = "interrupted (Ctrl-C)"
        finally:
            if self._started:
                self._control(Command.STOP)
            self._stop_children()
            self.writer.stop()
            self.bus.shutdown()
            if self.hub is not None:
                self.hub.stop()
        wall = time.monotonic() - t_start
        self._decode_recorded()
        return self._metrics(wall)

    def _monitor(self) -> str:
        t0 = last_progress = time.monotonic()
        ctrl_period = self.codec.cycle_time("BENCH_CONTROL")
        next_ctrl = t0 + ctrl_period
        frames0 = 0
        limit = 5.0 * self.duration + 30.0
        while True:
            self._pump(0.02)
            now = time.monotonic()
            if self._finished():
                self._pump(0.2)   # the last answers still in flight
                return "completed"
            dead = self._dead_child()
            if dead is not None:
                code = dead.proc.returncode
                _say(f"hil run: node {dead.name} died (exit code {code}) after {self.plant_frames} "
                     f"plant ticks")
                raise_tail = dead.tail()
                if raise_tail:
                    _say(raise_tail)
                return f"node {dead.name} died (exit code {code})"
            faults = [n for n, hb in self.heartbeat.items() if hb["STATE"] == FAULT]
            if faults:
                return f"fault reported by {', '.join(faults)}"
            if now - t0 > limit:
                return f"timeout: the plant did not finish within {limit:.0f} s"
            if now >= next_ctrl:   # cyclic, on absolute deadlines; ignored by running nodes
                self._control(Command.START)
                self.writer.file.flush()
                next_ctrl += ctrl_period * (1 + int((now - next_ctrl) / ctrl_period))
            if self.opts.progress and now - last_progress >= 0.5:
                fps = (self.frames - frames0) / (now - last_progress)
                frames0, last_progress = self.frames, now
                hb = self.heartbeat.get("HEARTBEAT_PLANT", {})
                stats = self.receiver.stats()
                _say(f"  t = {self.plant_frames * self.tick:6.2f} / {self.duration:g} s  "
                     f"late ticks {hb.get('LATE_TICKS', 0):5.0f}  {fps:7.0f} frames/s  "
                     f"e2e errors {stats['crc_errors']}  lost {stats['lost']}")

    def _metrics(self, wall: float) -> dict:
        reports = {}
        for c in self.children:
            try:
                reports[c.name] = json.loads(c.report.read_text())
            except (OSError, ValueError):
                reports[c.name] = None
        rec = self.recorder.metrics()
        stats = self.receiver.stats()
        plant = reports.get("plant") or {}
        timing = plant.get("timing", {})
        node_rx = [r["rx"] for r in reports.values() if r]
        from hil.bench.cycle import RULE, cycle_times_from_log
        log = self.out / "bus.asc"
        cycles = cycle_times_from_log(log, self.codec) if log.exists() else {}
        return {
            "case": self.opts.case, "clock": self.opts.clock, "bus": self.spec,
            "ecu": self.opts.ecu, "duration_s": self.duration, "wall_s": wall,
            "exit_reason": self.exit_reason,
            "rms_body_m": rec["rms_body_m"], "rms_wheel_m": rec["rms_wheel_m"],
            "valve_active_s": rec["valve_active_s"],
            "ticks": plant.get("ticks", rec["ticks_recorded"]),
            "ticks_recorded": rec["ticks_recorded"],
            "late_ticks": timing.get("late_ticks"),
            "late_fraction": timing.get("late_fraction"),
            "tick_stalls": {k: timing.get(k) for k in ("stalls", "stall_ms_total", "stall_ms_max",
                                                       "late_after_stall", "late_other")},
            "tick_lateness_us": timing.get("lateness_us"),
            "tick_processing_us": timing.get("processing_us"),
            "stale_status": plant.get("stale_status"),
            "answer_timeouts": plant.get("answer_timeouts"),
            "frames_lost": stats["lost"] + sum(r["lost"] for r in node_rx),
            "e2e_errors": stats["e2e_errors"] + sum(r["e2e_errors"] for r in node_rx),
            "frames_logged": self.frames,
            "loop_latency_us": plant.get("loop_latency_us"),
            "loop_latency_ticks": plant.get("loop_latency_ticks"),
            "loop_latency_from_tick_us": plant.get("loop_latency_from_tick_us"),
            "cycle_times": cycles,
            "cycle_rule": RULE,
            "node_options": list(self.opts.extra_node_args),
            "nodes": reports,
            "out": str(self.out),
        }
