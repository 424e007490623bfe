"""``hil sweep``: the map of Table 2 over the track geometry and the open readings of the paper.

For every geometry (bump length L, time between the two bumps, time after the second) the bump
height is scaled so that the passive body RMS is 1.23 mm (the passive car is linear in the road),
then every reading (supervisor.c_update / open_mode / rate_on), Q set and Q scaling runs the
active cases at the paper's step. ``--json`` prints one JSON document (the records) on stdout;
progress goes to stderr.
"""

from __future__ import annotations

import argparse
import sys

from hil.config import Config


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _names(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    from hil.studies.simulate import READINGS

    p = sub.add_parser("sweep", parents=[common],
                       help="map of the Table 2 reductions over track geometry and readings")
    p.add_argument("--length", type=_floats, default=[0.5, 1.0, 2.0, 4.0], metavar="L,..",
                   help="bump lengths [m] (default 0.5,1,2,4)")
    p.add_argument("--spacing", type=_floats, default=[1.25, 2.5], metavar="S,..",
                   help="time from the first bump to the second [s] (default 1.25,2.5)")
    p.add_argument("--tail", type=_floats, default=[1.25, 2.5], metavar="T,..",
                   help="run time after the second bump [s] (default 1.25,2.5)")
    p.add_argument("--reading", type=_names, default=list(READINGS), metavar="R,..",
                   help=f"readings c_update/open_mode/rate_on (default all: {', '.join(READINGS)})")
    p.add_argument("--q-set", type=_names, default=["text", "paper"], metavar="Q,..",
                   help="LQR weightings (default text,paper)")
    p.add_argument("--q-scale", type=_floats, default=[1.0], metavar="K,..",
                   help="factors on every Q weight (default 1)")
    p.set_defaults(func=run)


def _line(r: dict) -> str:
    def case(c: dict) -> str:
        per = "/".join(f"{a:.2f}" for a in c["active_per_obstacle_s"])
        wheel = c["rms_wheel_m"] / r["passive_wheel_m"]
        return f"{c['reduction_pct']:6.1f} % act {per:>9} s wheel x{wheel:.2f}"
    return (f"L {r['length_m']:4g} m  sp {r['spacing_s']:4g} s  tail {r['tail_s']:4g} s  "
            f"H {1e3 * r['height_m']:6.2f} mm  {r['reading']:<13} {r['q_set']:<5} x{r['q_scale']:<5g}| "
            f"active1 {case(r['active1'])} | active2 {case(r['active2'])}")


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import UsageError, print_json
    from hil.studies.simulate import READINGS, sweep

    bad = [r for r in args.reading if r not in READINGS]
    if bad:
        raise UsageError(f"unknown reading {bad[0]!r}; known: {', '.join(READINGS)}")
    bad = [q for q in args.q_set if q not in ("text", "paper")]
    if bad:
        raise UsageError(f"unknown Q set {bad[0]!r}; known: text, paper")
    active = [n for n, c in cfg["cases"].items() if c["mode"] == "active"]
    if sorted(active) != ["active1", "active2"]:
        raise UsageError("hil sweep expects the cases active1 and active2 (and one passive)")
    n = (len(args.length) * len(args.spacing) * len(args.tail) * len(args.reading)
         * len(args.q_set) * len(args.q_scale))
    print(f"hil sweep: {n} combinations x {len(active)} active cases", file=sys.stderr)
    done = [0]

    def progress(rec: dict) -> None:
        done[0] += 1
        print(f"[{done[0]}/{n}] {_line(rec)}", file=sys.stderr if args.json else sys.stdout,
              flush=True)

    records = sweep(cfg, args.length, args.spacing, args.tail, args.reading, args.q_set,
                    args.q_scale, progress)
    if args.json:
        print_json({"passive_target_m": 0.00123, "records": records})
    return 0
