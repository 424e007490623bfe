"""``hil bus serve``: host the embedded virtual bus for nodes on this or other machines."""

from __future__ import annotations

import argparse
import ipaddress
import os
import sys

from hil.config import Config
from hil.transport.hub import LOOPBACK, HubServer, serve


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("bus", help="the embedded virtual CAN bus")
    bsub = p.add_subparsers(dest="bus_command", required=True, metavar="ACTION")
    s = bsub.add_parser("serve", parents=[common],
                        help="host the embedded bus until Ctrl-C / SIGTERM (URL on stderr, or --json)")
    s.add_argument("--listen", metavar="ADDR", default=LOOPBACK,
                   help=f"IPv4 address or host name to bind (default {LOOPBACK}: this machine only)")
    s.add_argument("--port", type=int, default=0, help="TCP port (default 0: a free port)")
    s.set_defaults(func=run)


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import UsageError, print_json
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: must be 0..65535")
    if not _is_loopback(args.listen):
        print(f"hil bus serve: warning: listening on {args.listen}: anyone who can reach it can read "
              "and send frames on this bus", file=sys.stderr)

    def ready(server: HubServer) -> None:
        if args.json:
            print_json({"url": server.url, "pid": os.getpid()})
        print(f"hil bus serve: {server.url} (pid {os.getpid()}); Ctrl-C to stop", file=sys.stderr,
              flush=True)

    try:
        serve(args.listen, args.port, ready)
    except OSError as exc:
        raise UsageError(f"cannot listen on {args.listen}:{args.port}: {exc.strerror or exc}") from None
    print("hil bus serve: stopped", file=sys.stderr)
    return 0
