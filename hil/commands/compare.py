"""``hil compare``: every strategy on every road, a table of the ride metrics and the figure of
comfort against road holding with each road's Pareto front."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hil.config import Config

COLUMNS = (("body_rms_m", "body RMS [mm]", 1e3), ("wk_acc_rms_ms2", "W_k acc [m/s2]", 1.0),
           ("tyre_load_rms_rel", "tyre load [%]", 100.0), ("travel_rms_m", "travel RMS [mm]", 1e3),
           ("travel_peak_m", "travel peak [mm]", 1e3), ("valve_active_pct", "active [%]", 1.0),
           ("gap_travel_mm_per_s", "GAP [mm/s]", 1.0))


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    from hil.studies.compare import DEFAULT_ROADS
    p = sub.add_parser("compare", parents=[common],
                       help="strategies x roads: ride metrics table and comfort vs road holding")
    p.add_argument("--road", action="append", dest="roads", metavar="SPEC",
                   help=f"iso:CLASS@KMH, csv:PATH@KMH or bumps (repeatable; default: "
                        f"{' '.join(DEFAULT_ROADS)})")
    p.add_argument("--strategy", action="append", dest="cases", metavar="CASE",
                   help="a case of the configuration or a law name (repeatable; default: the "
                        "configured cases and every law)")
    p.add_argument("--out", metavar="DIR", help="write compare.csv and compare.png")
    p.set_defaults(func=run)


def table(rows: list) -> str:
    """The rows as aligned text, one block per road, the Pareto front marked with *."""
    from hil.studies.compare import pareto_front
    head = f"{'road':<10} {'strategy':<14} " + " ".join(f"{c[1]:>16}" for c in COLUMNS) + "  front"
    lines = [head, "-" * len(head)]
    for road in dict.fromkeys(r.road for r in rows):
        block = [r for r in rows if r.road == road]
        front = set(pareto_front([(r.metrics["wk_acc_rms_ms2"], r.metrics["tyre_load_rms_rel"])
                                  for r in block]))
        for i, r in enumerate(block):
            lines.append(f"{road:<10} {r.case:<14} "
                         + " ".join(f"{r.metrics[k] * s:16.4g}" for k, _, s in COLUMNS)
                         + ("  *" if i in front else ""))
    return "\n".join(lines)


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import UsageError, print_json
    from hil.studies.compare import DEFAULT_ROADS, compare, road_overrides, strategy_cases

    cfg = strategy_cases(cfg)
    roads = args.roads or list(DEFAULT_ROADS)
    for road in roads:
        road_overrides(cfg, road)        # a bad spec is a usage error before any run
    cases = args.cases or list(cfg.cases)
    unknown = [c for c in cases if c not in cfg.cases]
    if unknown:
        raise UsageError(f"unknown strategy {unknown[0]!r}; known: {', '.join(cfg.cases)}")
    n = len(roads) * len(cases)
    done = [0]
    t0 = time.perf_counter()

    def progress(row) -> None:
        done[0] += 1
        print(f"\r[{done[0]}/{n}] {row.road} {row.case}        ", end="", file=sys.stderr,
              flush=True)

    rows = compare(cfg, roads, cases, progress)
    print(f"\rhil compare: {n} runs in {time.perf_counter() - t0:.1f} s" + " " * 20,
          file=sys.stderr)
    if args.out:
        from hil.report.paper import compare_figure, write_rows
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_rows(out / "compare.csv", [{"road": r.road, "strategy": r.case, "mode": r.mode,
                                          **r.metrics} for r in rows])
        compare_figure(out / "compare.png", rows)
        print(f"wrote {out / 'compare.csv'} and {out / 'compare.png'}", file=sys.stderr)
    if args.json:
        print_json([{"road": r.road, "strategy": r.case, "mode": r.mode, **r.metrics}
                    for r in rows])
    else:
        print(table(rows))
    return 0
