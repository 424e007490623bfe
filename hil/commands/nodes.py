"""``hil plant``, ``hil controller``, ``hil ecu``: one bench node on one bus, in this process.

Each node waits for BENCH_CONTROL start (sent by ``hil run``), runs, and ends on BENCH_CONTROL
stop, when its work is done (the plant after ``--duration``), or on SIGTERM / Ctrl-C. ``--report
FILE`` writes its timing and reception statistics as JSON when it ends.
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
from pathlib import Path

from hil.bus.connect import BusUnavailable, add_bus_arguments, bus_from_args, open_bus
from hil.config import Config

NODES = ("plant", "controller", "ecu")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    for name in NODES:
        p = sub.add_parser(name, parents=[common], help=f"run the {name} node alone on a bus")
        add_bus_arguments(p)
        p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
        if name == "plant":
            p.add_argument("--duration", type=float, help="simulated seconds (default: simulation.duration)")
        p.add_argument("--report", metavar="FILE", help="write the node's statistics (JSON) at the end")
        p.add_argument("--max-seconds", type=float, help="wall-clock limit of this process")
        p.set_defaults(func=run, node=name)


def build_node(name: str, cfg: Config, args: argparse.Namespace):
    if name == "plant":
        from hil.nodes.plant import PlantNode
        return PlantNode(cfg, args.duration)
    if name == "controller":
        from hil.nodes.controller import ControllerNode
        return ControllerNode(cfg)
    from firmware_sim.ecu import EcuNode
    return EcuNode(cfg, clock=args.clock)


def node_report(node, runtime) -> dict:
    """What a node measured about itself, for the runner's metrics."""
    doc = {"node": node.name, "state": node.state, "tx_frames": runtime.tx_frames,
           "rx": {k: v for k, v in runtime.receiver.stats().items() if k != "per_message"},
           "timing": runtime.timing.summary(), "answer_timeouts": runtime.answer_timeouts}
    if node.name == "PLANT":
        from hil.timing import percentiles
        lat = node.loop_latency()
        doc.update(ticks=node.tick, stale_status=node.stale_status,
                   loop_latency_us=percentiles(lat),
                   loop_latency_ticks=percentiles(lat / node.period, scale=1.0))
    return doc


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.bus.codec import Codec, load_database
    from hil.cli import UsageError, print_json
    from hil.node import Runtime

    try:
        spec, cfg_bus = bus_from_args(args, cfg["bus"])
        if spec is None:
            raise UsageError("give --bus (e.g. remote:ws://127.0.0.1:PORT/ from `hil bus serve`, or vcan0)")
        codec = Codec(load_database())
        node = build_node(args.node, cfg, args)
        bus = open_bus(spec, cfg_bus, receive_ids=[codec.message(n).frame_id for n in node.rx])
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except BusUnavailable as exc:
        print(f"hil {args.node}: {exc}", file=sys.stderr)
        return 1
    runtime = Runtime(node, bus, codec, clock=args.clock,
                      answer_wait=cfg["bench"]["lockstep_timeout" if args.clock == "lockstep"
                                              else "realtime_wait"],
                      tick_gated=args.node == "plant")
    signal.signal(signal.SIGTERM, lambda *_: runtime.stop())
    gc.collect()
    gc.freeze()   # everything built so far is permanent: keep the collector out of the tick
    print(f"hil {args.node}: ready on {spec} ({args.clock})", file=sys.stderr)
    try:
        runtime.run(args.max_seconds)
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    report = node_report(node, runtime)
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2))
        if args.node == "plant":
            import numpy as np
            np.savez(Path(args.report).with_suffix(".npz"),
                     lateness_us=runtime.timing.lateness.values * 1e6,
                     loop_latency_us=node.loop_latency() * 1e6)
    if args.json:
        print_json(report)
    return 0
