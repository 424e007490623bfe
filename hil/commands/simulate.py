"""``hil simulate``: the passive case and the two active systems in one process (Table 2)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hil.config import Config, dump


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("simulate", parents=[common],
                       help="single-process simulation of the paper (Table 2, Figures 6-13)")
    p.add_argument("--case", action="append", dest="cases", metavar="NAME",
                   help="case from the configuration (repeatable; default: all)")
    p.add_argument("--out", metavar="DIR", help="write signals (CSV), figures (PNG) and metrics")
    p.add_argument("--bench", action="store_true",
                   help="simulate the bench instead: its three nodes and scheduler in one process, "
                        "in virtual time, on the in-process bus (supervisor and ECU at their rates, "
                        "one-tick answers, DBC quantization): what `hil run --clock lockstep` must equal")
    p.add_argument("--bands", action="store_true",
                   help="also Table 2 as bands: the reductions over a sub-step shift of the road "
                        "and over bump length 2-3 m (a bumps road; paper-step simulation)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace, cfg: Config) -> int:
    import json

    from hil.cli import UsageError, print_json
    from hil.report.paper import paper_figures, table2, write_csv
    from hil.studies.simulate import run_all, run_case

    names = args.cases or list(cfg.cases)
    unknown = [n for n in names if n not in cfg.cases]
    if unknown:
        raise UsageError(f"unknown case {unknown[0]!r}; known: {', '.join(cfg.cases)}")
    t0 = time.perf_counter()
    if args.bench:
        from hil.studies.mil import run_bench_case
        mode, run_one = f"as the bench, tick {cfg.bench.tick:g} s", run_bench_case
    else:
        mode, run_one = f"dt = {cfg.simulation.dt:g} s", run_case
    print(f"simulating {', '.join(names)} for {cfg.simulation.duration} s, {mode} ...",
          file=sys.stderr)
    results = run_all(cfg, names, run_one)
    print(f"done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    metrics = {n: r.metrics for n, r in results.items()}
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        every = max(1, int(round(1e-4 / cfg.simulation.dt)))
        for name, r in results.items():
            write_csv(out / f"{name}.csv", r.signals, every)
        (out / "config.yaml").write_text(dump(cfg))
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        figs = [] if args.bench else paper_figures(out, results, cfg.road.profile)
        print(f"wrote {len(results)} CSV files and {len(figs)} figures to {out}", file=sys.stderr)
    bands = _bands(args, cfg)
    if args.json:
        print_json(metrics if bands is None else {**metrics, "bands": {b.case: b.as_dict()
                                                                       for b in bands}})
    else:
        print(table2(metrics, cfg.cases))
        if bands is not None:
            from hil.report.paper import table2_bands_text
            print()
            print(table2_bands_text(bands))
    return 0


def _bands(args: argparse.Namespace, cfg: Config) -> list | None:
    if not args.bands:
        return None
    from hil.cli import UsageError
    from hil.studies.table2 import table2_bands
    if args.bench or cfg.road.profile != "bumps":
        raise UsageError("--bands needs the paper-step simulation on a bumps road")
    print("Table 2 bands: road phase and bump length ...", file=sys.stderr)
    return table2_bands(cfg)
