"""``hil run``: the bench — plant, controller and ECU as processes on one bus — and its summary."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import signal
import sys
import tempfile
from pathlib import Path

from hil.commands.nodes import add_timing_arguments, timing_node_args
from hil.config import Config, defaults
from hil.contract.enums import scenario_of
from hil.transport.connect import BusUnavailable, add_bus_arguments, bus_from_args, parse_spec

log = logging.getLogger("hil.run")
MAX_DURATION = 86400.0    # one day of simulated time: the longest run the bench accepts
FIGURE_TICKS = 600_000    # figures are drawn for runs up to this many ticks (10 min at 1 ms)


def seconds(limit: float) -> type:
    """An argparse type: a finite number of seconds in (0, ``limit``]."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
        if not math.isfinite(value) or not 0 < value <= limit:
            raise argparse.ArgumentTypeError(f"{text} s: expected more than 0 and at most {limit:g}")
        return value
    parse.__name__ = "seconds"
    return parse


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    cases = ", ".join(defaults()["cases"])
    p = sub.add_parser("run", parents=[common],
                       help="run the bench: plant, controller and ECU processes on one bus")
    add_bus_arguments(p)
    p.add_argument("--case", default="active2",
                   help=f"case of the configuration: {cases} or one added with --config "
                        "(default: active2)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime: ticks on the wall clock; lockstep: each plant tick waits for "
                        "its answers (deterministic, as fast as the machine goes)")
    p.add_argument("--duration", type=seconds(MAX_DURATION), metavar="S",
                   help=f"simulated seconds, at most {MAX_DURATION:g} (default: simulation.duration)")
    p.add_argument("--ecu", choices=("emulated", "external"), default="emulated",
                   help="external: do not start the emulated ECU, wait for the real one's heartbeat")
    for name in ("plant", "controller"):
        p.add_argument(f"--{name}", choices=("process", "external"), default="process",
                       help=f"external: do not start the {name}, wait for one started by hand "
                            f"(`hil {name} --bus ...`) on the same bus")
    p.add_argument("--out", metavar="DIR", help="run folder (default: runs/<time>-<case>-<clock>)")
    p.add_argument("--log-format", choices=("asc", "blf"), default="asc",
                   help="format of the bus log written during the run (default: asc)")
    p.add_argument("--no-mf4", dest="mf4", action="store_false",
                   help="skip bus.mf4 (the bus log as MF4 with the DBC, converted after the run)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-compare", dest="compare", action="store_false",
                   help="skip the single-process simulation of the same bench after the run")
    p.add_argument("--faults", metavar="FILE",
                   help="fault timeline (YAML: a 'faults' list, see docs/running.md): "
                        "applied by the plant, the controller and the runner to the messages each "
                        "sends, nodes paused / killed by pid; edges in bus.asc, bus.faults.json, "
                        "metrics.json and the figures")
    add_timing_arguments(p)   # --rt, --cpu, --gc, --slow-tick-us: passed on to the nodes
    p.add_argument("--startup-timeout", type=seconds(3600.0), metavar="S",
                   help="longest wait for every node's READY heartbeat (default: "
                        "bench.startup_timeout, 60 s)")
    p.set_defaults(func=run)


def check_out(path: Path) -> None:
    """A usable --out: a folder (or none yet) in a place this user can write."""
    from hil.cli import UsageError

    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {path}: exists and is not a folder")
    probe = path
    while not probe.exists():
        probe = probe.parent
    try:
        tempfile.TemporaryFile(dir=probe).close()
    except OSError as exc:
        raise UsageError(f"--out {path}: cannot write in {probe} ({exc.strerror})") from None


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.bench.busrecorder import read_signals
    from hil.bench.session import BenchRun, RunError, RunOptions, raise_interrupted
    from hil.cli import UsageError, print_json
    from hil.report.bench import bench_figures, bench_summary

    if args.case not in cfg.cases:
        raise UsageError(f"unknown case {args.case!r}; known: {', '.join(cfg.cases)}")
    try:
        scenario_of(args.case)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.ecu_defect and args.ecu == "external":
        raise UsageError("--ecu-defect seeds the emulated ECU: not with --ecu external")
    try:
        spec, bus = bus_from_args(args, cfg.bus)
        cfg = dataclasses.replace(cfg, bus=bus)
        if spec is not None:
            parse_spec(spec)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    faults = []
    if args.faults:
        from hil.bench.scenario import load_timeline
        from hil.contract.codec import Codec, load_database

        started = [n for n, how in (("plant", args.plant), ("controller", args.controller),
                                    ("ecu", args.ecu)) if how not in ("external",)]
        faults = load_timeline(args.faults, Codec(load_database()), started)   # ConfigError: exit 2
    out = Path(args.out) if args.out else None
    check_out(out if out is not None else Path("runs"))
    opts = RunOptions(case=args.case, clock=args.clock, duration=args.duration, bus=spec,
                      ecu=args.ecu, plant=args.plant, controller=args.controller, out=out,
                      log_format=args.log_format, mf4=args.mf4,
                      startup_timeout=(cfg.bench.startup_timeout if args.startup_timeout is None
                                       else args.startup_timeout),
                      progress=log.isEnabledFor(logging.INFO), extra_node_args=timing_node_args(args),
                      faults=faults)
    try:
        bench = BenchRun(cfg, opts)
    except ValueError as exc:    # a fault the runner cannot apply (FaultError)
        raise UsageError(f"--faults {args.faults}: {exc}") from None
    for sig in (signal.SIGINT, signal.SIGTERM):   # `kill PID` ends the run as Ctrl-C does
        signal.signal(sig, raise_interrupted)
    try:
        metrics = bench.execute()
    except (RunError, BusUnavailable) as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return 1
    if metrics.exit_reason == "completed" and args.compare:
        from hil.studies.mil import run_bench_sim

        log.info("hil run: single-process simulation of the same bench for comparison ...")
        mil = run_bench_sim(cfg, args.case, bench.duration).metrics()
        metrics.mil_rms_body_m = mil["rms_body_m"]
        if metrics.rms_body_m and mil["rms_body_m"]:
            metrics.rms_body_diff_pct = 100.0 * (metrics.rms_body_m / mil["rms_body_m"] - 1.0)
    try:
        signals = read_signals(bench.stream.csv_path) if bench.n_ticks <= FIGURE_TICKS else None
    except (OSError, ValueError):
        signals = None   # the folder is gone or the disk full: judged without the ECU's history
    # In real time the ECU's plant watchdog is armed (in lockstep time stands still meanwhile).
    metrics.judge(signals, cfg.verdict,
                  cfg.bench.safe_after_cycles if metrics.clock == "realtime" else None)
    doc = metrics.to_dict()
    try:
        (bench.out / "metrics.json").write_text(json.dumps(doc, indent=2))
        if not args.no_figures and metrics.exit_reason == "completed" and signals is not None:
            from hil.report.bench import fault_events
            from hil.testing.figures import ecu_state_png

            bench_figures(bench.out, signals, doc, bench.buslog.path)
            ecu_state_png(signals["t"], signals["ecu_state"], signals["ecu_fault"],
                          bench.out / "ecu_state.png", fault_events(metrics.faults))
    except OSError as exc:
        print(f"hil run: cannot write the run folder {bench.out}: {exc.strerror or exc}",
              file=sys.stderr)
        return 1
    if args.json:
        print_json(doc)
    else:
        print(bench_summary(doc))
    if not metrics.passed:   # why: how the run ended, else the limits it broke; foreign traffic first
        why = metrics.verdict["reason"] if metrics.exit_reason == "completed" else metrics.exit_reason
        foreign = metrics.verdict.get("foreign")
        if foreign and not why.startswith(foreign):
            why = f"{foreign}; {why}"
        print(f"hil run: {why}", file=sys.stderr)
    return 0 if metrics.passed else 1
