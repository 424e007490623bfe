"""``hil run``: one bench run — the bus, the run folder, the nodes, the scenario, the metrics.

:class:`BenchRun` puts the parts together, each with one job: :mod:`hil.bench.children` (the node
processes and their supervision), :mod:`hil.bench.busrecorder` (the bus log and the recording,
streamed to disk), :mod:`hil.bench.control` (BENCH_CONTROL, heartbeats, foreign senders) and
:mod:`hil.bench.metrics` (the typed result).

Faults (``RunOptions.faults``, ``hil run --faults FILE``): the run folder gets the timeline as
``faults.yaml``, every node gets ``--faults`` with it and applies the faults on the messages it
sends; the runner applies its own (BENCH_CONTROL, babble) on its bus and pauses / kills nodes by
pid (:class:`hil.bench.faults.RunFaults`). Their edges are marked in the bus log as they pass,
written exactly (each transmitter's own) to ``bus.faults.json`` and ``metrics.json``.

Seams for fault injection and verdicts: ``RunOptions.wrap_bus`` wraps the runner's bus,
``RunOptions.extra_node_args`` reaches every node's command line (and so its bus), and
:meth:`BenchRun.observe` sees every frame with its bench time. The run's exit code comes from
``BenchMetrics.verdict`` alone.

Nothing is created on disk before the bus opens; a run that fails after that leaves a
``metrics.json`` with verdict FAIL and the reason, never a folder that looks like a run.
"""

from __future__ import annotations

import json
import logging
import select
import shutil
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType

import can

from hil.bench.busrecorder import BusLog, Observer, SignalStream, record_path, write_bus_mf4
from hil.bench.children import Children
from hil.bench.control import Control
from hil.bench.cycle import RULE, CycleTimes
from hil.bench.faults import Fault, RunFaults
from hil.bench.foreign import ForeignTraffic
from hil.bench.metrics import COMPLETED, BenchMetrics
from hil.config import Config, dump
from hil.contract.codec import Codec, load_database
from hil.contract.enums import HEARTBEATS, Command, NodeState
from hil.transport import bus_fileno
from hil.transport.connect import (
    BusUnavailable,
    EmbeddedBus,
    bus_counts,
    embedded_bus,
    link_problem,
    open_bus,
)

log = logging.getLogger("hil.run")

#: Frames up to which a failed run still gets its MF4 bus log (bounded so
#: that a run ends within 2 s of a fault whatever its length).
FAILED_RUN_POSTPROCESS_FRAMES = 20_000
#: The start of the reason of a run ended by a node's FAULT heartbeat.
FAULT_REPORTED = "fault reported by"
#: Longest time one pass of the runner's loop spends on frames before its checks [s].
PUMP_BUDGET = 0.05
#: The runner reads the bus in batches this far apart [s]: it logs and watches and answers
#: nothing, so it need not wake for every frame (3 a tick); each frame keeps the time the bus
#: received it (``msg.timestamp``, the kernel's on udp_loopback), so the log's times stay the
#: frames'. Its BENCH_CONTROL (100 ms) and its checks keep their timing. A run with runner faults
#: (babble, delayed frames, node pauses) reads as frames come, for the faults' timing.
RX_BATCH = 5e-3
#: Longest the runner reads on after a node ended cleanly, for its last frames [s].
CLEAN_END_DRAIN = 60.0
#: Heartbeat cycles (DBC) a running node may stay silent while the others' frames come before
#: the run ends: it hangs, is stopped or has lost the bus (a run must not go on for thousands
#: of ticks with its ECU in SAFE and end "completed").
HEARTBEAT_SILENCE_CYCLES = 10
HEARTBEAT_NAMES = frozenset(HEARTBEATS.values())
#: The runner's receive buffer on the embedded bus [bytes]: it reads every frame, foreign ones too,
#: in batches; what it cannot read while the machine holds it back waits here. The kernel grants
#: up to ``net.core.rmem_max`` and doubles it: 8 MB on the 2-core VM (rmem_max 4 MB), ~10 000
#: frames, 0.7 s of a 10 000/s flood beside the bench's own frames; 0.4 MB where rmem_max is the
#: kernel's default. A node's buffer keeps the bus's default.
RUNNER_RCVBUF = 4 << 20
#: Files a run writes: removed from a reused --out first, so nothing of an older run survives.
ARTEFACTS = ("metrics.json", "config.yaml", "nodes.json", "bus.asc", "bus.blf", "bus.mf4",
             *(str(record_path(Path(f"bus.{ext}"))) for ext in ("asc", "blf")),
             "faults.yaml", "bus.faults.json", "ecu_state.png",
             "signals.csv", "signals.csv.rows", "signals.mf4", "signals.png", "timing_histogram.png",
             "cycle_times.png",
             *(f"{n}.{ext}" for n in HEARTBEATS for ext in ("log", "json", "npz")))


class RunError(RuntimeError):
    """The run could not be carried out (exit code 1); the message says why."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM reached the runner; ``signame`` says which."""

    def __init__(self, signame: str) -> None:
        super().__init__(signame)
        self.signame = signame


class _BusFailed(Exception):
    pass


class _WriteFailed(Exception):
    pass


@dataclass
class RunOptions:
    case: str
    clock: str = "realtime"
    duration: float | None = None
    bus: str | None = None
    ecu: str = "emulated"            # emulated | external
    plant: str = "process"           # process | external (started by someone else)
    controller: str = "process"      # process | external
    out: Path | None = None
    log_format: str = "asc"          # asc | blf: the live bus log
    mf4: bool = True                 # also bus.mf4 (converted after the run)
    startup_timeout: float = 60.0    # first start compiles the numba kernels
    progress: bool = True
    extra_node_args: list[str] = field(default_factory=list)
    wrap_bus: Callable[[can.BusABC], can.BusABC] | None = None
    faults: list[Fault] = field(default_factory=list)   # the timeline (hil.bench.faults)


def raise_interrupted(signum: int, frame: FrameType | None) -> None:
    """Signal handler: SIGINT / SIGTERM end the run as :class:`Interrupted`."""
    raise Interrupted(signal.Signals(signum).name)


def new_run_folder(base: Path, name: str) -> Path:
    """``base/name``, or ``name-2``, ``-3``... : created here, never shared with another run."""
    base.mkdir(parents=True, exist_ok=True)
    for i in range(1, 1000):
        path = base / (name if i == 1 else f"{name}-{i}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    raise RunError(f"no free run folder name under {base}")


class BenchRun:
    def __init__(self, cfg: Config, opts: RunOptions) -> None:
        self.cfg, self.opts = cfg, opts
        self.duration = opts.duration or cfg.simulation.duration
        self.tick = cfg.bench.tick
        self.n_ticks = int(round(self.duration / self.tick))
        self.codec = Codec(load_database())
        self.control = Control(self.codec, opts.case, opts.clock)
        self.out: Path | None = opts.out          # the run folder, once the bus is open
        self.spec = opts.bus or ""
        self.embedded: EmbeddedBus | None = None     # the embedded bus, when no --bus was given
        self.bus: can.BusABC | None = None
        self.member: can.BusABC | None = None
        self.buslog: BusLog | None = None
        self.stream: SignalStream | None = None
        self.children: Children | None = None
        self.observers: list[Observer] = []
        self.cycles = CycleTimes(self.codec)
        self.exit_reason = "not started"
        self.wall = 0.0
        self.folder_lost = False
        self.heard: dict[str, float] = {}    # heartbeat name -> the runner's clock when last read
        self.dropped_at: dict[str, int] = {}  # ... and the runner's kernel drops by then
        self.foreign = ForeignTraffic(self.codec)   # what the bus carried that no node sent
        self.last_heard = 0.0                # ... and the last frame of any sender
        # A node a fault pauses or kills is silent by design.
        self.silence_excused = {f.param("node") for f in opts.faults
                                if f.kind in ("node_pause", "node_kill")}
        self.bus_failed = False                    # the runner's bus raised: not used again
        self.shutdown_failure: str | None = None   # ... as it was shut down after the run
        self.prepared = False       # the run folder made and its files opened
        self.faults = (RunFaults(self.codec, opts.faults, self.tick, cfg.bench.safe_after_cycles)
                       if opts.faults else None)
        if self.faults is not None:
            self.faults.check_started(self._nodes())

    def observe(self, fn: Observer) -> None:
        """Call ``fn(msg, bench_time)`` for every frame the runner sends or receives."""
        self.observers.append(fn)

    # --- set-up ------------------------------------------------------------------------------
    def _open_bus(self) -> None:
        spec = self.opts.bus
        if spec is None:
            self.embedded = embedded_bus()
            spec = self.embedded.spec
        self.spec = spec
        try:
            bus = open_bus(spec, self.cfg.bus, receive_buffer=RUNNER_RCVBUF)
        except (BusUnavailable, ValueError):
            raise
        except Exception as exc:  # noqa: BLE001 - a driver missing in python-can's own way
            raise BusUnavailable(f"cannot open the bus {spec}: {type(exc).__name__}: {exc}") from None
        self.member = bus   # the bus itself, under any wrapper: its counts go into the metrics
        bus = self.opts.wrap_bus(bus) if self.opts.wrap_bus else bus
        self.bus = self.faults.wrap(bus, self._sent) if self.faults is not None else bus

    def _clear_old_results(self) -> None:
        """A reused --out loses an older run's files first: none of them can pass for this run's."""
        if self.out is not None and self.out.is_dir():
            for name in ARTEFACTS:
                (self.out / name).unlink(missing_ok=True)

    def _make_folder(self) -> None:
        if self.out is None:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            self.out = new_run_folder(Path("runs"), f"{stamp}-{self.opts.case}-{self.opts.clock}")
        else:
            self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.yaml").write_text(dump(self.cfg))
        self.buslog = BusLog(self.out / f"bus.{self.opts.log_format}")
        for fn in self.observers:
            self.buslog.observe(fn)
        self.stream = SignalStream(self.out, self.n_ticks, self.tick, self.codec, self.buslog.epoch)
        node_args = list(self.opts.extra_node_args)
        if self.faults is not None:
            node_args += ["--faults", str(self.faults.write(self.out / "faults.yaml"))]
        self.children = Children(self.out, node_args)
        self.prepared = True

    def _nodes(self) -> list[str]:
        o = self.opts
        return [n for n, how in (("plant", o.plant), ("controller", o.controller), ("ecu", o.ecu))
                if how != "external"]

    # --- the bus -----------------------------------------------------------------------------
    def _send(self, command: int) -> None:
        msg = self.control.frame(command)
        try:
            self.bus.send(msg)
        except _WriteFailed:
            raise
        except Exception as exc:  # noqa: BLE001 - any bus's failure ends the run the same way
            raise _BusFailed(self._bus_failed("send", exc)) from None
        if self.faults is None:    # with faults, what went on the bus is logged as it went
            self._sent(msg)

    def _sent(self, msg: can.Message) -> None:
        """A frame the runner put on the bus: into the bus log (Tx) and the cycle times."""
        t = self._log(msg, is_rx=False)
        if self.codec.name_of(msg) == "BENCH_CONTROL":
            self.cycles.add("BENCH_CONTROL", t)

    def _log(self, msg: can.Message, is_rx: bool) -> float:
        try:
            return self.buslog.log(msg, is_rx)
        except OSError as exc:
            raise _WriteFailed(f"cannot write the bus log: {exc.strerror or exc}") from None

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout)
        except Exception as exc:  # noqa: BLE001 - socket closed, adapter unplugged, ...
            raise _BusFailed(self._bus_failed("receive", exc)) from None

    def _bus_failed(self, what: str, exc: BaseException) -> str:
        """The reason a failed bus ends the run with; from then on it is not used again."""
        self.bus_failed = True
        link = link_problem(self.spec, self.cfg.bus)
        return (f"the bus {self.spec} failed on {what}: "
                + (link if link else f"{type(exc).__name__}: {exc}"))

    def _pump(self, timeout: float) -> str | None:
        """Log, check and record the waiting frames; returns a reason to end the run, if any.

        At most ``PUMP_BUDGET`` seconds of frames per call: a runner that falls behind (a loaded
        machine) still gets round to its checks, and a fault still ends the run at once. A frame
        no bench node sent (:mod:`hil.bench.foreign`) is counted and logged, and nothing else: it
        is no bench frame for the checks, the recording or the silence watch. A receive that
        returns nothing while the bus's socket still has datagrams (a bus that passed over
        frames it filtered out) does not end the batch.
        """
        budget_end = time.perf_counter() + PUMP_BUDGET + timeout
        msg = self._recv(timeout)
        while True:
            if msg is None:
                if time.perf_counter() > budget_end or not self._waiting():
                    break
                msg = self._recv(0.0)
                continue
            # An error frame is the bus's own, of no message (its id holds its classes): counted
            # by class by the receiver, never foreign traffic.
            name = None if msg.is_error_frame else self.codec.name_of(msg)
            foreign = self.foreign.frame(msg, name)
            if foreign is None and name is not None:   # cycle times are the sender's: its send time
                self.cycles.add(name, msg.timestamp)
            t = self._log(msg, is_rx=True)
            if foreign is None:
                self.last_heard = t
                if name in HEARTBEAT_NAMES:
                    self.heard[name] = t
                    self.dropped_at[name] = self._dropped()
                reason = self.control.check(msg, name)
                if reason is not None:
                    return reason
                got = self.control.accept(msg, t)
                if got is not None:
                    try:
                        self.stream.add(*got)
                    except OSError as exc:
                        raise _WriteFailed(f"cannot write the signals: {exc.strerror or exc}") from None
            if time.perf_counter() > budget_end:
                break
            msg = self._recv(0.0)
        self.foreign.refused(self.member)
        return None

    def _waiting(self) -> bool:
        """True if the runner's bus has a descriptor and datagrams wait in it."""
        fd = bus_fileno(self.bus)
        return fd is not None and bool(select.select([fd], [], [], 0.0)[0])

    def _dropped(self) -> int:
        """Frames the kernel dropped for the runner so far (0 on a bus that does not count them)."""
        return getattr(self.member, "dropped", None) or 0

    def _drain(self, limit: float) -> str | None:
        """Take the frames still queued (for up to ``limit`` seconds); a reason to end, if any."""
        end = time.monotonic() + limit
        while time.monotonic() < end:
            before = self.buslog.frames
            reason = self._pump(0.0)
            if reason is not None or self.buslog.frames == before:
                return reason
        return None

    def _finished(self) -> bool:
        return self.control.started and self.control.state("plant") == NodeState.STOPPED

    # --- the run -----------------------------------------------------------------------------
    def execute(self) -> BenchMetrics:
        """Run the bench; returns its metrics (``verdict`` decided). Raises :class:`RunError` when
        the bench could not start, and ``BusUnavailable`` when the bus cannot be opened."""
        t_start = time.monotonic()
        try:
            self._clear_old_results()
            self._open_bus()
            self._make_folder()
            self._start_nodes()
            self._send(Command.START)
            self.exit_reason = self._monitor()
        except Interrupted as exc:
            self._ignore_signals()
            done = "" if self.control.started else " during start-up"
            self.exit_reason = (f"terminated by {exc.signame}{done}" if exc.signame == "SIGTERM"
                                else f"interrupted (Ctrl-C){done}")
        except (_BusFailed, _WriteFailed) as exc:
            self.exit_reason = str(exc)
        except RunError as exc:
            self.exit_reason = str(exc)
            raise
        finally:
            self._ignore_signals()
            self._shut_down()
            self.wall = time.monotonic() - t_start
            if self.prepared and not self.control.started:
                self._mark_failed()
        return self._finish()

    def _start_nodes(self) -> None:
        cfg_path = self.out / "config.yaml"
        for name in self._nodes():   # the plant stops after it, every node sizes its records
            self.children.spawn(name, self.spec, cfg_path, self.opts.clock,
                                ["--duration", str(self.duration)])
        pids = self.children.pids()
        (self.out / "nodes.json").write_text(json.dumps(pids))
        if self.faults is not None:
            self.faults.start(self.children, self.buslog)
        log.info("hil run: %s, %s clock, %g s on %s; waiting for the nodes' heartbeats ...",
                 self.opts.case, self.opts.clock, self.duration, self.spec)
        self._wait_ready(self.opts.startup_timeout)

    def _wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        missing = list(HEARTBEATS)
        while time.monotonic() < deadline:
            reason = self._pump(0.05)
            if reason is not None:
                raise RunError(reason)
            missing = [n for n in HEARTBEATS if self.control.state(n) != NodeState.READY]
            if not missing:
                return
            dead = self.children.dead(finished=False)
            if dead is not None:
                raise RunError(f"{dead.name} exited with code {dead.proc.returncode} during "
                               f"start-up:\n{dead.tail()}")
        hints = {"ecu": "is the real ECU powered and on this bus?",
                 "plant": "is the external plant started on this bus?",
                 "controller": "is the external controller started on this bus?"}
        external = [hints[n] for n in missing if n not in self._nodes()]
        raise RunError(f"no READY heartbeat from {', '.join(missing)} within {timeout:.0f} s"
                       + (f" ({' '.join(external)})" if external else ""))

    def _monitor(self) -> str:
        from tqdm import tqdm

        t0 = time.monotonic()
        ctrl_period = self.codec.cycle_time("BENCH_CONTROL")
        next_ctrl = next_check = t0 + ctrl_period
        # A hung run ends: in real time after 5 x its duration + 30 s; in lockstep, whose pace is
        # the machine's (an emulated guest runs it 100 x slower than a host), once the plant ran
        # no tick for two of its longest answer waits + 30 s (a tick waits at most one).
        lockstep = self.opts.clock == "lockstep"
        limit = (2.0 * self.cfg.bench.lockstep_timeout if lockstep else 5.0 * self.duration) + 30.0
        progress = (0, t0)     # ticks run, when they were last seen to grow
        bar = tqdm(total=self.n_ticks, unit="tick", unit_scale=True, leave=False, mininterval=0.5,
                   disable=not self.opts.progress, desc="hil run", dynamic_ncols=True)
        batch = RX_BATCH if self.faults is None else 0.0
        try:
            while True:
                if batch:
                    time.sleep(batch)
                reason = self._pump(0.0 if batch else 0.02)
                if reason is not None:
                    return reason
                if self.faults is not None:
                    self.faults.poll()
                now = time.monotonic()
                if self._finished():
                    reason = self._pump(0.2)   # the last answers still in flight
                    return reason or self._completed()
                dead = self.children.dead(finished=False)
                if dead is not None:
                    # A frame still queued may say why it ended; a node that ended cleanly (the
                    # plant after its last tick) sent its last frames before it did: the runner
                    # reads all of them, however far behind it is (a slow machine), before it
                    # judges the end. The drain stops once a read finds nothing new.
                    reason = self._drain(0.5 if dead.proc.returncode else CLEAN_END_DRAIN)
                    if reason is not None:
                        return reason
                    if self._finished():
                        continue
                    reason = self._fault_reported()   # its last heartbeat said FAULT
                    if reason is not None:
                        return reason
                    tail = dead.tail()
                    log.warning("hil run: node %s died (exit code %s) after %d plant ticks%s",
                                dead.name, dead.proc.returncode, self._ticks_run(),
                                f"\n{tail}" if tail else "")
                    link = link_problem(self.spec, self.cfg.bus)   # a link gone down ends them all
                    if link is not None:
                        return f"the bus {self.spec} failed: {link} (node {dead.name} ended first)"
                    return f"node {dead.name} died (exit code {dead.proc.returncode})"
                reason = self._fault_reported()
                if reason is not None:
                    return reason
                reason = self._silence()
                if reason is not None:
                    return reason
                if lockstep:
                    ran = self._ticks_run()
                    if ran != progress[0]:
                        progress = (ran, now)
                    elif now - progress[1] > limit:
                        return (f"timeout: the plant ran no tick for {limit:.0f} s after tick {ran} "
                                "(lockstep)")
                elif now - t0 > limit:
                    return f"timeout: the plant did not finish within {limit:.0f} s"
                if now >= next_ctrl:   # cyclic, on absolute deadlines; ignored by running nodes
                    self._send(Command.START)
                    try:
                        self.buslog.flush()
                    except OSError as exc:
                        raise _WriteFailed(f"cannot write the bus log: {exc.strerror}") from None
                    next_ctrl += ctrl_period * (1 + int((now - next_ctrl) / ctrl_period))
                if now >= next_check:
                    next_check = now + 0.5
                    if not self.out.is_dir():
                        self._recreate_folder()
                        return "the run folder was deleted during the run"
                    self._progress(bar)
        finally:
            bar.close()

    def _fault_reported(self) -> str | None:
        """The nodes whose heartbeat says FAULT, if any; why, from their reports at the end."""
        faults = [n for n in HEARTBEATS if self.control.state(n) == NodeState.FAULT]
        return f"{FAULT_REPORTED} {', '.join(faults)}" if faults else None

    def _silence(self) -> str | None:
        """A reason to end the run: a node silent too long (:meth:`_silent_node`), judged only
        after what is still queued was read (a heartbeat in the socket is no silence), or what
        reading it found."""
        if self._silent_node() is None:
            return None
        return self._drain(0.5) or self._silent_node()

    def _silent_node(self) -> str | None:
        """A node whose heartbeat stopped while the bus still carried other frames.

        Silence is measured on the runner's clock between bench frames it read, in their order: a
        runner that falls behind reads the silent node's last heartbeat as late as the frames
        after it, so its own lag is never taken for a node's silence (and the caller reads what
        is still queued before it believes one). Foreign frames do not count as the bus carrying
        on. A runner whose socket overflowed since the node's last heartbeat names its own loss,
        not the node."""
        for node, hb in HEARTBEATS.items():
            cycle = self.codec.cycle_time(hb)
            seen = self.heard.get(hb)
            if node in self.silence_excused or seen is None or not cycle:
                continue
            if self.last_heard - seen > HEARTBEAT_SILENCE_CYCLES * cycle:
                lost = self._dropped() - self.dropped_at.get(hb, 0)
                if lost > 0:     # the kernel dropped frames for the runner since: maybe that one
                    return (f"the runner lost {lost} frames in its socket (it did not read them in "
                            f"time), among them maybe {node}'s heartbeats: it heard none for "
                            f"{self.last_heard - seen:.1f} s")
                return (f"no heartbeat from {node} for {self.last_heard - seen:.1f} s (its cycle is "
                        f"{cycle * 1e3:g} ms): it hangs, is stopped or lost the bus")
        return None

    def _progress(self, bar) -> None:
        hb = self.control.heartbeat.get("HEARTBEAT_PLANT", {})
        stats = self.control.receiver.stats()
        bar.update(self._ticks_run() - bar.n)
        bar.set_postfix(late=int(hb.get("LATE_TICKS", 0)), lost=stats["lost"],
                        e2e=stats["e2e_errors"], refresh=False)

    def _heartbeat_timing(self) -> dict:
        """Late ticks of a plant whose report stays on its own machine (``--plant external``):
        its last heartbeat's LATE_TICKS (saturating at the signal's maximum) over the ticks run."""
        hb = self.control.heartbeat.get("HEARTBEAT_PLANT")
        ticks = self._ticks_run()
        if hb is None or not ticks:
            return {}
        return {"late_ticks": int(hb["LATE_TICKS"]), "late_fraction": int(hb["LATE_TICKS"]) / ticks}

    def _ticks_run(self) -> int:
        return self.stream.last_plant_tick + 1 if self.stream is not None else 0

    def _completed(self) -> str:
        ran = self._ticks_run()
        if ran < self.n_ticks:
            return f"stopped early: the plant ran {ran} of {self.n_ticks} ticks"
        return COMPLETED

    def _recreate_folder(self) -> None:
        """The run folder vanished: make it again and copy back what is still open."""
        self.folder_lost = True
        self.out.mkdir(parents=True, exist_ok=True)
        for path, fh in ((self.buslog.record, self.buslog.file),
                         (self.stream.rows_path, self.stream.rows_file)):
            fh.flush()
            with open(f"/proc/self/fd/{fh.fileno()}", "rb") as src, open(path, "wb") as dst:
                shutil.copyfileobj(src, dst)
        (self.out / "config.yaml").write_text(dump(self.cfg))

    @staticmethod
    def _ignore_signals() -> None:
        """From here on the runner cleans up: a second Ctrl-C / SIGTERM must not cut that short."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)

    def _shut_down(self) -> None:
        """Stop the nodes, close the bus and the files; every step runs whatever the others did."""
        steps: list[tuple[str, Callable[[], None]]] = []
        if self.control.started and self.bus is not None and not self.bus_failed:
            steps.append(("stop command", lambda: self._send(Command.STOP)))
        if self.faults is not None:
            steps.append(("paused nodes", self.faults.release))
        if self.children is not None:
            steps.append(("nodes", self.children.stop))
        if self.buslog is not None:
            steps.append(("bus log", self.buslog.close))
        if self.bus is not None:
            steps.append(("bus", self._close_bus))
        if self.embedded is not None:
            steps.append(("embedded bus", self.embedded.stop))
        for what, step in steps:
            log.debug("hil run: closing the %s (%.2f s)", what, time.monotonic())
            try:
                step()
            except Exception as exc:  # noqa: BLE001 - the next step, and the metrics, still come
                log.warning("hil run: while closing the %s: %s: %s", what, type(exc).__name__, exc)

    def _close_bus(self) -> None:
        try:
            self.bus.shutdown()
        except Exception as exc:  # noqa: BLE001 - a failed bus; the results still come
            if not self.bus_failed:   # the first failure is the one the run ends with
                self.shutdown_failure = self._bus_failed("shutdown", exc)
        finally:
            # A bus whose own shutdown failed is still done with: mark it so
            # through python-can's base class, or its __del__ tries again and prints a traceback.
            if isinstance(self.bus, can.BusABC):
                can.BusABC.shutdown(self.bus)

    def _mark_failed(self) -> None:
        """A run that never started still says so in its folder."""
        try:
            (self.out / "metrics.json").write_text(json.dumps(
                {"verdict": {"verdict": "FAIL", "reason": self.exit_reason, "checks": []},
                 "exit_reason": self.exit_reason, "out": str(self.out)}))
        except OSError:
            pass

    # --- the result --------------------------------------------------------------------------
    def _finish(self) -> BenchMetrics:
        if not self.prepared:   # ended before the run folder existed
            raise RunError(self.exit_reason)
        notes = []
        try:
            self.stream.close()
        except OSError as exc:
            notes.append(f"signals not fully written: {exc.strerror or exc}")
        log.debug("hil run: post-processing (%.2f s)", time.monotonic())
        reports = self.children.reports()
        rec = self.stream.metrics()
        stats = self.control.receiver.stats()
        plant = reports.get("plant") or {}
        timing = plant.get("timing") or self._heartbeat_timing()
        node_rx = [r["rx"] for r in reports.values() if r]
        faults = [] if self.faults is None else self.faults.finish(reports, self.out, self.duration)
        completed = self.exit_reason == COMPLETED
        small = self.buslog.frames <= FAILED_RUN_POSTPROCESS_FRAMES
        if self.opts.mf4 and (completed or small):
            try:
                write_bus_mf4(self.buslog.path, self.out / "bus.mf4", self.buslog.first or 0.0,
                              self.buslog.epoch)
            except (OSError, ValueError) as exc:
                notes.append(f"no bus.mf4: {exc}")
        # A bus that failed as it was closed (the runner's or a node's) fails a completed run.
        notes += [f"node {n}: {r['bus_failure']}" for n, r in reports.items() if r and r.get("bus_failure")]
        if self.shutdown_failure:
            notes.append(self.shutdown_failure)
        if self.exit_reason.startswith(FAULT_REPORTED):   # each node's own line, where it gave one
            said = [f"{n}: {r['fault']}" for n, r in reports.items() if r and r.get("fault")]
            if said:
                self.exit_reason = f"{FAULT_REPORTED} {'; '.join(said)}"
        reason = self.exit_reason if not notes or not completed else f"{COMPLETED}, but {notes[0]}"
        for note in notes:
            if note not in reason:    # the reason is printed as the run's one line
                log.warning("hil run: %s", note)
        m = BenchMetrics(
            case=self.opts.case, clock=self.opts.clock, bus=self.spec, ecu=self.opts.ecu,
            plant=self.opts.plant, controller=self.opts.controller,
            duration_s=self.duration, wall_s=self.wall, exit_reason=reason,
            ticks_expected=self.n_ticks, simulated_s=self._ticks_run() * self.tick,
            rms_body_m=rec["rms_body_m"], rms_wheel_m=rec["rms_wheel_m"],
            valve_active_s=rec["valve_active_s"],
            ticks=plant.get("ticks", self._ticks_run()), ticks_recorded=rec["ticks_recorded"],
            late_ticks=timing.get("late_ticks"), late_fraction=timing.get("late_fraction"),
            tick_stalls={k: timing.get(k) for k in ("stalls", "stall_ms_total", "stall_ms_max",
                                                    "late_after_stall", "late_other")},
            tick_lateness_us=timing.get("lateness_us"),
            tick_processing_us=timing.get("processing_us"),
            stale_status=plant.get("stale_status"), answer_timeouts=plant.get("answer_timeouts"),
            frames_lost=stats["lost"] + sum(r["lost"] for r in node_rx),
            e2e_errors=stats["e2e_errors"] + sum(r["e2e_errors"] for r in node_rx),
            error_frames=stats["error_frames"],
            frames_logged=self.buslog.frames,
            loop_latency_us=plant.get("loop_latency_us"),
            loop_latency_ticks=plant.get("loop_latency_ticks"),
            loop_latency_from_tick_us=plant.get("loop_latency_from_tick_us"),
            cycle_times=self.cycles.stats(), cycle_rule=RULE, node_options=list(self.opts.extra_node_args),
            nodes=reports, out=str(self.out), faults=faults, foreign=self.foreign.summary(),
            bus_counts={"runner": bus_counts(self.member),
                        **{n: r.get("bus", {}) for n, r in reports.items() if r}})
        return m

