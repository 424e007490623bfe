"""The test bench on a real bus: the bench-side nodes in this process, the ECU elsewhere.

The runner, the plant and the stimulus run each under its own :class:`~hil.runtime.node.Runtime`
on a port of its own on the bus (``--bus``, or the embedded bus), as the nodes of ``hil run`` run
each in a process, all of them stepped in the calling thread by one
:class:`~hil.runtime.driver.RuntimeGroup` on the wall clock of the run
(:class:`~hil.runtime.clock.RealTimeClock` for ``realtime``,
:class:`~hil.runtime.clock.LockstepClock` for ``lockstep``): the loop, the pause / resume / kill
of node faults and the frame log's tap are those of the virtual bench, and between deadlines the
group sleeps in one ``select()`` on every port's socket. The plant is the gated node of that
scheduler — in lockstep it ticks as soon as the ECU_STATUS answering the previous tick is in
(bounded by ``bench.lockstep_timeout``), in real time at its deadline, waiting at most
``bench.realtime_wait`` for that answer. The ECU is a separate process — `hil ecu` started here
for ``--ecu emulated``, or whatever answers on the bus for ``--ecu external``.

Bench time is the plant's: every port's faults run on the TICK of the newest PLANT_STATE it saw
(:class:`~hil.bench.faults.PlantTime`, as in ``hil run``). That time moves only when a
PLANT_STATE is sent or received, so a delayed or babbled frame falls due only at a frame — which
wakes the group and steps the port — and the group needs no timer for the faults. The frame log
is a tap of the group on one more port; in lockstep a frame is stamped with that plant time (the
answers of tick k at k * tick, whatever the machine's speed), in real time with the time it came
with, since bench time 0.
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, NamedTuple

import can
import numpy as np

from hil.bench.faults import FaultEvent, FaultyBus, NodeFaults, NodeHandle, PlantTime, ProcessHandle
from hil.bench.observers import FrameLog
from hil.config_types import BusConfig, Config
from hil.contract.codec import Codec, Receiver
from hil.contract.enums import NodeState
from hil.runtime import realtime
from hil.runtime.clock import RealTimeClock, wall_clock
from hil.runtime.driver import RuntimeGroup, RuntimeHandle, RunTimeout
from hil.runtime.node import Node, Runtime
from hil.runtime.process import terminate
from hil.testing.errors import BenchError
from hil.testing.machine import WATCH_PER_TICK, MachineWatch, RunMachine
from hil.transport import drain

if TYPE_CHECKING:
    from hil.bench.faults import Fault


@dataclass
class PaceStats:
    answer_timeouts: int = 0
    late_ticks: int = 0
    ticks: int = 0
    #: the plant's ticks it never had an ECU_STATUS for (a frame its receiver refused, e.g. with
    #: a wrong E2E DataID, is none): each one made it wait
    unanswered: int = 0
    #: the longest interval between two of the plant's ticks (its PLANT_STATE sends, before any
    #: fault) [s]: the bench's silence, as the ECU's plant watchdog sees it
    silent_s: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


class BusRun(NamedTuple):
    """How well the plant kept its pace, and the machine beside the run (real time with the
    emulated ECU: :class:`~hil.testing.machine.MachineWatch`; None otherwise)."""

    pace: PaceStats
    machine: RunMachine | None


def spawn_ecu(spec: str, clock: str, defect: str | None, log_path: str, rt: bool = False,
              ) -> subprocess.Popen:
    """`hil ecu` on ``spec`` in a session of its own, ending with this process (``--parent``);
    ``rt``: with ``--rt`` (SCHED_FIFO above the bench's threads, as `hil run --rt` gives it) on a
    CPU of its own (:func:`hil.runtime.realtime.rt_cpus`)."""
    cpus = realtime.rt_cpus() if rt else None
    cmd = [sys.executable, "-m", "hil", "ecu", "--bus", spec, "--clock", clock,
           "--parent", str(os.getpid())] + (["--defect", defect] if defect else []) + (
           ["--rt"] if rt else []) + (["--cpu", str(cpus[0])] if cpus else [])
    with open(log_path, "w") as fh:
        return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)


def wait_ecu_ready(uplink: can.BusABC, receiver: Receiver, timeout: float,
                   proc: subprocess.Popen | None) -> None:
    """Until the ECU's heartbeat says READY (or RUNNING: an external ECU left running);
    ``RuntimeError`` with the reason otherwise."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = uplink.recv(0.05)
        if msg is not None and receiver.update(msg, 0.0) == "HEARTBEAT_ECU":
            if receiver.values("HEARTBEAT_ECU")["STATE"] in (NodeState.READY, NodeState.RUNNING):
                return
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"hil ecu exited with code {proc.returncode} before its READY heartbeat")
    raise RuntimeError(f"no READY heartbeat from the ECU within {timeout:g} s "
                       "(is it powered and on this bus?)")


class BenchClock:
    """A wall clock (``--clock``'s) read as bench time, which starts at -``lead`` when
    :meth:`start` is called (before that, it reads -inf: the run has not begun)."""

    def __init__(self, wall: RealTimeClock, lead: float) -> None:
        self.wall, self.lead = wall, lead
        self.lockstep = wall.lockstep
        self.origin = self.epoch = math.inf

    def start(self) -> None:
        """Bench time -``lead`` is now."""
        self.origin = self.wall.now() + self.lead
        #: bench time 0 on the epoch scale of the frames' send timestamps
        self.epoch = time.time() + self.lead

    def now(self) -> float:
        return self.wall.now() - self.origin

    def spend(self, seconds: float, since: float) -> None:
        self.wall.spend(seconds, since + self.origin)

    def timestamp(self) -> float:
        return self.wall.timestamp()


class LogPort:
    """The bench's frame log, a tap of the bench's group on a port of its own: every frame of
    the run, from the runner's first START to the end of the plant's last tick, stamped with the
    bench time of the plant (PLANT_STATE TICK k is at k * tick): in lockstep the plant's time
    when it came, in real time the time it came with, counted from the plant's schedule — the
    earliest of the PLANT_STATE k stamps less k ticks (a tick runs at its deadline or later,
    never before). :meth:`flush` gives them to the log once the run is over.

    In real time the log ends where the plant would stop waiting for the answer to its last
    tick — ``wait`` (``bench.realtime_wait``) after the time its next tick could run: ``end``,
    or the last tick's PLANT_STATE when that came later — as it waits for every other tick's:
    an answer the plant would have taken is not unanswered (ECU-T01, ECU-B01) for coming after
    ``end`` (the last tick ran late, or the answer did: ECU-T02 judges that).

    An ECU_STATUS on the bus before the run's first PLANT_STATE answers none of its ticks: it is
    the session's previous run's. The ECU runs on between runs, SAFE (plant_timeout) in real
    time, its timer answering on that run's last TICK until a frame of the next run reaches it
    (one may be in flight at START); a run as long read such a frame as a second answer to its
    own last tick, at the open valve's GAP (a `hil test --rt` re-run: ECU-T01, ECU-M02)."""

    def __init__(self, codec: Codec, clock: BenchClock, tick: float, end: float,
                 wait: float) -> None:
        self.codec, self.clock, self.tick, self.end, self.wait = codec, clock, tick, end, wait
        self.plant_time = PlantTime(codec, tick)
        self._state_id = codec.message("PLANT_STATE").frame_id
        self._status_id = codec.message("ECU_STATUS").frame_id
        self._asked = False              # the run's first PLANT_STATE is in
        self._kept: list[tuple[can.Message, float, float]] = []    # (frame, its stamp, plant time)
        self._origin = math.inf          # real time: the earliest PLANT_STATE stamp less its ticks
        self._last_tick = round(end / tick) - 1
        self._last = -math.inf           # real time: the stamp of the last tick's PLANT_STATE

    def __call__(self, msg: can.Message, sent: float) -> None:
        """One frame from the tap, with the timestamp it came with (epoch seconds)."""
        if self.clock.now() < -0.5 * self.tick:
            return                      # powering up: the log starts with the run
        if msg.arbitration_id == self._state_id:
            self._asked = True
        elif msg.arbitration_id == self._status_id and not self._asked:
            return                      # the previous run's (see the class doc)
        if self.clock.lockstep:
            self.plant_time.see(msg)
        elif msg.arbitration_id == self._state_id:
            decoded = self.codec.decode(msg)
            if decoded is not None:
                k = int(decoded[1]["TICK"])
                self._origin = min(self._origin, sent - k * self.tick)
                if k == self._last_tick:
                    self._last = sent
        self._kept.append((msg, sent, self.plant_time.now()))

    @property
    def origin(self) -> float:
        """Bench time 0 on the epoch scale of the frames' timestamps."""
        return self._origin if math.isfinite(self._origin) else self.clock.epoch

    def flush(self, log: FrameLog) -> None:
        origin = self.origin
        end = self.end if self.clock.lockstep else max(self.end, self._last - origin) + self.wait
        for msg, sent, plant_t in self._kept:
            t = plant_t if self.clock.lockstep else sent - origin
            if -0.5 * self.tick <= t <= end:
                msg.timestamp = t
                log(msg, sent)


class BusSide(NamedTuple):
    """What a run on a bus takes of its test bench (:class:`hil.testing.bench.Bench`)."""

    cfg: Config
    codec: Codec
    clock: str                       # lockstep | realtime
    rt: bool                         # the bench's thread SCHED_FIFO (hil.runtime.realtime)
    power_up_ticks: int              # the nodes start this many ticks before bench time 0
    link: Link                       # the session's bus to the ECU
    faults: dict[str, list[Fault]]   # each node's (by its key) transmitter faults

    @property
    def tick(self) -> float:
        return self.cfg.bench.tick


def run_on_bus(bench: BusSide, nodes: dict[str, Node], node_faults: list[Fault], log: FrameLog,
               events: list[FaultEvent]) -> BusRun:
    """One run of a test bench against the ECU on its bus (see the module doc); fills ``log``
    and ``events``, returns how well the plant kept its pace and what the machine did
    meanwhile."""
    from hil.transport.connect import open_bus

    if any(f.kind == "node_pause" and f.param("node") == "plant" for f in node_faults):
        raise BenchError("node_pause: not the plant on a bus: it is the bench's clock there (paused, "
                         "no bench time passes to resume it); kill it, or pause the controller or ECU")
    lk = bench.link
    if lk.proc is not None and lk.proc.poll() is not None:
        raise BenchError(f"the ECU stopped answering: its process (hil ecu) has exited, code "
                         f"{lk.proc.returncode}")
    if lk.failed is not None:
        raise BenchError(f"{lk.failed} (in an earlier run of this session: not run again)")
    drain(lk.uplink)     # what the bus carried between runs
    if not lk.ready:
        try:
            wait_ecu_ready(lk.uplink, Receiver(bench.codec, ["HEARTBEAT_ECU"]),
                           bench.cfg.bench.startup_timeout, lk.proc)
        except RuntimeError as exc:
            lk.failed = str(exc)
            raise BenchError(lk.failed) from None
        lk.ready = True
    cfg, tick, codec = bench.cfg, bench.tick, bench.codec
    wait = cfg.bench.lockstep_timeout if bench.clock == "lockstep" else cfg.bench.realtime_wait
    expired_max = cfg.bench.lockstep_expired_max if bench.clock == "lockstep" else None
    clock = BenchClock(wall_clock(bench.clock), bench.power_up_ticks * tick)
    plant_state = codec.message("PLANT_STATE").frame_id
    runtimes: dict[str, Runtime] = {}
    times: dict[str, PlantTime] = {}     # each port's bench time
    opened: list[can.BusABC] = []
    try:
        for key, node in nodes.items():
            ids = {codec.message(n).frame_id for n in node.rx} | {plant_state}
            raw = open_bus(lk.spec, cfg.bus, receive_ids=sorted(ids))
            mine = bench.faults[key]
            times[key] = PlantTime(codec, tick)
            port = FaultyBus(raw, codec, mine, times[key].now, events.append, watch=times[key].see)
            opened.append(port)
            # The runner's BENCH_CONTROL counter runs on across the session's runs: a START
            # repeating the previous run's last counter would not be new to the ECU (ECU-E06).
            own = lk.runner_codec if key == "runner" else Codec(codec.db)
            runtimes[key] = Runtime(node, port, own, clock, answer_wait=wait,
                                    tick_gated=key == "plant", expired_max=expired_max)
        # The stimulus before the plant in every round: GAP_CMD k leaves before PLANT_STATE k + 1
        # even when the plant need not wait for it (a fault withholds it) and ECU_STATUS k is in.
        group = RuntimeGroup(clock, [rt for k, rt in runtimes.items() if k != "plant"]
                             + [runtimes["plant"]])
        handles: dict[str, NodeHandle] = {k: RuntimeHandle(group, rt) for k, rt in runtimes.items()
                                          if k != "runner"}
        if lk.proc is not None:
            handles["ecu"] = ProcessHandle(lk.proc)
        # Node faults at the plant's ticks, just before each one runs: tick k finds the nodes as
        # the timeline has them at k * tick — a node paused at k never sees PLANT_STATE k, one
        # resumed at k answers it — whichever round of the group the ECU's answer came in.
        plant = nodes["plant"]
        faults = NodeFaults(node_faults, handles, lambda: plant.tick * tick, events.append)
        runtimes["plant"].before_tick = lambda now: faults.poll()
        monitor = open_bus(lk.spec, cfg.bus)
        opened.append(monitor)
        port = LogPort(codec, clock, tick, end=plant.n_ticks * tick, wait=wait)
        group.tap(monitor, port)
        limit = 1.0 + plant.n_ticks * (tick + wait)
        with realtime.fifo("plant", bench.rt, warn=_warn_rt), frozen_heap():
            _watched(lk.watch)      # what it saw before the run is no business of the run
            # Nor what the ECU sent while the ports opened: its 1 kHz answers in SAFE between
            # runs, some 10-50 frames, read all at once at the start made the first ticks late.
            for bus in opened:
                drain(bus)
            clock.start()
            # Lockstep: an expired wait (bench.lockstep_timeout) is never the machine's; after
            # bench.lockstep_expired_max of them the plant gives up (its fault names the ticks
            # left unanswered) and the run ends there: what it recorded is judged (ECU-T01 names
            # the silence) instead of waiting out every remaining tick, and every later run of
            # the session fails at once with that reason.
            try:
                group.run(until=runtimes["plant"].done, max_time=limit)
                gave_up = plant.fault is not None
                if gave_up:
                    lk.failed = f"the ECU stopped answering: {plant.fault}"
                faults.poll()         # the edges due at the end of the last tick
                # the last answers, for the log (none to wait for from an ECU that stopped)
                end = clock.now() + (0.0 if gave_up else wait) + 2 * tick
                group.run(until=lambda: clock.now() >= end, max_time=end + 1.0)
            except RunTimeout:
                raise BenchError(f"the plant did not finish its {plant.n_ticks} ticks within "
                                 f"{limit:g} s") from None
            finally:
                group.stop()
        machine = _watched(lk.watch, port.origin)
        port.flush(log)
    finally:
        for bus in opened:
            bus.shutdown()
    rt = runtimes["plant"]
    unanswered = int(np.count_nonzero(np.isnan(plant.status_times[:plant.tick])))
    sends = plant.send_times[:plant.tick]
    silent = float(np.diff(sends).max()) if sends.size > 1 else 0.0
    return BusRun(PaceStats(answer_timeouts=rt.answer_timeouts, late_ticks=plant.late_ticks,
                            ticks=plant.tick, unanswered=unanswered, silent_s=silent), machine)


def _warn_rt(text: str) -> None:
    print(f"hil bench: {text}", file=sys.stderr)


def _watched(watch: MachineWatch | None, epoch: float = 0.0) -> RunMachine | None:
    """The watch's report since the last one (:meth:`MachineWatch.report`); ``BenchError`` if the
    watch is gone."""
    try:
        return None if watch is None else watch.report(epoch)
    except RuntimeError as exc:
        raise BenchError(str(exc)) from None


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """No garbage collection during a run: the objects that exist before it are left out of the
    collector's walks (``gc.freeze``) — after the figures of earlier tests (matplotlib's objects),
    a full collection in a run stopped the bench for long enough that 68-77 % of a real-time
    run's ticks were late (ECU-C04, in every full `hil test --rt` at load 0.5) — and the collector
    is off until the run ends (its young collections took 70-80 µs, its middle ones 0.65-1.1 ms,
    about three per 0.35 s run: measured in a full `hil test --rt`); what the run leaves is
    collected after it."""
    gc.collect()
    gc.freeze()
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()
        gc.unfreeze()


class Link:
    """The bus to the ECU, kept for every run of a session: a fresh embedded bus (without ``spec``),
    the uplink and, for the emulated ECU, its `hil ecu` process — started once, since an ECU
    process takes seconds to start; the ECU keeps running between runs (each run's START finds
    it RUNNING) and gets BENCH_CONTROL stop only from :meth:`close`. In real time the emulated
    ECU has a :class:`~hil.testing.machine.MachineWatch` beside it (``watch``) for the session."""

    def __init__(self, spec: str | None, cfg_bus: BusConfig, ecu: str, clock: str, defect: str | None,
                 scenario: int, tick: float, rt: bool = False) -> None:
        from hil.transport.connect import embedded_bus, open_bus

        self.embedded = embedded_bus() if spec is None else None
        self.spec = spec or self.embedded.spec
        try:
            self.uplink = open_bus(self.spec, cfg_bus)
        except BaseException:
            if self.embedded is not None:
                self.embedded.stop()
            raise
        self.proc = None
        self.watch: MachineWatch | None = None
        if ecu == "emulated":
            self.log = tempfile.NamedTemporaryFile(prefix="hil-ecu-", suffix=".log", delete=False).name
            self.proc = spawn_ecu(self.spec, "realtime" if clock == "realtime" else "lockstep",
                                  defect, self.log, rt)
            if clock == "realtime":
                self.watch = MachineWatch(tick / WATCH_PER_TICK, rt, self.proc.pid)
        self.ready = False
        self.scenario = scenario     # BENCH_CONTROL.SCENARIO of the session's stop
        from hil.contract.codec import Codec, load_database

        self.runner_codec = Codec(load_database())   # BENCH_CONTROL's counter, for every run
        #: Why a run of this session found no ECU (no READY heartbeat) or, in lockstep, ended
        #: on answers it did not give: every later run fails at once with it (a finding, not a
        #: reason to wait again).
        self.failed: str | None = None


    def close(self) -> None:
        """BENCH_CONTROL stop for the ECU, then end what this link started."""
        from hil.contract.enums import Clock, Command

        self.uplink.send(self.runner_codec.encode(
            "BENCH_CONTROL", {"COMMAND": Command.STOP, "SCENARIO": self.scenario,
                              "CLOCK": Clock.LOCKSTEP}))
        if self.proc is not None:
            try:
                self.proc.wait(3.0)
            except subprocess.TimeoutExpired:
                terminate(self.proc, 2.0)
        if self.watch is not None:
            self.watch.close()
        self.uplink.shutdown()
        if self.embedded is not None:
            self.embedded.stop()


_LINKS: dict[tuple, Link] = {}


def link(key: tuple, make: Callable[[], Link]) -> Link:
    """The session's link for ``key`` (bus, ecu, clock, defect), made on first use."""
    if key not in _LINKS:
        _LINKS[key] = make()
        atexit.register(close_all)
    return _LINKS[key]


def close_all() -> None:
    """Stop every ECU of this session and close its bus (pytest's session end, exit)."""
    while _LINKS:
        _, lk = _LINKS.popitem()
        lk.close()
