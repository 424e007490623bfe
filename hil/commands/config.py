"""``hil config``: print the fully resolved configuration."""

from __future__ import annotations

import argparse

from hil.config import Config, dump
from hil.config_types import as_dict


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("config", parents=[common], help="print the resolved configuration (YAML)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace, cfg: Config) -> int:
    if args.json:
        from hil.cli import print_json
        print_json(as_dict(cfg))
    else:
        print(dump(cfg), end="")
    return 0
