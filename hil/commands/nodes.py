"""``hil plant``, ``hil controller``, ``hil ecu``: one bench node on one bus, in this process.

Each node waits for BENCH_CONTROL start (sent by ``hil run``), runs, and ends on BENCH_CONTROL
stop, when its work is done (the plant after ``--duration``), or on SIGTERM / Ctrl-C. ``--report
FILE`` writes its timing and reception statistics as JSON when it ends.

Real-time options (applied after start-up, to the tick loop only, and dropped again before the
report is written):

* ``--rt``: SCHED_FIFO at ``--rt-priority`` P (default 10: above every normal task, far below the
  kernel's threads; the ECU gets P+2 and the plant P+1, so that on a shared CPU the loop path
  plant -> ECU -> plant runs before the controller, whose command is needed a tick later), and the
  CPUs of ``--cpu`` if given. Measured on the 2-core VM: pinning all three nodes to one CPU
  serializes them and the loop's hops wait behind them (loop latency p99 x3), so by default the
  affinity is left as it is. A refusal (no CAP_SYS_NICE, a container) is a warning on stderr and
  the run goes on as SCHED_OTHER; the report says what was granted. The kernel's RT throttling
  (95 % by default) stays on. Never combined with ``--slow-tick-us`` (a busy-waiting FIFO task
  would starve the others).
* ``--gc freeze`` (default): ``gc.freeze()`` after start-up, so the collector never scans the
  start-up objects; ``--gc disable`` also switches the collector off for the run and collects
  once at the end. Either way every collection during the run is counted and timed (``gc``).

Fault injection, for the tests: ``--slow-tick-us N`` makes each tick of this node take at least N µs
(a busy wait after the tick's work), ``--slow-node NAME`` restricts it to one node when the option
is given to all of them (``hil run`` passes node options to every node). ``--ecu-defect NAME``
(repeatable; ``hil ecu --defect NAME`` is the same) seeds a defect in the emulated ECU
(:mod:`firmware_sim.defects`, docs/ecu_interface.md); the other nodes ignore it. ``--faults FILE``
(``hil run`` passes its timeline to every node) wraps the node's bus in a
:class:`~hil.bench.faults.FaultyBus` with the faults on the messages the DBC says this node sends,
timed on the bench time read from PLANT_STATE (:class:`~hil.bench.faults.PlantTime`); their edges
go into the report (``faults``).
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
import time
from pathlib import Path

import can
import numpy as np

from firmware_sim.defects import DEFECT_NAMES
from hil.config import Config
from hil.runtime import realtime
from hil.transport.connect import (
    BusUnavailable,
    add_bus_arguments,
    bus_counts,
    bus_from_args,
    open_bus,
    split_off,
)

NODES = ("plant", "controller", "ecu")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    for name in NODES:
        p = sub.add_parser(name, parents=[common], help=f"run the {name} node alone on a bus")
        add_bus_arguments(p)
        p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
        p.add_argument("--duration", type=float,
                       help="simulated seconds (default: simulation.duration); the plant stops "
                            "after them, every node reserves its per-tick records for them")
        p.add_argument("--report", metavar="FILE", help="write the node's statistics (JSON) at the end")
        p.add_argument("--max-seconds", type=float, help="wall-clock limit of this process")
        p.add_argument("--parent", type=int, metavar="PID",
                       help="end when process PID is gone (hil run passes its own)")
        p.add_argument("--faults", metavar="FILE",
                       help="fault timeline (YAML, as `hil run --faults` takes): the faults on the "
                            "messages this node sends (by the DBC's sender) are applied to its bus")
        if name == "ecu":
            p.add_argument("--defect", action="append", default=[], choices=DEFECT_NAMES,
                           metavar="NAME", help="seed a defect (repeatable; = --ecu-defect)")
        add_timing_arguments(p)
        p.set_defaults(func=run, node=name)


def add_timing_arguments(p: argparse.ArgumentParser) -> None:
    """The real-time and fault-injection options of a node (``hil run`` passes them on)."""
    g = p.add_argument_group("real time (see `hil bench latency --options` for what they buy)")
    g.add_argument("--rt", action="store_true",
                   help="SCHED_FIFO and a CPU for the tick loop, after start-up (warns if refused)")
    g.add_argument("--rt-priority", type=int, default=realtime.BASE_PRIORITY, metavar="P",
                   help=f"base SCHED_FIFO priority with --rt (default {realtime.BASE_PRIORITY}): the "
                        "ECU gets P+2, the plant P+1, the controller P (the loop path plant -> ECU -> "
                        "plant first; hil.runtime.realtime)")
    g.add_argument("--cpu", metavar="LIST",
                   help="CPU affinity, e.g. 1 or 0,1 (default: any; on 2 cores pinning the three nodes "
                        "to one CPU serializes them and the loop latency p99 triples)")
    g.add_argument("--gc", choices=("freeze", "disable"), default="freeze",
                   help="freeze: gc.freeze() after start-up (default); disable: also no collection "
                        "during the run, one at the end")
    g = p.add_argument_group("fault injection (tests)")
    g.add_argument("--slow-tick-us", type=float, default=0.0, metavar="N",
                   help="make every tick take at least N µs (busy wait): a deliberately slow node")
    g.add_argument("--slow-node", choices=NODES,
                   help="with --slow-tick-us: only this node is slowed (default: every node given it)")
    g.add_argument("--ecu-defect", action="append", default=[], choices=DEFECT_NAMES, metavar="NAME",
                   help="seed a defect in the emulated ECU (repeatable; the other nodes ignore it): "
                        + ", ".join(DEFECT_NAMES))


def timing_node_args(args: argparse.Namespace) -> list[str]:
    """The options of :func:`add_timing_arguments` in ``args`` as node command-line arguments."""
    out: list[str] = []
    if args.rt:
        out += ["--rt", "--rt-priority", str(args.rt_priority)]
    if args.cpu:
        out += ["--cpu", args.cpu]
    if args.gc != "freeze":
        out += ["--gc", args.gc]
    if args.slow_tick_us:
        out += ["--slow-tick-us", f"{args.slow_tick_us:g}"]
        if args.slow_node:
            out += ["--slow-node", args.slow_node]
    for name in args.ecu_defect:
        out += ["--ecu-defect", name]
    return out


def _warn(node: str, text: str) -> None:
    print(f"hil {node}: warning: {text}", file=sys.stderr, flush=True)


def build_node(name: str, cfg: Config, args: argparse.Namespace, timeline: list | None = None):
    """The node ``name``; with a fault ``timeline`` the lockstep plant does not wait for the
    answers it withholds (:mod:`hil.bench.faultgate`)."""
    if name == "plant":
        from hil.nodes.plant import PlantNode, PlantParts
        if timeline and args.clock == "lockstep":
            from hil.bench.faultgate import FaultGatedPlant
            return FaultGatedPlant(PlantParts.of(cfg), args.duration, timeline)
        return PlantNode(PlantParts.of(cfg), args.duration)
    if name == "controller":
        from hil.nodes.controller import ControllerNode, ControllerParts
        return ControllerNode(ControllerParts.of(cfg))
    from firmware_sim.defects import Defects
    from hil.nodes.ecu import EcuParts, emulated_ecu
    return emulated_ecu(EcuParts.of(cfg), args.clock, Defects.from_names(ecu_defects(args)))


def ecu_defects(args: argparse.Namespace) -> list[str]:
    """The defects ``hil ecu`` was given, by ``--defect`` or (from ``hil run``) ``--ecu-defect``."""
    return [*getattr(args, "defect", []), *args.ecu_defect]


def build_codec(args: argparse.Namespace):
    """The node's codec; ``--defect wrong_data_id`` gives the ECU's ECU_STATUS a wrong DataID."""
    from firmware_sim.defects import WRONG_DATA_ID_XOR
    from hil.contract.codec import Codec, load_database

    codec = Codec(load_database())
    if args.node == "ecu" and "wrong_data_id" in ecu_defects(args):
        codec = Codec(codec.db, {"ECU_STATUS": codec.data_id("ECU_STATUS") ^ WRONG_DATA_ID_XOR})
    return codec


#: A node ticking on the wall clock while a lockstep plant sets the pace ticks for the run's wall
#: time, not its simulated time: measured on the 2-core VM, lockstep runs at 0.4-1 x real time.
LOCKSTEP_HEADROOM = 3.0


def record_capacity(node, args: argparse.Namespace, cfg: Config) -> int:
    """Ticks the node's per-tick records are reserved for (:class:`hil.runtime.timing.Series`):
    the plant's exactly; the others' the run's, with ``LOCKSTEP_HEADROOM`` in lockstep."""
    if args.node == "plant":
        return node.n_ticks
    ticks = (args.duration or cfg.simulation.duration) / node.period
    return int(ticks * (LOCKSTEP_HEADROOM if args.clock == "lockstep" else 1.0)) + 1000


def frame_loop_latency(node, runtime) -> np.ndarray:
    """Seconds from PLANT_STATE k going to the bus to ECU_STATUS k received, per answered tick.

    :meth:`PlantNode.loop_latency` starts at the tick (its physics included); this one starts
    when the frame is sent, so that it compares with a bare ping-pong through the same bus.
    """
    ticks, sent = runtime.sent("PLANT_STATE")
    ticks = ticks.astype(np.int64)
    ok = (ticks >= 0) & (ticks < node.status_times.size)
    # A tick sent again after a reset keeps its last send: the answer belongs to that one.
    at = np.full(node.status_times.size, np.nan)
    at[ticks[ok]] = sent[ok]
    d = node.status_times - at
    return d[~np.isnan(d)]


def node_report(node, runtime, extra: dict | None = None) -> dict:
    """What a node measured about itself, for the runner's metrics."""
    from hil.runtime.timing import percentiles

    doc = {"node": node.name, "state": node.state, "fault": node.fault, "tx_frames": runtime.tx_frames,
           "tx_full": runtime.tx_full, "tx_full_dropped": runtime.tx_full_dropped,
           "rx": {k: v for k, v in runtime.receiver.stats().items() if k != "per_message"},
           "timing": runtime.timing.summary().as_dict(), "answer_timeouts": runtime.answer_timeouts,
           **(extra or {})}
    if node.name == "ECU":
        doc.update(stale_commands=node.stale_commands, invalid_commands=node.invalid_commands,
                   control_periods=node.periods, defects=node.defects.names)
    if node.name == "PLANT":
        lat = frame_loop_latency(node, runtime)
        from_tick = node.loop_latency()
        doc.update(ticks=node.tick, stale_status=node.stale_status,
                   foreign_answers=node.foreign_answers, duplicate_answers=node.duplicate_answers,
                   loop_latency_us=percentiles(lat),
                   loop_latency_ticks=percentiles(lat / node.period, scale=1.0),
                   loop_latency_from_tick_us=percentiles(from_tick))
    return doc


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.bench.faults import owner
    from hil.bench.scenario import load_timeline
    from hil.cli import UsageError, print_json
    from hil.runtime.clock import wall_clock
    from hil.runtime.node import Runtime, held_rx

    try:
        spec, cfg_bus = bus_from_args(args, cfg.bus)
        if spec is None:
            raise UsageError("give --bus (udp_loopback:239.74.163.2:43113 as hil run prints it, or vcan0)")
        if args.cpu:
            realtime.parse_cpus(args.cpu)
        codec = build_codec(args)
        timeline = load_timeline(args.faults, codec) if args.faults else []
        node = build_node(args.node, cfg, args, timeline)
        faults = [f for f in timeline if owner(codec, f) == node.name]
        bus = open_bus(spec, cfg_bus, receive_ids=[codec.message(n).frame_id for n in node.rx])
        # Only the messages that drive its work wake the node; it takes the others when it wakes.
        held = held_rx(node)
        held_bus = split_off(bus, spec, cfg_bus,
                             [codec.message(n).frame_id for n in node.rx if n not in held],
                             [codec.message(n).frame_id for n in held])
        member = bus     # the bus itself, under any fault wrapper: its counts go into the report
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except BusUnavailable as exc:
        print(f"hil {args.node}: {exc}", file=sys.stderr)
        return 1
    from hil.bench.faults import FaultyBus, OwnNodeFaults, PlantTime

    bench_time = PlantTime(codec, cfg.bench.tick)
    own = OwnNodeFaults(timeline, args.node, bench_time.now)
    if faults or own:
        def watch(msg: can.Message) -> None:
            bench_time.see(msg)
            own.poll()

        bus = FaultyBus(bus, codec, faults, bench_time.now, watch=watch)
        _warn(args.node, f"fault injection: {len(faults)} fault(s) on its messages"
                         + (", paused / killed by itself at the bench time" if own else ""))
    runtime = Runtime(node, bus, codec, clock=wall_clock(args.clock),
                      answer_wait=(cfg.bench.lockstep_timeout if args.clock == "lockstep"
                                   else cfg.bench.realtime_wait),
                      tick_gated=args.node == "plant", capacity=record_capacity(node, args, cfg),
                      held=held_bus,
                      expired_max=cfg.bench.lockstep_expired_max if args.clock == "lockstep" else None)
    signal.signal(signal.SIGTERM, lambda *_: runtime.stop())
    if args.node == "plant":
        runtime.trace_sends("PLANT_STATE")
    if args.slow_tick_us and args.slow_node in (None, args.node):
        runtime.slow_tick = args.slow_tick_us * 1e-6
        _warn(args.node, f"fault injection: every tick takes at least {args.slow_tick_us:g} µs")
    from hil.runtime.timing import GcWatch

    gc.collect()
    gc.freeze()   # everything built so far is permanent: keep the collector out of the tick
    if args.gc == "disable":
        gc.disable()
    watch = GcWatch().install()
    if args.rt and args.slow_tick_us:
        _warn(args.node, "--rt ignored with --slow-tick-us (a busy-waiting FIFO task starves the others)")
    rt = realtime.apply(args.node, args.rt and not args.slow_tick_us,
                        realtime.parse_cpus(args.cpu) if args.cpu else None, args.rt_priority,
                        warn=lambda text: _warn(args.node, text))
    rt["requested"] = bool(args.rt)
    startup_cpu = time.process_time()     # imports, designs, caches: this process's CPU to READY
    print(f"hil {args.node}: ready on {spec} ({args.clock}, {rt['policy']}"
          f"{' cpu ' + ','.join(map(str, rt['cpus'])) if 'cpus' in rt else ''}, gc {args.gc}; "
          f"{startup_cpu:.2f} s of CPU to start)", file=sys.stderr)
    failure = None    # the bus failed: one line, the report still written, exit 1
    try:
        runtime.run(args.max_seconds, args.parent)
    except KeyboardInterrupt:
        pass
    except (OSError, can.CanError) as exc:
        failure = f"the bus {spec} failed: {type(exc).__name__}: {exc}"
    finally:
        realtime.drop(rt)
        watch.remove()
    try:
        if held_bus is not None:
            held_bus.shutdown()
        bus.shutdown()
    except (OSError, can.CanError) as exc:
        failure = failure or f"the bus {spec} failed on shutdown: {type(exc).__name__}: {exc}"
        can.BusABC.shutdown(bus)   # done with all the same: its __del__ must not try again
    gc_doc = {"mode": args.gc, **watch.summary()}
    if args.gc == "disable":
        gc.enable()
        gc_doc["end_collected"] = gc.collect()
    report = node_report(node, runtime, {"rt": rt, "gc": gc_doc, "bus": bus_counts(member),
                                         "startup_cpu_s": round(startup_cpu, 3),
                                         "slow_tick_us": runtime.slow_tick * 1e6})
    if failure is not None:
        report["bus_failure"] = failure
    if getattr(node, "excused", 0):
        report["answers_withheld_by_faults"] = node.excused
    if faults or own:
        report["faults"] = {"events": [e.as_dict() for e in bus.events],
                            "frames_dropped": bus.dropped, "frames_injected": bus.injected}
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2))
        if args.node == "plant":
            np.savez(Path(args.report).with_suffix(".npz"),
                     lateness_us=runtime.timing.lateness.values * 1e6,
                     loop_latency_us=frame_loop_latency(node, runtime) * 1e6,
                     loop_latency_from_tick_us=node.loop_latency() * 1e6)
    if args.json:
        print_json(report)
    if node.fault is not None:
        print(f"hil {args.node}: {node.fault}", file=sys.stderr)
    if failure is not None:
        print(f"hil {args.node}: {failure}", file=sys.stderr)
        return 1
    return 0
