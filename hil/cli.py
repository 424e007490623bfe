"""The ``hil`` command: one sub-command per module in :mod:`hil.commands`.

Conventions: ``--json`` prints one JSON document on stdout and nothing else there; progress, logs
and warnings go to stderr. Exit 0 on success, 2 for bad input (usage, configuration), 1 for a
failed run.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from typing import Any

from hil import __version__
from hil.config import Config, ConfigError, load

EXIT_USAGE = 2

# Each module defines ``register(subparsers, common)`` and sets ``func(args, cfg) -> int``.
COMMAND_MODULES = [
    "hil.commands.config",
    "hil.commands.fit",
    "hil.commands.simulate",
    "hil.commands.dbc",
    "hil.commands.bus",
    "hil.commands.nodes",
    "hil.commands.run",
    "hil.commands.tune",
    "hil.commands.bench",
    "hil.commands.sweep",
    "hil.commands.compare",
    "hil.commands.test",
]


class UsageError(Exception):
    """Bad input detected by a command after parsing (exit code 2)."""


def common_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="FILE", help="YAML file overriding any subset of keys")
    common.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="sets",
                        help="override one key, e.g. --set road.bumps.0.height=0.02 (repeatable)")
    common.add_argument("--json", action="store_true",
                        help="print one JSON document on stdout, nothing else there")
    return common


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"hil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    common = common_parser()
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub, common)
    return parser


def print_json(doc: Any) -> None:
    json.dump(doc, sys.stdout, indent=2, allow_nan=False, default=float)
    sys.stdout.write("\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg: Config = load(args.config, args.sets)
        return int(args.func(args, cfg))
    except (ConfigError, UsageError) as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
