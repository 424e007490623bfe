"""``hil run``: the bench — plant, controller and ECU as processes on one bus — and its summary."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from hil.commands.nodes import add_timing_arguments, timing_node_args
from hil.config import Config
from hil.contract.enums import scenario_of
from hil.transport.connect import BusUnavailable, add_bus_arguments, bus_from_args, parse_spec

if TYPE_CHECKING:
    from hil.bench.verdicts import Verdict


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("run", parents=[common],
                       help="run the bench: plant, controller and ECU processes on one bus")
    add_bus_arguments(p)
    p.add_argument("--case", default="active2", help="case from the configuration (default: active2)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--duration", type=float, help="simulated seconds (default: simulation.duration)")
    p.add_argument("--ecu", choices=("emulated", "external"), default="emulated",
                   help="external: do not start the emulated ECU, wait for the real one's heartbeat")
    p.add_argument("--out", metavar="DIR", help="run folder (default: runs/<time>-<case>-<clock>)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    add_timing_arguments(p)   # --rt, --cpu, --gc, --slow-tick-us: passed on to the nodes
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="longest wait for every node's READY heartbeat (default 60 s: the first "
                        "start on a machine compiles the kernels)")
    p.set_defaults(func=run)


def _interrupted(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.bench.runner import BenchRun, RunError, RunOptions
    from hil.cli import UsageError, print_json
    from hil.report.bench import bench_figures, bench_summary
    from hil.report.paper import write_csv

    if args.case not in cfg["cases"]:
        raise UsageError(f"unknown case {args.case!r}; known: {', '.join(cfg['cases'])}")
    try:
        scenario_of(args.case)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.ecu_defect and args.ecu == "external":
        raise UsageError("--ecu-defect seeds the emulated ECU: not with --ecu external")
    try:
        spec, cfg["bus"] = bus_from_args(args, cfg["bus"])
        if spec is not None:
            parse_spec(spec)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    opts = RunOptions(case=args.case, clock=args.clock, duration=args.duration, bus=spec,
                      ecu=args.ecu, out=Path(args.out) if args.out else None,
                      startup_timeout=args.startup_timeout,
                      extra_node_args=timing_node_args(args))
    bench = BenchRun(cfg, opts)
    signal.signal(signal.SIGTERM, _interrupted)   # `kill PID` stops the bench as Ctrl-C does
    try:
        metrics = bench.execute()
    except (RunError, BusUnavailable) as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return 1
    ok = metrics["exit_reason"] == "completed"
    metrics["mil_rms_body_m"] = metrics["rms_body_diff_pct"] = None
    if ok:
        from hil.studies.mil import run_bench_sim

        print("hil run: single-process simulation of the same bench for comparison ...",
              file=sys.stderr)
        mil = run_bench_sim(cfg, args.case, bench.duration).metrics()
        metrics["mil_rms_body_m"] = mil["rms_body_m"]
        if metrics["rms_body_m"] and mil["rms_body_m"]:
            metrics["rms_body_diff_pct"] = 100.0 * (metrics["rms_body_m"] / mil["rms_body_m"] - 1.0)
    out = bench.out
    signals = bench.recorder.signals()
    verdict = _judge(metrics, signals, cfg)
    write_csv(out / "signals.csv", signals)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    if not args.no_figures and ok:
        from hil.testing.figures import ecu_state_png

        bench_figures(out, signals, metrics)
        ecu_state_png(signals["t"], signals["ecu_state"], signals["ecu_fault"], out / "ecu_state.png")
    if args.json:
        print_json(metrics)
    else:
        print(bench_summary(metrics))
        ecu = metrics["ecu_state"]
        seq = ecu["state_sequence"]
        trace = " -> ".join(seq[:6]) + (f" ... ({len(seq) - 1} changes)" if len(seq) > 6 else "")
        print(f"  ECU state       {trace or '-'}; SAFE entries "
              f"{len(ecu['safe_entries'])}, {ecu['time_in_safe_s']:.3f} s in SAFE")
        print(f"verdict: {metrics['verdict']['verdict']}: {metrics['verdict']['reason']}")
    if not verdict.passed:
        print(f"hil run: {verdict.reason()}", file=sys.stderr)
    return 0 if verdict.passed else 1


def _judge(metrics: dict, signals: dict, cfg: Config) -> Verdict:
    """The ECU's state history and the run's verdict, into ``metrics``."""
    import numpy as np

    from hil.bench.observers import state_history
    from hil.bench.verdicts import judge_run

    got = ~np.isnan(signals["ecu_state"])
    ecu = state_history(list(signals["t"][got]), [int(v) for v in signals["ecu_state"][got]],
                        [int(v) for v in signals["ecu_fault"][got]], float(signals["t"][-1]))
    metrics["ecu_state"] = {k: ecu[k] for k in ("safe_entries", "time_in_safe_s", "state_sequence")}
    metrics["ecu_safe_entries"] = len(ecu["safe_entries"])
    verdict = judge_run(metrics, cfg["verdict"])
    metrics["verdict"] = verdict.as_dict()
    return verdict
