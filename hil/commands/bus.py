"""``hil bus``: ``serve`` says there is no hub to serve and how to join the bench's bus;
``recover`` writes the bus log from the frame record a killed runner left."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.config import Config
from hil.transport.multicast import DEFAULT_GROUP, DEFAULT_PORT

NO_HUB = (
    "there is no hub to serve: the embedded bus is udp_loopback, python-can's "
    "udp_multicast frames on a multicast group of this machine's loopback, with no server process. "
    f"Give every node the same bus, e.g. --bus udp_loopback:{DEFAULT_GROUP}:{DEFAULT_PORT} (hil run "
    "picks a free port per run and prints its spec), and join it with python-can's tools: "
    f"python -m can.logger -i udp_loopback -c {DEFAULT_GROUP} --bus-kwargs port={DEFAULT_PORT}")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("bus", help="the embedded virtual CAN bus")
    bsub = p.add_subparsers(dest="bus_command", required=True, metavar="ACTION")
    s = bsub.add_parser("serve", parents=[common],
                        help="(no hub any more) say how to share and join the embedded bus")
    s.add_argument("--listen", metavar="ADDR", help=argparse.SUPPRESS)
    s.add_argument("--port", type=int, help=argparse.SUPPRESS)
    s.set_defaults(func=run)
    r = bsub.add_parser("recover", parents=[common],
                        help="write the bus log from the frame record a killed hil run left "
                             "(bus.asc.frames, bus.blf.frames)")
    r.add_argument("record", type=Path, help="the frame record, e.g. RUN/bus.asc.frames")
    r.add_argument("log", type=Path, nargs="?",
                   help="the log to write (any python-can format by its suffix; default: the "
                        "record's name without .frames)")
    r.set_defaults(func=recover)


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import UsageError
    raise UsageError(NO_HUB)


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
