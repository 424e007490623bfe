"""``hil test``: the ECU acceptance suite — verdict table, JUnit XML, one-file HTML report.

The suite (:mod:`hil.testing.suite`) is ordinary pytest tests written with the plugin; this
command runs it through ``pytest.main`` with the plugin's options and collects every
requirement check. ``--defects`` runs it once per seeded defect of the emulated ECU and prints
which requirements caught each (the proof that the tests can fail).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_sim.defects import DEFECT_NAMES
from hil.config import Config


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("test", parents=[common], help="the ECU acceptance suite: requirement verdicts")
    p.add_argument("--ecu", choices=("emulated", "external"), default="emulated")
    p.add_argument("--bus", metavar="SPEC", help="bus spec as in `hil run --bus`")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--rt", action="store_true",
                   help="on a bus (--clock realtime, --bus, --ecu external): the bench's thread and "
                        "the emulated ECU SCHED_FIFO, as `hil run --rt` (warns if refused)")
    p.add_argument("--attempts", type=int, default=None, metavar="N",
                   help="real time: a run the bench could not judge (its own late ticks, the machine "
                        "stalled) is run again, up to N runs in all (default 3); a FAIL never is")
    p.add_argument("--defect", choices=DEFECT_NAMES, help="run against the emulated ECU with this defect")
    p.add_argument("--defects", action="store_true",
                   help="run once per seeded defect: the defect -> requirement table")
    p.add_argument("--out", metavar="DIR", default="test-report",
                   help="folder for junit.xml and report.html (default: test-report)")
    p.add_argument("-k", dest="select", metavar="EXPR", help="pytest -k: run only matching tests")
    p.add_argument("--baseline", metavar="DIR",
                   help="the --out folder of an earlier hil test: each check's measured value against "
                        "its, what moved beyond regression.tolerance_pct reported even where both PASS")
    p.set_defaults(func=run)


@dataclass
class Outcome:
    """One suite run: the requirement checks, per-test outcomes and figures."""

    checks: list[dict] = field(default_factory=list)
    tests: list[dict] = field(default_factory=list)
    wall_s: float = 0.0
    #: the ECU's identification read over UDS by the suite (None: not read)
    identification: dict | None = None

    @property
    def failed_requirements(self) -> list[str]:
        return sorted({c["name"] for c in self.checks if c["verdict"] == "FAIL"})

    @property
    def passed(self) -> bool:
        return not self.failed_requirements and all(t["outcome"] != "failed" for t in self.tests)


class _Collector:
    """A pytest plugin object gathering the reports of one run."""

    def __init__(self) -> None:
        self.outcome = Outcome()

    def pytest_runtest_logreport(self, report: Any) -> None:
        from hil.testing.plugin import attempts, records
        from hil.testing.traceability import IDENTIFICATION_KEY

        for key, value in report.user_properties:
            if key == IDENTIFICATION_KEY:
                self.outcome.identification = json.loads(value)
        if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
            checks, figures = records(report)
            self.outcome.checks.extend({**c, "test": report.nodeid.split("::")[-1]} for c in checks)
            reason = ""
            if report.outcome != "passed":
                lines = str(report.longreprtext).strip().splitlines()
                reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else (
                    lines[-1] if lines else "")
            self.outcome.tests.append({"test": report.nodeid.split("::")[-1], "outcome": report.outcome,
                                       "reason": reason, "attempts": attempts(report),
                                       "figures": figures})


def run_suite(args: argparse.Namespace, defect: str | None, junit: Path | None) -> Outcome:
    import pytest

    from hil.testing import suite

    collector = _Collector()
    argv = [str(Path(suite.__file__).parent), "-q", "-p", "no:cacheprovider", "-c", os.devnull,
            "--rootdir", str(Path(suite.__file__).parent), f"--hil-ecu={args.ecu}",
            f"--hil-clock={args.clock}"]
    argv += [f"--hil-bus={args.bus}"] if args.bus else []
    argv += [f"--hil-defect={defect}"] if defect else []
    argv += ["--hil-rt"] if args.rt else []
    argv += [f"--hil-attempts={args.attempts}"] if args.attempts is not None else []
    argv += [f"--hil-config={args.config}"] if args.config else []
    # no report, no figures: --defects keeps only the verdicts (the PNGs were most of its time);
    # nor pytest's hunt for unraisable exceptions, two full garbage collections of this process's
    # heap per suite run (~0.2 s each time, 11 runs), for warnings nobody reads there
    argv += [f"--junitxml={junit}", f"--hil-log-dir={junit.parent / 'logs'}"] if junit else [
        "--hil-no-figures", "-p", "no:unraisableexception"]
    argv += ["-k", args.select] if args.select else []
    t0 = time.monotonic()
    with contextlib.redirect_stdout(sys.stderr):
        pytest.main(argv, plugins=[collector])
    collector.outcome.wall_s = time.monotonic() - t0
    return collector.outcome


def _junit_properties(path: Path, trace: dict) -> None:
    """The traceability block as properties of every test suite of the JUnit XML (flattened:
    ``ecu.part_number``, ``dbc.version``, ...); a file pytest did not write is left alone."""
    import xml.etree.ElementTree as ET

    if not path.exists():
        return
    flat: dict[str, str] = {}

    def walk(prefix: str, node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(f"{prefix}.{k}" if prefix else k, v)
        else:
            flat[prefix] = str(node)
    walk("", trace)
    tree = ET.parse(path)
    suites = [tree.getroot()] if tree.getroot().tag == "testsuite" else tree.getroot().findall("testsuite")
    for suite in suites:
        props = suite.find("properties")
        if props is None:
            props = ET.Element("properties")
            suite.insert(0, props)
        for k, v in flat.items():
            ET.SubElement(props, "property", name=f"hil.{k}", value=v)
    tree.write(path, encoding="utf-8", xml_declaration=True)


def _tries(test: dict) -> str:
    """The attempts of a test's runs, e.g. ``1`` or ``2+1`` (blank: it made no run of its own)."""
    return "+".join(map(str, test.get("attempts", [])))


def verdict_table(outcome: Outcome) -> str:
    from hil.testing.requirements import REQUIREMENTS

    tries = {t["test"]: _tries(t) for t in outcome.tests}
    rows = [("requirement", "test", "measured", "limit", "verdict", "attempts", "note")]
    for c in outcome.checks:
        m = "—" if c["measured"] is None else f"{c['measured']:.4g}"
        unit = f" {c['unit']}" if c["unit"] else ""
        rows.append((c["name"], c["test"], m + unit, f"{c['op']} {c['limit']:.4g}{unit}", c["verdict"],
                     tries.get(c["test"], ""), c.get("note") or ""))
    checked = {c["test"] for c in outcome.checks}
    for t in outcome.tests:
        if t["outcome"] == "skipped":
            rows.append(("—", t["test"], "skipped", t["reason"][:70], "SKIP", _tries(t), ""))
        elif t["outcome"] == "failed" and t["test"] not in checked:
            rows.append(("—", t["test"], "not judged", t["reason"][:70], "ERROR", _tries(t), ""))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    missing = sorted(set(REQUIREMENTS) - {c["name"] for c in outcome.checks})
    if missing:
        lines.append(f"not measured: {', '.join(missing)}")
    again = sum(n - 1 for t in outcome.tests for n in t.get("attempts", []))
    if again:
        lines.append(f"{again} runs not judged (the bench's late ticks or the machine's stalls) "
                     "were run again: the attempts column")
    return "\n".join(lines)


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import UsageError, print_json
    from hil.testing.report import write_html

    if args.attempts is not None and args.attempts < 1:
        raise UsageError(f"--attempts {args.attempts}: at least 1")
    if args.defect and args.ecu != "emulated":
        raise UsageError("--defect needs --ecu emulated (the defects are seeded in the emulated ECU)")
    if args.ecu == "external" and args.bus is None:
        raise UsageError("--ecu external needs --bus SPEC: the bus the ECU is on")
    if args.bus is not None:
        from hil.transport.connect import parse_spec

        try:
            parse_spec(args.bus)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    baseline = None
    if args.baseline is not None:
        from hil.testing.baseline import BaselineError, load_checks

        if args.defects:
            raise UsageError("--baseline compares one suite run: not with --defects")
        try:
            baseline = load_checks(args.baseline)
        except BaselineError as exc:
            raise UsageError(str(exc)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.defects:
        return _defect_table(args, out)
    outcome = run_suite(args, args.defect, out / "junit.xml")
    from hil.testing.traceability import context, describe

    trace = context(cfg, outcome.identification)
    _junit_properties(out / "junit.xml", trace)
    regression = None
    if baseline is not None:
        from hil.testing import baseline as reg

        regression = reg.compare(baseline, outcome.checks, cfg.regression.tolerance_pct, args.baseline)
        reg.junit_properties(out / "junit.xml", regression)
    title = f"hil test: ECU {args.ecu}{f' (defect {args.defect})' if args.defect else ''}, {args.clock}"
    write_html(out / "report.html", title, outcome, describe(trace),
               extra="" if regression is None else reg.html_section(regression))
    doc = {"passed": outcome.passed, "failed_requirements": outcome.failed_requirements,
           "traceability": trace,
           "wall_s": outcome.wall_s, "checks": outcome.checks,
           "tests": [{k: v for k, v in t.items() if k != "figures"} for t in outcome.tests],
           "junit": str(out / "junit.xml"), "html": str(out / "report.html")}
    if regression is not None:
        doc["regression"] = regression.as_dict()
    (out / "verdicts.json").write_text(json.dumps(doc, indent=2))
    if args.json:
        print_json(doc)
    else:
        print("\n".join(describe(trace)))
        print(verdict_table(outcome))
        unjudged = sum(1 for t in outcome.tests if t["outcome"] == "failed"
                       and t["test"] not in {c["test"] for c in outcome.checks})
        why = [*outcome.failed_requirements, *([f"{unjudged} tests not judged"] if unjudged else [])]
        verdict = "PASS" if outcome.passed else f"FAIL ({', '.join(why)})"
        if regression is not None:
            print("\n".join(regression.lines()))
        print(f"verdict: {verdict}; {len(outcome.checks)} checks in {outcome.wall_s:.1f} s; "
              f"{out / 'junit.xml'}, {out / 'report.html'}")
    if not outcome.checks:
        why = next((t["reason"] for t in outcome.tests if t["reason"]), "no test ran")
        print(f"hil test: nothing was measured: {why}", file=sys.stderr)
        return 1
    return 0 if outcome.passed else 1


def _defect_table(args: argparse.Namespace, out: Path) -> int:
    """Each defect's failures beyond the clean ECU's: a requirement the clean ECU already fails
    catches nothing. Exit 0 only if the clean ECU passes and every defect is caught."""
    from hil.cli import print_json

    print("hil test: the clean ECU ...", file=sys.stderr)
    clean = run_suite(args, None, None)
    rows = {}
    for defect in DEFECT_NAMES:
        print(f"hil test: defect {defect} ...", file=sys.stderr)
        o = run_suite(args, defect, None)
        skipped = [t["reason"] for t in o.tests if t["outcome"] == "skipped"]
        rows[defect] = {"caught_by": sorted(set(o.failed_requirements) - set(clean.failed_requirements)),
                        "wall_s": o.wall_s, "skipped": skipped[0] if skipped and not o.checks else None}
    caught = sum(1 for r in rows.values() if r["caught_by"])
    doc = {"clean_failed": clean.failed_requirements, "clean_wall_s": clean.wall_s, "defects": rows,
           "caught": caught, "total": len(DEFECT_NAMES), "caught_pct": 100.0 * caught / len(DEFECT_NAMES)}
    (out / "defects.json").write_text(json.dumps(doc, indent=2))
    if args.json:
        print_json(doc)
    else:
        width = max(map(len, DEFECT_NAMES))
        print(f"{'defect'.ljust(width)}  requirements that FAIL (and PASS on the clean ECU)")
        print(f"{'(clean)'.ljust(width)}  " + (f"FAILS {', '.join(clean.failed_requirements)}"
                                               if clean.failed_requirements else "all PASS"))
        for d, r in rows.items():
            what = ", ".join(r["caught_by"]) or (f"NOT RUN: {r['skipped']}" if r["skipped"]
                                                 else "NOT CAUGHT")
            print(f"{d.ljust(width)}  {what}")
        print(f"caught {caught} / {len(DEFECT_NAMES)} ({doc['caught_pct']:.0f} %)")
    return 0 if caught == len(DEFECT_NAMES) and not clean.failed_requirements else 1
