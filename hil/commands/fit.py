"""``hil fit``: refit the direct neural-fuzzy damper model and write its JSON."""

from __future__ import annotations

import argparse
import logging
import sys
import time

from hil.config import Config


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("fit", parents=[common],
                       help="refit the direct damper model to the hydrodynamic reference")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--out", metavar="FILE", default="damper_fit.json",
                   help="where to write the fit (default: damper_fit.json in this folder)")
    g.add_argument("--update-packaged", action="store_true",
                   help="overwrite the packaged model hil/plant/damper_fit.json instead")
    p.set_defaults(func=run)


def _print_report(report: dict) -> None:
    print(f"reference: a = {report['a']:.4g} N s m^2, b = {report['b']:.4g} N s^2")
    print(f"rules per model: {report['rules_per_model']}, check grid {report['grid']}, "
          f"fit {report['fit_seconds']:.2f} s")
    for name in ("bellows_force", "valve_force"):
        e = report[name]
        print(f"{name:14s} RMS {e['rms_pct_of_range']:.2e} %  max {e['max_pct_of_range']:.2e} % "
              f"of range {e['range']:.4g} N (max |error| {e['max_abs']:.3g} N)")
    print(f"coefficient    max relative error {report['coefficient_max_rel_pct']:.3g} % "
          f"({report['coefficient_max_rel_pct_in_c_range']:.3g} % where C in [c_min, c_max])")
    print(f"inverse∘direct max relative error {report['inverse_round_trip_max_rel_pct']:.3g} %")


def run(args: argparse.Namespace, cfg: Config) -> int:
    log = logging.getLogger("hil.fit")
    log.info("hil fit: fitting the direct model to the hydrodynamic reference (takes ~10 s) ...")
    from hil.plant import direct

    start = time.monotonic()
    model = direct.fit_direct_model(cfg.damper)
    try:
        path = direct.save(model, None if args.update_packaged else args.out)
    except OSError as exc:
        print(f"hil fit: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    log.info("hil fit: wrote %s (%.1f s)", path, time.monotonic() - start)
    if args.json:
        from hil.cli import print_json
        print_json({"path": str(path), **model.fit_report()})
    else:
        _print_report(model.fit_report())
    return 0
