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
    p.set_defaults(func=run)


def run(args: argparse.Namespace, cfg: Config) -> int:
    import json

    from hil.cli import UsageError, print_json
    from hil.report import paper_figures, table2, write_csv
    from hil.simulate import run_all

    names = args.cases or list(cfg["cases"])
    unknown = [n for n in names if n not in cfg["cases"]]
    if unknown:
        raise UsageError(f"unknown case {unknown[0]!r}; known: {', '.join(cfg['cases'])}")
    t0 = time.perf_counter()
    print(f"simulating {', '.join(names)} for {cfg['simulation']['duration']} s at "
          f"dt = {cfg['simulation']['dt']:g} s ...", file=sys.stderr)
    results = run_all(cfg, names)
    print(f"done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    metrics = {n: r.metrics for n, r in results.items()}
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        every = max(1, int(round(1e-4 / cfg["simulation"]["dt"])))
        for name, r in results.items():
            write_csv(out / f"{name}.csv", r.signals, every)
        (out / "config.yaml").write_text(dump(cfg))
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        figs = paper_figures(out, results, cfg["road"]["profile"])
        print(f"wrote {len(results)} CSV files and {len(figs)} figures to {out}", file=sys.stderr)
    if args.json:
        print_json(metrics)
    else:
        print(table2(metrics, cfg["cases"]))
    return 0
