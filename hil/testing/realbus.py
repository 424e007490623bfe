"""The test bench on a real bus: the bench-side nodes in this process, the ECU elsewhere.

The runner, the plant and the stimulus run each under its own :class:`~hil.runtime.node.Runtime`
on the wall clock of the run (:class:`~hil.runtime.clock.RealTimeClock` for ``realtime``,
:class:`~hil.runtime.clock.LockstepClock` for ``lockstep``), each in a thread of its own and on
a port of its own on the bus (``--bus``, or the embedded bus), as the nodes of ``hil run`` run
each in a process: :meth:`Runtime.run` is the only loop, and the plant is the gated node of that
scheduler — in lockstep it ticks as soon as the ECU_STATUS answering the previous tick is in
(bounded by ``bench.lockstep_timeout``), in real time at its deadline, waiting at most
``bench.realtime_wait`` for that answer. The ECU is a separate process — `hil ecu` started here
for ``--ecu emulated``, or whatever answers on the bus for ``--ecu external``.

Bench time is the plant's: every port's faults run on the TICK of the newest PLANT_STATE it saw
(:class:`~hil.bench.faults.PlantTime`, as in ``hil run``). The frame log is one more port, read
by python-can's :class:`can.Notifier`; in lockstep a frame is stamped with that plant time (the
answers of tick k at k * tick, whatever the machine's speed), in real time with the time its
sender stamped on it, since bench time 0.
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
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import can

from hil.bench.faults import FaultEvent, FaultyBus, NodeFaults, NodeHandle, PlantTime, ProcessHandle
from hil.bench.observers import FrameLog
from hil.config_types import BusConfig
from hil.contract.codec import Codec, Receiver
from hil.contract.enums import NodeState
from hil.runtime.clock import RealTimeClock, wall_clock
from hil.runtime.node import Node, Runtime
from hil.runtime.process import terminate

if TYPE_CHECKING:
    from hil.bench.faults import Fault
    from hil.testing.bench import Bench


#: `hil ecu --rt`'s default ``--rt-priority``: the bench's threads get the plant's priority above
#: it, the ECU process its own (higher) one.
RT_BASE_PRIORITY = 10


#: The GIL switch interval during a run [s]: the threads that read and send frames release the
#: GIL at every socket call and take it straight back, so a waiter (the plant at its deadline)
#: gets it only once it asks the holder to drop it — after 5 ms by default, five ticks. Measured
#: (6 runs each, load 9): the plant's worst lateness 0.3-2.1 ms at 5 ms, 0.15-0.6 ms at 100 µs.
SWITCH_INTERVAL = 100e-6


@dataclass
class PaceStats:
    answer_timeouts: int = 0
    late_ticks: int = 0
    ticks: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def rt_cpus() -> tuple[int, int] | None:
    """With ``--rt`` on a machine of two CPUs or more: the ECU's CPU and the bench's (the first
    and the last this process may use), so that neither preempts the other; None on one CPU."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return (cpus[0], cpus[-1]) if len(cpus) >= 2 else None


def spawn_ecu(spec: str, clock: str, defect: str | None, log_path: str, rt: bool = False,
              ) -> subprocess.Popen:
    """`hil ecu` on ``spec`` in a session of its own, ending with this process (``--parent``);
    ``rt``: with ``--rt`` (SCHED_FIFO above the bench's threads, as `hil run --rt` gives it) on a
    CPU of its own (:func:`rt_cpus`)."""
    cpus = rt_cpus() if rt else None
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


class NodePort(can.BusABC):
    """A bench node's port, which the runner's node faults pause (its thread blocks at the next
    read or send, as a stopped process would; what reached it meanwhile is lost) and kill (it
    sends nothing more)."""

    def __init__(self, bus: can.BusABC, **kwargs: Any) -> None:
        self.bus = bus
        self.runtime: Runtime | None = None
        self._running = threading.Event()
        self._running.set()
        self.killed = False
        super().__init__(channel=getattr(bus, "channel_info", "port"), **kwargs)

    def _hold(self) -> None:
        self._running.wait()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._hold()
        if not self.killed:
            self.bus.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._hold()
        return self.bus.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()

    def pause(self) -> None:
        self._running.clear()

    def resume(self) -> None:
        """Run again; what reached the port while paused is dropped first (the node, held in
        :meth:`_hold`, reads nothing meanwhile)."""
        while self.bus.recv(0.0) is not None:
            pass
        self._running.set()

    def kill(self) -> None:
        self.killed = True
        if self.runtime is not None:
            self.runtime.stop()
        self._running.set()


class LogPort(can.Listener):
    """The bench's frame log on a port of its own: every frame of the run, from the runner's
    first START to the end of the plant's last tick, stamped with the bench time of the plant
    (PLANT_STATE TICK k is at k * tick): in lockstep the plant's time when it came, in real time
    the time its sender stamped on it, counted from the plant's schedule — the earliest of the
    PLANT_STATE k stamps less k ticks (a tick runs at its deadline or later, never before).
    :meth:`flush` gives them to the log once the run is over."""

    def __init__(self, codec: Codec, clock: BenchClock, tick: float, end: float) -> None:
        self.codec, self.clock, self.tick, self.end = codec, clock, tick, end
        self.plant_time = PlantTime(codec, tick)
        self._state_id = codec.message("PLANT_STATE").frame_id
        self._kept: list[tuple[can.Message, float]] = []    # (frame, plant time when it came)
        self._origin = math.inf          # real time: the earliest PLANT_STATE stamp less its ticks

    def on_message_received(self, msg: can.Message) -> None:
        if self.clock.now() < -0.5 * self.tick:
            return                      # powering up: the log starts with the run
        if self.clock.lockstep:
            self.plant_time.see(msg)
        elif msg.arbitration_id == self._state_id:
            decoded = self.codec.decode(msg)
            if decoded is not None:
                self._origin = min(self._origin, msg.timestamp - int(decoded[1]["TICK"]) * self.tick)
        self._kept.append((msg, self.plant_time.now()))

    def flush(self, log: FrameLog) -> None:
        origin = self._origin if math.isfinite(self._origin) else self.clock.epoch
        for msg, plant_t in self._kept:
            sent = msg.timestamp
            t = plant_t if self.clock.lockstep else sent - origin
            if -0.5 * self.tick <= t <= self.end:
                msg.timestamp = t
                log(msg, sent)


def run_on_bus(bench: Bench, nodes: dict[str, Node], node_faults: list[Fault], log: FrameLog,
               events: list[FaultEvent]) -> PaceStats:
    """One run of ``bench`` against the ECU on its bus (see the module doc); fills ``log`` and
    ``events``, returns how well the plant kept its pace."""
    from hil.testing.bench import POWER_UP_TICKS, BenchError
    from hil.transport.connect import open_bus

    lk = bench._link()
    lk.drain()
    if not lk.ready:
        try:
            wait_ecu_ready(lk.uplink, Receiver(bench.codec, ["HEARTBEAT_ECU"]), 60.0, lk.proc)
        except RuntimeError as exc:
            raise BenchError(str(exc)) from None
        lk.ready = True
    cfg, tick, codec = bench.cfg, bench.tick, bench.codec
    wait = cfg.bench.lockstep_timeout if bench.clock == "lockstep" else cfg.bench.realtime_wait
    clock = BenchClock(wall_clock(bench.clock), POWER_UP_TICKS * tick)
    plant_state = codec.message("PLANT_STATE").frame_id
    ports: dict[str, NodePort] = {}
    runtimes: dict[str, Runtime] = {}
    times: dict[str, PlantTime] = {}     # each port's bench time
    opened: list[can.BusABC] = []
    try:
        for key, node in nodes.items():
            ids = {codec.message(n).frame_id for n in node.rx} | {plant_state}
            raw = open_bus(lk.spec, cfg.bus, receive_ids=sorted(ids))
            mine = [f for f in bench.faults if bench._owner(f) == node.name]
            times[key] = PlantTime(codec, tick)
            ports[key] = port = NodePort(FaultyBus(raw, codec, mine, times[key].now, events.append,
                                                   watch=times[key].see))
            opened.append(port)
            port.runtime = runtimes[key] = Runtime(node, port, Codec(codec.db), clock,
                                                   answer_wait=wait, tick_gated=key == "plant")
        handles: dict[str, NodeHandle] = {k: p for k, p in ports.items() if k != "runner"}
        if lk.proc is not None:
            handles["ecu"] = ProcessHandle(lk.proc)
        runner = nodes["runner"]
        runner.node_faults = NodeFaults(node_faults, handles, times["runner"].now, events.append)
        monitor = open_bus(lk.spec, cfg.bus)
        opened.append(monitor)
        plant = nodes["plant"]
        port = LogPort(codec, clock, tick, end=plant.n_ticks * tick)
        with fifo(bench.rt):     # the threads started here inherit the policy
            _run_threads(runtimes, clock, can.Notifier(monitor, [port], timeout=0.05),
                         limit=1.0 + POWER_UP_TICKS * tick + plant.n_ticks * (tick + wait),
                         grace=wait + 2 * tick)
        port.flush(log)
    finally:
        for bus in opened:
            bus.shutdown()
    rt = runtimes["plant"]
    return PaceStats(answer_timeouts=rt.answer_timeouts, late_ticks=plant.late_ticks, ticks=plant.tick)


@contextlib.contextmanager
def fifo(requested: bool) -> Iterator[None]:
    """With ``requested``, this thread — and every thread it starts meanwhile (they inherit the
    policy and the CPU set) — runs SCHED_FIFO at the priority `hil run --rt` gives the plant, on
    the bench's CPU of :func:`rt_cpus` (measured at load 5.5 on 2 CPUs: the plant's worst
    lateness over 6 runs 0.3-3 ms sharing both CPUs with the ECU, 0.1-1 ms apart from it), then
    goes back to SCHED_OTHER on every CPU; refused (no root or CAP_SYS_NICE), a warning on
    stderr and SCHED_OTHER."""
    granted = False
    cpus = rt_cpus() if requested else None
    every = os.sched_getaffinity(0) if cpus else None
    if cpus:
        os.sched_setaffinity(0, {cpus[1]})
    if requested:
        from hil.commands.nodes import RT_PRIORITY_OFFSET

        prio = RT_BASE_PRIORITY + RT_PRIORITY_OFFSET["plant"]
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            granted = True
        except (OSError, AttributeError) as exc:
            print(f"hil bench: --rt: SCHED_FIFO priority {prio} refused ({exc}); running SCHED_OTHER",
                  file=sys.stderr)
    try:
        yield
    finally:
        if granted:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if every:
            os.sched_setaffinity(0, every)


def _run_threads(runtimes: dict[str, Runtime], clock: BenchClock, notifier: can.Notifier,
                 limit: float, grace: float) -> None:
    """Every runtime's :meth:`Runtime.run` in a thread of its own until the plant has finished,
    then the others are stopped; the log keeps reading ``grace`` seconds more (the last answers).
    What exists at the start is frozen for the garbage collector (a collection then has only the
    run's own objects to walk, not the whole process's), and a thread waiting for the GIL asks
    for it after :data:`SWITCH_INTERVAL`, not Python's 5 ms."""
    errors: list[BaseException] = []

    def run(rt: Runtime) -> None:
        try:
            rt.run(max_seconds=limit)
        except BaseException as exc:     # re-raised in the caller's thread
            errors.append(exc)
            for other in runtimes.values():
                other.stop()

    threads = {k: threading.Thread(target=run, args=(rt,), name=f"hil-bench-{k}", daemon=True)
               for k, rt in runtimes.items()}
    gc.freeze()
    switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL)
    clock.start()
    try:
        for t in threads.values():
            t.start()
        threads["plant"].join()
        time.sleep(grace)
    finally:
        for rt in runtimes.values():
            rt.stop()
        for t in threads.values():
            t.join()
        notifier.stop()
        sys.setswitchinterval(switch)
        gc.unfreeze()
    if errors:
        raise errors[0]


class Link:
    """The bus to the ECU, kept for every run of a session: a fresh embedded bus (without ``spec``),
    the uplink and, for the emulated ECU, its `hil ecu` process — started once, since an ECU
    process takes seconds to start; the ECU keeps running between runs (each run's START finds
    it RUNNING) and gets BENCH_CONTROL stop only from :meth:`close`."""

    def __init__(self, spec: str | None, cfg_bus: BusConfig, ecu: str, clock: str, defect: str | None,
                 scenario: int, rt: bool = False) -> None:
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
        if ecu == "emulated":
            self.log = tempfile.NamedTemporaryFile(prefix="hil-ecu-", suffix=".log", delete=False).name
            self.proc = spawn_ecu(self.spec, "realtime" if clock == "realtime" else "lockstep",
                                  defect, self.log, rt)
        self.ready = False
        self.scenario = scenario     # BENCH_CONTROL.SCENARIO of the session's stop

    def drain(self) -> None:
        """Drop what the bus carried between runs."""
        while self.uplink.recv(0.0) is not None:
            pass

    def close(self) -> None:
        """BENCH_CONTROL stop for the ECU, then end what this link started."""
        from hil.contract.codec import Codec, load_database
        from hil.contract.enums import Clock, Command

        self.uplink.send(Codec(load_database()).encode(
            "BENCH_CONTROL", {"COMMAND": Command.STOP, "SCENARIO": self.scenario,
                              "CLOCK": Clock.LOCKSTEP}))
        if self.proc is not None:
            try:
                self.proc.wait(3.0)
            except subprocess.TimeoutExpired:
                terminate(self.proc, 2.0)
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
