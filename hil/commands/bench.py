"""``hil bench``: benchmarks, not tests — each prints what it measured side by side in one run."""

from __future__ import annotations

import argparse
import importlib

# name -> module in hil.benchmarks defining add_arguments(parser) and run(args, cfg) -> int
BENCHMARKS: dict[str, str] = {
    "sim": "paper-step simulation speed (x real time) beside python-control",
    "latency": "control-loop latency of the bench against a bare ping-pong on the same bus (the floor)",
    "codec": "the DBC codec per message: cantools' generic path beside the compiled one",
    "foreign": "what each bench process absorbs of foreign traffic per kind, in lockstep and real time",
}


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("bench", help="benchmarks (sim, latency, codec, foreign)")
    inner = p.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for name, text in BENCHMARKS.items():
        module = importlib.import_module(f"hil.benchmarks.{name}")
        q = inner.add_parser(name, parents=[common], help=text)
        module.add_arguments(q)
        q.set_defaults(func=module.run)
