"""The public test bench: stimulate the ECU, inject faults, run, read signals and observations.

>>> bench = Bench(ecu="emulated", clock="lockstep")
>>> bench.stimulate(gap_ref=Step(at=0.05, before=200e-6, after=250e-6))
>>> bench.inject("drop", message="GAP_CMD", start=0.2, duration=0.02)
>>> result = bench.run(0.3)
>>> t, gap = result.signal("ECU_STATUS.GAP")

The bench-side nodes are the plant (the car, the time master) and a stimulus node in place of
the controller (open loop, :mod:`hil.bench.stimuli`); the runner's port sends BENCH_CONTROL and
any babble. Faults go on the bench's transmitters, each wrapped in a
:class:`~hil.bench.faults.FaultyBus`; the ECU under test is never touched.
"""

from __future__ import annotations

import contextlib
import itertools
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from firmware_sim.defects import WRONG_DATA_ID_XOR, Defects
from hil.bench.faultgate import FaultGatedPlant
from hil.bench.faults import (
    NODE_KINDS,
    Fault,
    FaultError,
    FaultEvent,
    FaultyBus,
    NodeFaults,
    NodeHandle,
    make_fault,
)
from hil.bench.observers import FrameLog, Observations, observe
from hil.bench.stimuli import Constant, Profile, Stimulus, StimulusNode
from hil.config import Config, load
from hil.contract.codec import Codec, load_database
from hil.contract.enums import Clock, Command, scenario_of
from hil.diag.node import Exchange, TesterNode
from hil.nodes.ecu import EcuParts, emulated_ecu
from hil.nodes.plant import PlantNode, PlantParts
from hil.nodes.runner import RunnerNode
from hil.runtime.clock import VirtualClock
from hil.runtime.driver import RuntimeHandle
from hil.runtime.node import Node, Runtime
from hil.runtime.virtual import VirtualBench
from hil.testing.errors import BenchError, NotJudged
from hil.testing.machine import RunMachine, machine_share
from hil.transport.inprocess import InProcessBus

if TYPE_CHECKING:
    from hil.bench.verdicts import Check

ECUS = ("emulated", "external")
CLOCKS = ("lockstep", "virtual", "realtime")
#: In process, the nodes start this many ticks before bench time 0: the ECU leaves INIT on its
#: first tick, so START at 0 finds it READY, and the plant's tick at 0 is its first of the run.
POWER_UP_TICKS = 2
_RUNS = itertools.count()


#: Attempts at a real-time run the bench itself could not judge (:class:`NotJudged`) before
#: giving up: each one is a fresh run; a run that was judged is never run again.
RT_ATTEMPTS = 3


@dataclass
class Result:
    """What the bus carried during a run, the injected fault edges and the observers' view."""

    log: FrameLog
    events: list[FaultEvent]
    observations: Observations
    duration: float
    cfg: Config
    stopped: bool = True     #: the run ended with BENCH_CONTROL stop (on a bus the ECU runs on)
    #: real time with the emulated ECU: the machine during the run, as its watch saw it
    machine: RunMachine | None = None
    attempts: int = 1        #: runs it took (real time: the ones not judged run again)
    #: the diagnostic requests of :meth:`Bench.diagnose`, each with its answers
    diagnostics: list[Exchange] = field(default_factory=list)

    def diag(self, label: str) -> Exchange:
        """The diagnostic exchange labelled ``label`` (:meth:`Bench.diagnose`)."""
        found = [e for e in self.diagnostics if e.label == label]
        if not found:
            raise KeyError(f"no diagnostic request {label!r}; labelled: "
                           f"{[e.label for e in self.diagnostics]}")
        return found[0]

    def signal(self, name: str, valid_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``(t, values)`` of ``"MESSAGE.SIGNAL"`` as numpy arrays on the bench time base [s]."""
        message, _, sig = name.partition(".")
        if not sig:
            raise KeyError(f"{name!r}: give MESSAGE.SIGNAL")
        msg = self.log.codec.message(message)
        if sig not in [s.name for s in msg.signals]:
            raise KeyError(f"{message} has no signal {sig!r}")
        return self.log.signal(message, sig, valid_only)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signal(name)[1]

    def save(self, stem: str | Path) -> Path:
        """The bus log of the run as ``STEM.asc`` (Vector ASC, bench time; every fault's start
        and end as an event line, see :func:`hil.bench.faults.log_event_writer`) and its sidecar
        ``STEM.faults.json``; returns the ASC path."""
        from hil.bench.faults import log_event_writer, write_events

        path = Path(f"{stem}.asc")
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = can.ASCWriter(str(path))
        mark = log_event_writer(writer)
        events = iter(self.events)
        pending = next(events, None)
        for msg in self.log.messages:
            while pending is not None and pending.t <= msg.timestamp:
                mark(pending)
                pending = next(events, None)
            writer.on_message_received(msg)
        while pending is not None:
            mark(pending)
            pending = next(events, None)
        writer.stop()
        write_events(f"{stem}.faults.json", self.events)
        return path

    def fault_window(self, label: str) -> tuple[float, float]:
        """Start and end [s] of the injected fault ``label`` (end = run end if it never ended)."""
        start = next((e.t for e in self.events if e.label == label and e.edge == "start"), None)
        if start is None:
            raise KeyError(f"no fault {label!r} started; started: "
                           f"{sorted({e.label for e in self.events})}")
        end = next((e.t for e in self.events if e.label == label and e.edge == "end"), self.duration)
        return start, end


class Bench:
    """An ECU on the bench. ``ecu``: ``emulated`` (firmware_sim, optionally with a seeded
    ``defect``) or ``external``; ``clock``: ``lockstep``/``virtual`` (deterministic) or
    ``realtime``."""

    def __init__(self, cfg: Config | None = None, ecu: str = "emulated", bus: str | None = None,
                 clock: str = "lockstep", case: str | None = None, defect: str | None = None,
                 rt: bool = False, attempts: int = RT_ATTEMPTS) -> None:
        if ecu not in ECUS:
            raise BenchError(f"unknown ecu {ecu!r}; known: {', '.join(ECUS)}")
        if clock not in CLOCKS:
            raise BenchError(f"unknown clock {clock!r}; known: {', '.join(CLOCKS)}")
        self.cfg = cfg if cfg is not None else load()
        self.ecu, self.bus, self.clock, self.defect = ecu, bus, clock, defect
        #: on a bus: the bench's threads and the emulated ECU's process SCHED_FIFO (`hil run --rt`)
        self.rt = rt
        if attempts < 1:
            raise BenchError(f"attempts {attempts}: at least 1")
        #: real time: runs tried until one is judged (:class:`NotJudged`); lockstep and virtual
        #: time are exact, one run each
        self.attempts = attempts
        #: called after each :meth:`run` with the runs it took (judged or not): the plugin
        #: reports them per test
        self.on_run: Callable[[int], None] | None = None
        self.case = case or next(c for c, s in self.cfg.cases.items() if s.mode != "passive")
        self.codec = Codec(load_database())
        self.stimulus = Stimulus(gap_ref=Constant(self.cfg.damper.gap_max / 2))
        self.faults: list[Fault] = []
        self.duration: float | None = None     #: a scenario's duration, run()'s default
        self.diag_script: list[Exchange] = []  #: the diagnostic requests of each run
        if defect is not None:
            self._ecu_node()    # an unknown defect, or none to seed, is an error now, not mid-run

    @property
    def tick(self) -> float:
        return self.cfg.bench.tick

    def stimulate(self, gap_ref: Profile | float | None = None, mode: Profile | int | None = None,
                  c_opt: Profile | float | None = None) -> None:
        """Set the open-loop profiles of GAP_CMD (a number is a constant)."""
        def prof(p: Any, old: Profile) -> Profile:
            if p is None:
                return old
            return Constant(float(p)) if isinstance(p, (int, float)) else p
        s = self.stimulus
        self.stimulus = Stimulus(prof(gap_ref, s.gap_ref), prof(mode, s.mode), prof(c_opt, s.c_opt))

    def inject(self, kind: str, start: float = 0.0, message: str | None = None, **kw: Any) -> Fault:
        """Add a fault to the timeline (see :mod:`hil.bench.faults`); returns it."""
        fault = make_fault(kind, start, message, codec=self.codec, **kw)
        self.add_faults([fault])
        return fault

    def diagnose(self, at: float, request: bytes | Any, label: str | None = None,
                 functional: bool = False) -> None:
        """A UDS request to the ECU at bench time ``at`` [s] of each run: bytes, a
        :class:`udsoncan.Request`, or a function of the exchanges before it returning the bytes
        (a key computed from the seed just answered); its answers come back in
        ``result.diag(label)`` (:class:`hil.diag.node.Exchange`). Requests go one at a time, in
        the order of ``at``."""
        make = request if callable(request) else None
        payload = b"" if make is not None else (
            request if isinstance(request, (bytes, bytearray)) else request.get_payload())
        label = label or f"{at:g}:{bytes(payload).hex()}"
        self.diag_script.append(Exchange(at, bytes(payload), label, functional, make=make))

    def add_faults(self, faults: list[Fault]) -> None:
        for f in faults:
            if f.message is not None and _sender(self.codec, f.message) == "ECU":
                raise FaultError(f"{f.kind}: {f.message} is sent by the ECU under test; faults go on "
                                 "the bench's transmitters (PLANT, CONTROLLER, RUNNER)")
        self.faults.extend(faults)

    def _ecu_node(self) -> Any:
        """The emulated ECU in this process, with the seeded ``defect`` if any, as `hil ecu
        --defect` builds it."""
        try:
            defects = Defects.from_names([self.defect] if self.defect else [])
        except ValueError as exc:
            raise BenchError(str(exc)) from None
        return emulated_ecu(EcuParts.of(self.cfg), clock="lockstep", defects=defects)

    @property
    def in_process(self) -> bool:
        """True: the whole bench, ECU included, in this process in virtual time."""
        return self.ecu == "emulated" and self.bus is None and self.clock != "realtime"

    def run(self, duration: float | None = None) -> Result:
        """Run ``duration`` seconds of bench time (default: the scenario's) with the stimulus and
        the faults; returns what the bus carried and what the observers saw."""
        duration = duration if duration is not None else self.duration
        if duration is None:
            raise BenchError("give run() a duration (or load a scenario that has one)")
        tries = self.attempts if self.clock == "realtime" else 1

        def once() -> Result:
            with contextlib.ExitStack() as stack:
                return self._run(duration, stack)

        try:
            result, attempts = until_judged(once, tries)
        except NotJudged:
            self._ran(tries)
            raise
        result.attempts = attempts
        self._ran(attempts)
        return result

    def _ran(self, attempts: int) -> None:
        if self.on_run is not None:
            self.on_run(attempts)

    def _nodes(self, duration: float) -> dict[str, Node]:
        """The nodes of a run by handle name, in the order a virtual bench steps them: the runner
        first (its tick opens each instant: node faults, BENCH_CONTROL), then the plant, the
        stimulus and, in process, the ECU."""
        bench_clock = Clock.REALTIME if self.clock == "realtime" else Clock.LOCKSTEP
        # On a bus the plant waits for the ECU's answers (a gated node): not for those a fault
        # withholds, as in `hil run --faults`.
        parts = PlantParts.of(self.cfg)
        plant = (FaultGatedPlant(parts, duration, self.faults) if self.faults and not self.in_process
                 else PlantNode(parts, duration))
        nodes: dict[str, Node] = {
            "runner": RunnerNode(self.codec, int(scenario_of(self.case)), bench_clock, self.tick),
            "plant": plant,
            "controller": StimulusNode(self.stimulus, self.tick)}
        if self.diag_script:
            nodes["tester"] = TesterNode(self.tick, [Exchange(e.at, e.request, e.label, e.functional,
                                                              make=e.make) for e in self.diag_script])
        if self.in_process:
            nodes["ecu"] = self._ecu_node()
        return nodes

    def _port(self, node: Node, bus: can.BusABC, now: Callable[[], float],
              events: list[FaultEvent]) -> can.BusABC:
        """``bus`` with the faults of ``node``'s transmitter, if it has any."""
        mine = [f for f in self.faults if self._owner(f) == node.name]
        return FaultyBus(bus, self.codec, mine, now, events.append) if mine else bus

    def _run(self, duration: float, stack: contextlib.ExitStack) -> Result:
        events: list[FaultEvent] = []
        log = FrameLog(self.codec)
        nodes = self._nodes(duration)
        node_faults = [f for f in self.faults if f.kind in NODE_KINDS]
        if not self.in_process:
            from hil.testing.realbus import BusSide, run_on_bus

            side = BusSide(self.cfg, self.codec, self.clock, self.rt, POWER_UP_TICKS, self._link(),
                           {k: [f for f in self.faults if self._owner(f) == n.name]
                            for k, n in nodes.items()})
            pace, machine = run_on_bus(side, nodes, node_faults, log, events)
            realtime = self.clock == "realtime"
            obs = observe(log, events, end=duration, timer_wall=not realtime,
                          answer_ticks=self.tick)
            if machine is not None:
                obs.machine = self._machine_view(log, obs.latency, machine)
                self._check_machine(machine)
            if not any(f.param("node") == "ecu" for f in node_faults):
                self._check_pace(pace, obs.latency)   # (a paused or killed ECU: waits expire)
            obs.pace = pace.as_dict()
            return Result(log, sorted(events, key=lambda e: e.t), obs, duration, self.cfg,
                          stopped=False, machine=machine, diagnostics=_script(nodes))
        driver, runtimes, channel = self._bench_side(nodes, node_faults, events, stack)
        self._start(driver, channel, log, stack)
        plant, runner, clock = nodes["plant"], nodes["runner"], driver.clock
        limit = 2.0 * duration + 1.0
        driver.run(until=plant.finished, max_time=limit)
        clock.advance_to(plant.n_ticks * self.tick)
        runner.control(Command.STOP)
        others = [rt for k, rt in runtimes.items() if k != "runner"]
        driver.run(until=lambda: all(rt.done() or rt in driver.paused for rt in others),
                   max_time=limit)
        # The ECU's states on the ticks its answers answer: a late answer is charged to ECU-T02
        # alone, not again to every reaction time measured from it.
        obs = observe(log, events, end=duration, answer_ticks=self.tick)
        return Result(log, sorted(events, key=lambda e: e.t), obs, duration, self.cfg,
                      diagnostics=_script(nodes))

    def _bench_side(self, nodes: dict[str, Node], node_faults: list[Fault], events: list[FaultEvent],
                    stack: contextlib.ExitStack) -> tuple[VirtualBench, dict[str, Runtime], str]:
        """Each node under its runtime on a fresh in-process channel, its transmitter's faults
        wrapped around its port, all on one virtual clock :data:`POWER_UP_TICKS` before bench
        time 0; the runner applies the node faults."""
        clock = VirtualClock(-POWER_UP_TICKS * self.tick)
        channel = f"hil-test-{next(_RUNS)}"
        runtimes: dict[str, Runtime] = {}
        for key, node in nodes.items():
            port = self._port(node, InProcessBus(channel), clock.now, events)
            stack.callback(port.shutdown)
            runtimes[key] = Runtime(node, port, self._node_codec(key), clock)
        driver = VirtualBench(clock, list(runtimes.values()))
        handles: dict[str, NodeHandle] = {k: RuntimeHandle(driver, rt) for k, rt in runtimes.items()
                                          if k != "runner"}
        nodes["runner"].node_faults = NodeFaults(node_faults, handles, clock.now, events.append)
        return driver, runtimes, channel

    def _start(self, driver: VirtualBench, channel: str, log: FrameLog,
               stack: contextlib.ExitStack) -> None:
        """Power-up (every node's first tick: the ECU leaves INIT), then ``log`` on a port of its
        own: the log starts with the run, at bench time 0, where the runner sends START."""
        driver.run(until=lambda: driver.clock.now() > -(POWER_UP_TICKS - 0.5) * self.tick,
                   max_time=0.0)
        monitor = InProcessBus(channel)
        stack.callback(monitor.shutdown)
        driver.tap(monitor, log)

    def _node_codec(self, key: str) -> Codec:
        """Each node its own codec (its own E2E counters, as on a bus); the ECU's with the wrong
        DataID of the ``wrong_data_id`` defect, as `hil ecu --defect` builds it."""
        if key == "ecu" and self.defect == "wrong_data_id":
            return Codec(self.codec.db, {"ECU_STATUS": self.codec.data_id("ECU_STATUS") ^ WRONG_DATA_ID_XOR})
        return self.codec.fresh()

    def _machine_view(self, log: FrameLog, latency: dict[str, Any], machine: RunMachine) -> dict:
        """The watch's view of the run and each answer's latency less the machine's stalls
        during it (``own_s``, :func:`~hil.testing.machine.machine_share`)."""
        t, ticks = log.signal("PLANT_STATE", "TICK")
        asked = {int(k): float(v) for k, v in zip(ticks, t, strict=True)}
        own = machine_share(asked, {k: v for k, v in latency["answers_s"].items() if k in asked},
                            machine)
        return {**machine.as_dict(), "own_s": own}

    def _check_machine(self, machine: RunMachine) -> None:
        """A run during which the machine's watch was late more often than the bench may be
        (``verdict.late_ticks_max_pct``), or after which another real-time process could take the
        ECU's CPU from it unseen by the watch (:attr:`RunMachine.rivals`), judges no real-time
        timing: :class:`NotJudged`."""
        from hil.bench.verdicts import Check

        if machine.rivals:
            raise NotJudged("another real-time process may run on the ECU's CPU at its priority "
                            "or above, the ECU is not judged: " + ", ".join(machine.rivals))
        watch = Check("late wake-ups of the machine's watch", 100.0 * machine.loop.late_fraction,
                      self.cfg.verdict.late_ticks_max_pct, unit="%")
        if not watch.passed:
            raise NotJudged(f"the machine stalled during the run, the ECU is not judged: "
                            f"{watch.describe()}")

    def _check_pace(self, pace: Any, latency: dict[str, Any]) -> None:
        """A run whose bench side missed its own deadlines judges nothing about the ECU:
        :class:`NotJudged` with the limit of ``verdict.late_ticks_max_pct`` it broke. An answer a
        tick or more late (or none) makes the plant wait for it, and so at most one expired wait
        and one late tick: those are the ECU's, judged by its requirements (ECU-T01, ECU-T02),
        not the bench's. An ECU whose median answer is a tick or more late is judged whatever the
        bench's pace: it is late by design, not by the machine's noise (a tail), and waiting for
        it makes the bench late (each answer's latency is from its own PLANT_STATE, which a late
        bench does not lengthen). In real time, a bench silent for longer than the ECU's plant
        watchdog is not judged either (:meth:`_silence`)."""
        from hil.bench.verdicts import Check

        answers = list(latency["answers_s"].values())
        if answers and float(np.median(answers)) >= self.tick:
            return
        # unanswered as the log saw it, or as the plant did: answers its receiver refused are
        # none to it, and the log ends with the run's time while a plant that waited ran beyond
        ecu_late = (max(latency["unanswered"], pace.unanswered)
                    + sum(1 for v in answers if v >= self.tick))
        n = max(pace.ticks, 1)
        late = Check("late bench ticks", 100.0 * max(pace.late_ticks - ecu_late, 0) / n,
                     self.cfg.verdict.late_ticks_max_pct, unit="%")
        waits = Check("expired answer waits", 100.0 * max(pace.answer_timeouts - ecu_late, 0) / n,
                      self.cfg.verdict.answer_timeouts_max_pct, unit="% of ticks")
        bad = [c for c in (late, waits, self._silence(pace)) if c is not None and not c.passed]
        if bad:
            raise NotJudged("invalid run, the ECU is not judged: " + "; ".join(c.describe() for c in bad))

    def _silence(self, pace: Any) -> Check | None:
        """Real time: the bench silent (no PLANT_STATE) for longer than the ECU's plant watchdog
        (``bench.safe_after_cycles`` ticks, ECU-S05 c) took the ECU SAFE itself, its timer then
        answering on the last TICK: extra answers (ECU-T01), off the reference (ECU-M02), the
        bench's doing — the ECU's answers cannot make that silence, the plant waits at most
        ``bench.realtime_wait`` for each. None in lockstep (the watchdog is off)."""
        from hil.bench.verdicts import silence_check

        if self.clock != "realtime":
            return None
        return silence_check(pace.silent_s / self.tick, self.cfg.bench.safe_after_cycles)

    def _link(self) -> Any:
        """The session's bus to the ECU (see :class:`hil.testing.realbus.Link`)."""
        from hil.testing import realbus
        from hil.transport.connect import BusUnavailable

        def make() -> realbus.Link:
            try:
                return realbus.Link(self.bus, self.cfg.bus, self.ecu, self.clock, self.defect,
                                    int(scenario_of(self.case)), self.tick, self.rt)
            except (BusUnavailable, ValueError) as exc:
                raise BenchError(f"--bus {self.bus}: {exc}") from None

        return realbus.link((self.bus, self.ecu, self.clock, self.defect, self.rt), make)

    def _owner(self, fault: Fault) -> str:
        if fault.message is None:
            return "RUNNER"
        return _sender(self.codec, fault.message)


def until_judged(run: Callable[[], Result], tries: int) -> tuple[Result, int]:
    """``run()`` until it returns a run the bench could judge, at most ``tries`` times: ``(the
    result, the attempts it took)``. Only :class:`NotJudged` is tried again (said on stderr);
    the last one is raised with the number of attempts, any other error at once."""
    for attempt in range(1, tries + 1):
        try:
            return run(), attempt
        except NotJudged as exc:
            if attempt == tries:
                raise NotJudged(f"{exc} (in each of {tries} attempts)") from None
            print(f"hil bench: attempt {attempt} of {tries} not judged ({exc}); running it again",
                  file=sys.stderr)
    raise ValueError(f"tries {tries}: at least 1")


def _script(nodes: dict[str, Node]) -> list[Exchange]:
    tester = nodes.get("tester")
    return list(tester.script) if isinstance(tester, TesterNode) else []


def _sender(codec: Codec, message: str) -> str:
    senders = codec.message(message).senders
    return senders[0] if senders else "RUNNER"


def scenario_bench(path: str | Path, **kw: Any) -> Bench:
    """A :class:`Bench` with the stimulus and faults of a scenario file."""
    from hil.bench.scenario import load_scenario

    sc = load_scenario(path)
    bench = Bench(**kw)
    bench.stimulate(**sc.stimulus)
    bench.add_faults(sc.faults)
    bench.duration = sc.duration
    return bench


__all__ = ["Bench", "BenchError", "NotJudged", "Result", "scenario_bench"]
