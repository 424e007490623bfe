"""``hil bench codec``: the DBC codec per message, the generic path beside the compiled one.

For every message of the DBC, in one run: ``Codec.encode`` (range rule, packing, E2E, the
``can.Message``), ``Codec.decode`` and ``Receiver.update`` (lookup, length, CRC, counter, decode
with the range rule, counts) of a receiver that accepts every frame, each on two codecs built
from the same database: ``Codec(db, compiled=False)`` (cantools' generic encode/decode per frame
and a loop over the limits: the reference) and ``Codec(db)`` (each message compiled once,
:mod:`hil.contract.codegen`). The two are timed in alternation, ``--repeat`` rounds of
``--number`` calls each; a figure is the median round's time per call, warm (in a real-time
bench the first call after a wake-up runs about 3x slower on a VM, both paths alike).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

from hil.config import Config

PATHS = ("generic", "compiled")
OPERATIONS = ("encode", "decode", "update")


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n}: expected at least 1")
    return n


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeat", type=_count, default=15, help="timed rounds per path (median; default 15)")
    p.add_argument("--number", type=_count, default=1000, help="calls per round (default 1000)")


def _workload(codec: Any, name: str) -> dict[str, Callable[[], object]]:
    """The three calls on ``codec`` for message ``name``, with mid-range values."""
    from hil.contract.codec import E2E_SIGNALS, Receiver

    values = {s.name: (s.minimum + s.maximum) / 3 if s.scale != 1 else int(s.minimum)
              for s in codec.message(name).signals if s.name not in E2E_SIGNALS}
    frames = [codec.encode(name, values) for _ in range(15)]   # one per counter value: each new
    receiver = Receiver(codec, [name])
    ring = iter(range(1 << 62))

    def update() -> object:
        return receiver.update(frames[next(ring) % 15], 0.0)

    return {"encode": lambda: codec.encode(name, values), "decode": lambda: codec.decode(frames[0]),
            "update": update}


def _round(fn: Callable[[], object], number: int) -> float:
    t0 = time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - t0) / number * 1e6


def measure(repeat: int, number: int) -> dict[str, dict[str, dict[str, float]]]:
    """``{message: {operation: {"generic": µs, "compiled": µs, "speedup": x}}}``."""
    from hil.contract.codec import Codec, load_database

    db = load_database()
    codecs = {"generic": Codec(db, compiled=False), "compiled": Codec(db)}
    out = {}
    # The transport frames (ISO-TP) carry bytes, not signals: nothing is encoded there.
    for name in [n for n in codecs["compiled"].names if not codecs["compiled"].transport(n)]:
        work = {path: _workload(codec, name) for path, codec in codecs.items()}
        rows = {}
        for op in OPERATIONS:
            times: dict[str, list[float]] = {path: [] for path in PATHS}
            for path in PATHS:                                  # warm up
                _round(work[path][op], max(1, number // 10))
            for _ in range(repeat):
                for path in PATHS:
                    times[path].append(_round(work[path][op], number))
            row = {path: statistics.median(times[path]) for path in PATHS}
            rows[op] = {**row, "speedup": row["generic"] / row["compiled"]}
        out[name] = rows
    return out


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import print_json

    print(f"hil bench codec: median of {args.repeat} rounds of {args.number} calls, generic and "
          f"compiled in alternation", file=sys.stderr)
    table = measure(args.repeat, args.number)
    totals = {op: {path: sum(r[op][path] for r in table.values()) for path in PATHS} for op in OPERATIONS}
    if args.json:
        print_json({"repeat": args.repeat, "number": args.number, "us_per_call": table,
                    "sum_over_messages_us": totals})
        return 0
    head = " ".join(f"{op + ' [µs]':>24}" for op in OPERATIONS)
    print(f"{'message':<22} {head}")
    print(f"{'':<22} " + " ".join(f"{'generic':>8}{'compiled':>9}{'x':>7}" for _ in OPERATIONS))
    for name, rows in [*table.items(), ("(sum)", {op: {**t, "speedup": t["generic"] / t["compiled"]}
                                                  for op, t in totals.items()})]:
        cells = " ".join(f"{r['generic']:8.2f}{r['compiled']:9.2f}{r['speedup']:7.1f}"
                         for r in (rows[op] for op in OPERATIONS))
        print(f"{name:<22} {cells}")
    return 0
