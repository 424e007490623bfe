"""``hil bus recover``: the bus log from the frame record a killed runner left."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.config import Config


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("bus", help="the embedded virtual CAN bus")
    bsub = p.add_subparsers(dest="bus_command", required=True, metavar="ACTION")
    r = bsub.add_parser("recover", parents=[common],
                        help="write the bus log from the frame record a killed hil run left "
                             "(bus.asc.frames, bus.blf.frames)")
    r.add_argument("record", type=Path, help="the frame record, e.g. RUN/bus.asc.frames")
    r.add_argument("log", type=Path, nargs="?",
                   help="the log to write (any python-can format by its suffix; default: the "
                        "record's name without .frames)")
    r.set_defaults(func=recover)


def recover(args: argparse.Namespace, cfg: Config) -> int:
    from hil.bench.busrecorder import convert_record
    from hil.cli import UsageError

    record: Path = args.record
    if record.suffix != ".frames":
        raise UsageError(f"{record}: not a frame record (its name ends in .frames)")
    if not record.is_file():
        raise UsageError(f"{record}: no such file")
    log: Path = args.log or record.with_suffix("")
    try:
        n = convert_record(record, log)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        print(f"hil bus recover: cannot write {log}: {exc.strerror}", file=sys.stderr)
        return 1
    print(f"hil bus recover: {n} frames from {record} to {log}", file=sys.stderr)
    return 0
