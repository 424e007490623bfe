"""``hil sweep``: any configuration keys, grid / random / Latin hypercube, road seeds, on a local
process pool (default) or a Dask cluster; one CSV row per cell, resumable.

Examples::

    hil sweep --param cases.active2.index=1e-4,1e-3,1e-2 --param supervisor.rate_limit=1e4:6e4 \\
        --levels 5 --seeds 4 --road iso:C@80 --case active2 --out sweep.csv
    hil sweep ... --scheduler tcp://127.0.0.1:8786      # an existing Dask scheduler
    hil sweep ... --scheduler local --workers 2         # a Dask LocalCluster on 127.0.0.1

Progress and failures go to stderr; a failed cell is a row with its error, the others go on
(exit 1 at the end if any failed). ``--json`` prints the rows.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from hil.config import Config


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("sweep", parents=[common],
                       help="sweep configuration keys (grid, random, LHS; seeds) locally or on Dask")
    p.add_argument("--param", action="append", default=[], metavar="KEY=V1,V2|LO:HI[:log]",
                   help="a swept key: listed values or a range (repeatable)")
    p.add_argument("--method", choices=("grid", "random", "lhs"), default="grid",
                   help="how ranges are sampled (default grid)")
    p.add_argument("--levels", type=int, default=3, help="grid: values per range (default 3)")
    p.add_argument("--samples", type=int, default=10, help="random / lhs: points (default 10)")
    p.add_argument("--sample-seed", type=int, default=0, help="random / lhs: seed (default 0)")
    p.add_argument("--seeds", type=int, default=0,
                   help="cross with road.iso8608.seed = 0..N-1 (default: the configured seed)")
    p.add_argument("--case", action="append", dest="cases", metavar="CASE",
                   help="case or law to run in every cell (repeatable; default: the non-passive "
                        "cases of the configuration)")
    p.add_argument("--road", metavar="SPEC", help="road of every cell, as in hil compare")
    p.add_argument("--out", metavar="FILE", default="sweep.csv",
                   help="results CSV; cells already in it are skipped (default sweep.csv)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="local processes, or LocalCluster workers (default: CPU count)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT|local",
                   help="run on Dask distributed instead of the local pool")
    p.add_argument("--metric", default="wk_acc_rms_ms2",
                   help="metric of the figures per swept pair (default wk_acc_rms_ms2)")
    p.set_defaults(func=run)


def _progress(t0: float):
    width = 30

    def show(done: int, total: int, failed: int) -> None:
        full = int(width * done / total) if total else width
        rate = done / max(time.perf_counter() - t0, 1e-9)
        print(f"\r[{'#' * full}{'.' * (width - full)}] {done}/{total} cells, {failed} failed, "
              f"{rate:.1f}/s", end="", file=sys.stderr, flush=True)
    return show


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import UsageError, print_json
    from hil.studies.compare import road_overrides, strategy_cases
    from hil.studies.sweep import cells, parse_param, run_dask, run_local, sweep

    cfg = strategy_cases(cfg)
    params = [parse_param(t) for t in args.param]
    cases = args.cases or [n for n, c in cfg.cases.items() if c.mode != "passive"]
    unknown = [c for c in cases if c not in cfg.cases]
    if unknown:
        raise UsageError(f"unknown case {unknown[0]!r}; known: {', '.join(cfg.cases)}")
    if min(args.levels, args.samples, args.workers) < 1 or args.seeds < 0:
        raise UsageError("--levels, --samples and --workers must be >= 1, --seeds >= 0")
    if args.road:
        from hil.config import override
        cfg = override(cfg, road_overrides(cfg, args.road))
    jobs = cells(params, cases, args.method, args.samples, args.levels, args.seeds,
                 args.sample_seed)
    keys = list(dict.fromkeys(k for over, _ in jobs for k in over))
    if args.scheduler:
        if args.scheduler != "local" and not args.scheduler.startswith("tcp://"):
            raise UsageError("--scheduler: expected tcp://HOST:PORT or local")
        executor = lambda c, j: run_dask(c, j, args.scheduler, args.workers)  # noqa: E731
        where = f"Dask {args.scheduler}"
    else:
        executor = lambda c, j: run_local(c, j, args.workers)  # noqa: E731
        where = f"{args.workers} local process{'es' if args.workers > 1 else ''}"
    out = Path(args.out)
    print(f"hil sweep: {len(jobs)} cells ({', '.join(keys) or 'no keys'}; cases "
          f"{', '.join(cases)}) on {where} -> {out}", file=sys.stderr)
    t0 = time.perf_counter()
    rows = sweep(cfg, jobs, out, keys, executor, _progress(t0))
    wall = time.perf_counter() - t0
    failed = [r for r in rows if r.get("error")]
    print(f"\nhil sweep: {len(rows)} cells in {wall:.1f} s, {len(failed)} failed", file=sys.stderr)
    for r in failed[:10]:
        print(f"  failed: {r['cell']}: {r['error']}", file=sys.stderr)
    if keys:
        from hil.report.paper import sweep_figures
        figs = sweep_figures(out.with_suffix(""), rows, keys, args.metric)
        if figs:
            print(f"wrote {len(figs)} figure(s) next to {out}", file=sys.stderr)
    if args.json:
        print_json({"wall_s": wall, "cells": len(rows), "failed": len(failed), "rows": rows})
    return 1 if failed else 0
