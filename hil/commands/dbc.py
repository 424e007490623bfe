"""``hil dbc check``: the DBC against the bus budget, the E2E rule and the ranges the bench needs."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import cantools
from cantools.database import Database

from hil.config import Config
from hil.contract import diag_icd
from hil.contract.busload import bus_load, required_ranges
from hil.contract.codec import Codec, is_protected, load_database
from hil.contract.diagnostics import load_description
from hil.contract.icd import render, splice

ICD_FILE = Path("docs") / "ecu_interface.md"


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("dbc", help="inspect the DBC (the bus contract)")
    dsub = p.add_subparsers(dest="dbc_command", required=True, metavar="ACTION")
    c = dsub.add_parser("check", parents=[common],
                        help="bus load, E2E protection and signal ranges; exit 1 on a problem")
    c.add_argument("--dbc", metavar="FILE", help="DBC file (default: dbc/active_damper.dbc)")
    c.set_defaults(func=run)
    d = dsub.add_parser("doc", parents=[common],
                        help="write the DBC's frame and signal tables and the diagnostic tables "
                             "(hil/contract/diagnostics.yaml) into the ECU interface document")
    d.add_argument("--out", metavar="FILE", default=str(ICD_FILE),
                   help=f"the document (default: {ICD_FILE}); its generated section is replaced")
    d.add_argument("--check", action="store_true",
                   help="write nothing; exit 1 if the document's tables differ from the DBC")
    d.set_defaults(func=run_doc)


def check(db: Database, cfg: Config) -> dict[str, Any]:
    """The load report plus ``problems`` (empty when the DBC fits the configured bench)."""
    report = bus_load(db, cfg.bus)
    problems = list(report.pop("errors"))
    if report["total"] > cfg.bus.max_load:
        problems.append(f"worst-case bus load {report['total']:.1%} exceeds bus.max_load "
                        f"{cfg.bus.max_load:.0%}")
    codec = Codec(db)
    data_ids: dict[int, str] = {}
    for m in db.messages:
        if not m.cycle_time:
            continue
        data_id = codec.data_id(m.name)
        if not is_protected(m):
            problems.append(f"{m.name}: cyclic frame without E2E_CRC (byte 0) and E2E_COUNTER "
                            "(low nibble of byte 1)")
        elif not data_id:
            problems.append(f"{m.name}: no E2EDataID attribute")
        elif data_id in data_ids:
            problems.append(f"{m.name}: E2EDataID {data_id} already used by {data_ids[data_id]}")
        else:
            data_ids[data_id] = m.name
    ranges = []
    for (msg, sig), (lo, hi) in required_ranges(cfg).items():
        try:
            signal = db.get_message_by_name(msg).get_signal_by_name(sig)
        except KeyError:
            problems.append(f"{msg}.{sig}: missing from the DBC")
            continue
        ok = signal.minimum <= lo and signal.maximum >= hi
        ranges.append({"signal": f"{msg}.{sig}", "required": [lo, hi],
                       "dbc": [signal.minimum, signal.maximum], "ok": ok})
        if not ok:
            problems.append(f"{msg}.{sig}: DBC range [{signal.minimum:g}, {signal.maximum:g}] does "
                            f"not cover the required [{lo:g}, {hi:g}]")
    return {**report, "max_load": cfg.bus.max_load, "ranges": ranges, "problems": problems}


def _print_text(doc: dict[str, Any]) -> None:
    fd = f"CAN FD {doc['bitrate'] / 1e6:g}/{doc['data_bitrate'] / 1e6:g} Mbit/s" if doc["fd"] \
        else f"classic CAN {doc['bitrate'] / 1e6:g} Mbit/s"
    print(f"{'message':<22} {'id':>5} {'len':>3} {'cycle':>7} {'frame':>9} {'load':>7}  senders -> receivers")
    for m in doc["messages"]:
        frame = "n/a" if m["frame_us"] is None else f"{m['frame_us']:.1f}us"
        every = f"{'>=' if m['event'] else ''}{m['cycle_ms']}ms"
        print(f"{m['name']:<22} {m['id']:#5x} {m['length']:>3} {every:>7} {frame:>9} "
              f"{m['load']:>7.2%}  {','.join(m['senders'])} -> {','.join(m['receivers'])}")
    if any(m["event"] and m["cycle_ms"] for m in doc["messages"]):
        print("(>=: an event message at its smallest gap, GenMsgDelayTime: the diagnostic frames)")
    print(f"total worst-case load {doc['total']:.2%} on {fd} (limit {doc['max_load']:.0%})")
    for p in doc["problems"]:
        print(f"problem: {p}")
    print("dbc check: " + ("ok" if not doc["problems"] else f"{len(doc['problems'])} problem(s)"))


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import UsageError, print_json
    try:
        db = load_database(args.dbc)
    except (OSError, cantools.database.Error) as exc:
        raise UsageError(f"cannot load DBC: {exc}") from None
    for m in db.messages:   # the range rule of the codec needs both limits of every signal
        for sig in m.signals:
            if sig.minimum is None or sig.maximum is None:
                raise UsageError(f"{m.name}.{sig.name}: no [minimum|maximum] in the DBC "
                                 "(every signal needs its limits)")
    doc = check(db, cfg)
    if args.json:
        print_json(doc)
    else:
        _print_text(doc)
    return 1 if doc["problems"] else 0


def run_doc(args: argparse.Namespace, cfg: Config) -> int:
    """``hil dbc doc``: regenerate (or, with ``--check``, compare) the document's DBC tables."""
    from hil.cli import UsageError, print_json
    path = Path(args.out)
    try:
        text = path.read_text(encoding="utf-8")
        updated = splice(text, render(load_database()))
        updated = splice(updated, diag_icd.render(load_description()), diag_icd.BEGIN, diag_icd.END)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UsageError(f"{path}: {exc}") from None
    current = updated == text
    if not args.check and not current:
        try:
            path.write_text(updated, encoding="utf-8")
        except OSError as exc:
            raise UsageError(f"cannot write {path}: {exc}") from None
    verdict = "up to date" if current else ("out of date" if args.check else "updated")
    if args.json:
        print_json({"file": str(path), "up_to_date": current, "written": not args.check and not current})
    else:
        print(f"{path}: {verdict}")
    return 1 if args.check and not current else 0
