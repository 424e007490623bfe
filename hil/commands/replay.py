"""``hil replay SOURCE``: a recorded run's bench side replayed into an ECU, its answers compared.

SOURCE is a ``hil run`` folder or a bus log python-can reads (ASC, BLF, MF4, candump ``-L``,
TRC). The frames the ECU receives are replayed in lockstep — re-protected, TICK rebased
(:mod:`hil.testing.recording`) — into the emulated ECU in this process (``--defect`` seeds one
of its defects) or, with ``--bus``, the ECU on that bus (``--ecu external``: whatever answers
there); the ECU's answers are compared with the recorded ones within the tolerances of the
configuration's ``replay`` section (:mod:`hil.testing.divergence`). Exit 0: no divergence; 1: a
divergence (the first named by tick and signal) or a failed run; 2: bad input. The ECU's
properties (:mod:`hil.testing.properties`, what the fuzzer judges) are reported beside: a log the
fuzzer shrank shows its violation again; they do not make the verdict (the recorded answers do).

A run folder's ``config.yaml`` is the configuration unless ``--config`` is given. ``--defects``
replays into the clean emulated ECU and into each seeded defect: the first divergence of each.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

from firmware_sim.defects import DEFECT_NAMES
from hil.config import Config


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    from hil.transport.connect import add_bus_arguments

    p = sub.add_parser("replay", parents=[common],
                       help="replay a recorded run into an ECU and compare its answers")
    p.add_argument("source", metavar="SOURCE",
                   help="a hil run folder, or a bus log (.asc .blf .mf4 .log (candump -L) .trc)")
    p.add_argument("--ecu", choices=("emulated", "external"), default="emulated",
                   help="external: the ECU on --bus, whatever answers there")
    add_bus_arguments(p)
    p.add_argument("--defect", choices=DEFECT_NAMES, metavar="NAME",
                   help="replay into the emulated ECU with this seeded defect")
    p.add_argument("--defects", action="store_true",
                   help="replay into the clean emulated ECU and into each seeded defect: the table")
    p.add_argument("--e2e", choices=("keep", "fresh"), default="keep",
                   help="keep: each frame fails its CRC or counter as recorded (default); fresh: "
                        "every frame valid (a log protected under other DataIDs)")
    p.add_argument("--out", metavar="DIR", default="replay-report",
                   help="folder for report.html, replay.json and replayed.asc (default: replay-report)")
    p.add_argument("--no-report", action="store_true", help="no HTML report, no replayed log")
    p.set_defaults(func=run)


def _config(args: argparse.Namespace, cfg: Config) -> Config:
    """The run folder's configuration when no --config was given; the bus options applied."""
    from hil.cli import UsageError
    from hil.config import load
    from hil.transport.connect import bus_from_args, parse_spec

    folder = Path(args.source)
    if args.config is None and folder.is_dir() and (folder / "config.yaml").is_file():
        cfg = load(folder / "config.yaml", args.sets)
    try:
        spec, bus = bus_from_args(args, cfg.bus)
        if spec is not None:
            parse_spec(spec)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    args.bus = spec
    return dataclasses.replace(cfg, bus=bus)


def properties(result: Any, cfg: Config) -> dict[str, Any]:
    """The ECU's properties (:mod:`hil.testing.properties`) on the replayed run: what the
    fuzzer judges, here for the reader (a log the fuzzer shrank shows its violation again)."""
    from hil.testing.properties import PROPERTIES, check

    found = check(result.log.frames, result.log.codec, cfg, result.log.messages)
    return {"checked": list(PROPERTIES), "violations": [v.as_dict() for v in found[:50]],
            "violated": sorted({v.prop for v in found})}


def replay_once(recording: Any, cfg: Config, ecu: str, bus: str | None,
                defect: str | None) -> tuple[Any, Any, Any]:
    """``(result, replayed answers, comparison)`` of one replay of ``recording``."""
    from hil.testing.divergence import answers, compare
    from hil.testing.replay import ReplayBench

    bench = ReplayBench(recording, cfg, ecu=ecu, bus=bus, defect=defect)
    result = bench.run()
    replayed = answers(result.log.frames, clock="bench" if bench.in_process else "wall")
    recorded = answers(recording.log.frames, recording.notes.tick_offset)
    return result, replayed, compare(recorded, replayed, cfg.replay, recording.compared_upto)


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import UsageError, print_json
    from hil.contract.codec import Codec, load_database
    from hil.testing.bench import BenchError
    from hil.testing.recording import RecordingError, read

    if args.defect and args.ecu != "emulated":
        raise UsageError("--defect needs --ecu emulated (the defects are seeded in the emulated ECU)")
    if args.defects and (args.ecu != "emulated" or args.defect):
        raise UsageError("--defects replays into the emulated ECU and each of its defects: "
                         "not with --ecu external or --defect")
    cfg = _config(args, cfg)
    if args.ecu == "external" and args.bus is None:
        raise UsageError("--ecu external needs --bus SPEC: the bus the ECU is on")
    try:
        recording = read(args.source, Codec(load_database()), args.e2e)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    print(f"hil replay: {recording.path}: {recording.notes.frames} frames, {recording.n_ticks} ticks"
          f"{f', case {recording.case}' if recording.case else ''}", file=sys.stderr)
    try:
        if args.defects:
            return _defect_table(args, recording, cfg)
        t0 = time.monotonic()
        result, replayed, comparison = replay_once(recording, cfg, args.ecu, args.bus, args.defect)
        wall = time.monotonic() - t0
    except BenchError as exc:
        print(f"hil replay: {exc}", file=sys.stderr)
        return 1
    target = f"ECU {args.ecu}" + (f" (defect {args.defect})" if args.defect else "") + (
        f" on {args.bus}" if args.bus else "")
    doc = {"source": str(recording.path), "ecu": args.ecu, "defect": args.defect, "bus": args.bus,
           "e2e": args.e2e, "passed": comparison.passed, "ticks": recording.n_ticks,
           "case": recording.case, "wall_s": wall, "comparison": comparison.as_dict(),
           "log": recording.notes.as_dict(), "notes": recording.notes.lines(),
           "properties": properties(result, cfg)}
    if not args.no_report:
        doc.update(_write(Path(args.out), doc, recording, replayed, comparison, result, target, cfg))
    if args.json:
        print_json(doc)
    else:
        print(summary(doc, target))
    if not comparison.passed:
        print(f"hil replay: {comparison.first.text} ({comparison.first.signal}); "
              f"{len(comparison.divergences)} divergences", file=sys.stderr)
    return 0 if comparison.passed else 1


def _write(out: Path, doc: dict, recording: Any, replayed: Any, comparison: Any, result: Any,
           target: str, cfg: Config) -> dict[str, str]:
    from hil.testing.divergence import answers
    from hil.testing.replay_report import overlay_png, write_replay_html

    out.mkdir(parents=True, exist_ok=True)
    title = f"hil replay: {recording.path.name} into the {target}"
    recorded = answers(recording.log.frames, recording.notes.tick_offset)
    png = overlay_png(recorded, replayed, comparison, cfg.bench.tick, title)
    files = {"html": str(out / "report.html"), "json": str(out / "replay.json"),
             "replayed_log": str(result.save(out / "replayed"))}
    write_replay_html(out / "report.html", title, doc, png)
    (out / "replay.json").write_text(json.dumps({**doc, **files}, indent=2, default=float))
    return files


def summary(doc: dict, target: str) -> str:
    cmp = doc["comparison"]
    log = doc["log"]
    lines = [f"hil replay: {doc['source']} into the {target}, lockstep",
             f"  log          {log['frames']} frames, {doc['ticks']} ticks; replayed "
             + ", ".join(f"{n} {k}" for k, n in sorted(log["replayed"].items()))]
    lines += [f"  note         {n}" for n in doc["notes"]]
    lines.append(f"  compared     {cmp['ticks_compared']} ticks: {cmp['recorded_answers']} answers "
                 f"recorded, {cmp['replayed_answers']} replayed")
    props = doc.get("properties")
    if props is not None:
        lines.append("  properties   " + ("all hold" if not props["violations"] else
                                          f"{', '.join(props['violated'])} violated; first "
                                          f"{props['violations'][0]['text']}"))
    if cmp["divergences"]:
        lines.append(f"  divergences  {cmp['divergences']}: "
                     + ", ".join(f"{k} {v}" for k, v in cmp["by_signal"].items()))
        lines.append(f"  first        {cmp['first']['text']}")
    verdict = "PASS (0 divergences)" if doc["passed"] else (
        f"FAIL (first divergence at tick {cmp['first']['tick']}, {cmp['first']['signal']})")
    where = f"; {doc['html']}" if "html" in doc else ""
    lines.append(f"verdict: {verdict}; {doc['wall_s']:.2f} s{where}")
    return "\n".join(lines)


def _defect_table(args: argparse.Namespace, recording: Any, cfg: Config) -> int:
    """The clean emulated ECU and each defect: divergences and the first one. Exit 0 if the
    clean ECU gives none (a defect the log does not exercise — a diagnostic one in a log without
    diagnostic requests — gives none either: "not shown")."""
    from hil.cli import print_json

    rows: dict[str, dict] = {}
    for defect in (None, *DEFECT_NAMES):
        t0 = time.monotonic()
        _, _, c = replay_once(recording, cfg, "emulated", args.bus, defect)
        rows[defect or "(clean)"] = {"divergences": len(c.divergences),
                                     "first": None if c.first is None else c.first.as_dict(),
                                     "wall_s": time.monotonic() - t0}
    clean = rows["(clean)"]["divergences"]
    found = sum(1 for k, r in rows.items() if k != "(clean)" and r["divergences"])
    doc = {"source": str(recording.path), "ticks": recording.n_ticks, "defects": rows,
           "found": found, "total": len(DEFECT_NAMES)}
    if args.json:
        print_json(doc)
    else:
        width = max(map(len, rows))
        print(f"{'ECU'.ljust(width)}  divergences  first (tick: signal)")
        for k, r in rows.items():
            first = ("—" if k == "(clean)" else "not shown by this log") if r["first"] is None else (
                f"{r['first']['text']} ({r['first']['signal']})")
            print(f"{k.ljust(width)}  {r['divergences']:11d}  {first}")
        print(f"found {found} / {len(DEFECT_NAMES)} defects; the clean ECU: {clean} divergences")
    return 0 if clean == 0 else 1
