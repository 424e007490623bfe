"""``hil bus serve``: there is no hub to serve — it says so, and how to join the bench's bus."""

from __future__ import annotations

import argparse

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


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import UsageError
    raise UsageError(NO_HUB)
