"""hil: the hardware-in-the-loop bench of the active damper, and its offline studies.

Conventions: ``--json`` prints one JSON document on stdout and nothing else there; progress, logs
and warnings go to stderr. Exit 0 on success, 2 for bad input (usage, configuration), 1 for a
failed run.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
from typing import Any

from hil import __version__
from hil.config import Config, ConfigError, load

EXIT_USAGE = 2

# Each module defines ``register(subparsers, common)`` and sets ``func(args, cfg) -> int``;
# keyed by the sub-commands it registers, so that only the module of the command given is imported.
COMMAND_MODULES = {
    "config": "hil.commands.config",
    "fit": "hil.commands.fit",
    "simulate": "hil.commands.simulate",
    "dbc": "hil.commands.dbc",
    "bus": "hil.commands.bus",
    "plant controller ecu": "hil.commands.nodes",
    "run": "hil.commands.run",
    "tune": "hil.commands.tune",
    "bench": "hil.commands.bench",
    "sweep": "hil.commands.sweep",
    "compare": "hil.commands.compare",
    "test": "hil.commands.test",
    "diag": "hil.commands.diag",
    "replay": "hil.commands.replay",
}


# A node process never reads or writes MF4, yet `import can` imports python-can's MF4 support and
# with it asammdf and pandas, when installed: 0.35 s of CPU at each node's start, three starts per
# `hil run`, all before its first tick. For a node, asammdf is marked absent before python-can
# loads (``None`` in ``sys.modules``: its import raises ImportError), and python-can leaves MF4
# out as it does where asammdf is not installed.
NODE_COMMANDS = ("plant", "controller", "ecu")


class UsageError(Exception):
    """Bad input detected by a command after parsing (exit code 2)."""


class Parser(argparse.ArgumentParser):
    """argparse with its errors on one line: ``hil run: error: ...`` (exit code 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def common_parser() -> argparse.ArgumentParser:
    common = Parser(add_help=False)
    common.add_argument("--config", metavar="FILE", help="YAML file overriding any subset of keys")
    common.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="sets",
                        help="override one key, e.g. --set road.bumps.0.height=0.02 (repeatable)")
    common.add_argument("--json", action="store_true",
                        help="print one JSON document on stdout, nothing else there")
    g = common.add_mutually_exclusive_group()
    g.add_argument("-v", "--verbose", action="store_true", help="more messages on stderr")
    g.add_argument("-q", "--quiet", action="store_true",
                   help="only warnings and errors on stderr (no progress)")
    return common


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole command line, or only ``command``'s part of it (imports its module alone)."""
    parser = Parser(
        prog="hil", description=__doc__.splitlines()[0],
        epilog="`hil COMMAND --help` for a command's options. Exit codes: 0 success, 1 failed run, "
               "2 bad input.")
    parser.add_argument("--version", action="version", version=f"hil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    common = common_parser()
    chosen = [m for names, m in COMMAND_MODULES.items() if command in names.split()]
    for module in chosen or COMMAND_MODULES.values():
        importlib.import_module(module).register(sub, common)
    return parser


def print_json(doc: Any) -> None:
    json.dump(doc, sys.stdout, indent=2, allow_nan=False, default=float)
    sys.stdout.write("\n")
    sys.stdout.flush()


def command_name(args: argparse.Namespace) -> str:
    """``hil run``, ``hil dbc check``, ...: the prefix of the command's messages."""
    parts = [args.command, *(v for k, v in vars(args).items() if k.endswith("_command") and v)]
    return " ".join(["hil", *parts])


def setup_logging(args: argparse.Namespace) -> None:
    """Messages on stderr through stdlib logging: INFO by default, DEBUG with -v, WARNING with -q."""
    level = (logging.DEBUG if getattr(args, "verbose", False)
             else logging.WARNING if getattr(args, "quiet", False) else logging.INFO)
    logger = logging.getLogger("hil")   # the libraries' loggers keep their own (WARNING) level
    logger.handlers = [logging.StreamHandler(sys.stderr)]
    logger.handlers[0].setFormatter(logging.Formatter("%(message)s"))
    logger.setLevel(level)
    logger.propagate = False


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in NODE_COMMANDS and "can" not in sys.modules:
        sys.modules.setdefault("asammdf", None)
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    setup_logging(args)
    name = command_name(args)
    try:
        cfg: Config = load(args.config, args.sets)
        return int(args.func(args, cfg))
    except (ConfigError, UsageError) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - no traceback reaches a user; -v shows it
        logging.getLogger("hil").debug("traceback", exc_info=True)
        print(f"{name}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
