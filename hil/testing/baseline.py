"""`hil test --baseline DIR`: each check's measured value against the same check of a baseline run.

A baseline is the folder of an earlier `hil test --out DIR` (its ``verdicts.json``). Checks are
matched by test, requirement and unit, in the order each test made them (a test that checks one
requirement twice, with the same unit, is matched occurrence by occurrence). A value *moved* when
it differs from the baseline's by more than ``regression.tolerance_pct`` of the larger of the two
— reported whatever the verdicts, so a change that still PASSes shows ("ECU-M02 settling
1.1 → 1.6 ms"); a check measured in one run and not in the other moved too. Checks only one run
made are listed apart (a suite of another version).
"""

from __future__ import annotations

import html
import json
import math
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

VERDICTS = "verdicts.json"


class BaselineError(ValueError):
    """A baseline that cannot be read; says why."""


def load_checks(source: str | Path) -> list[dict[str, Any]]:
    """The checks of a `hil test` report folder (or of its ``verdicts.json``)."""
    path = Path(source)
    path = path / VERDICTS if path.is_dir() else path
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        checks = doc["checks"]
        if not isinstance(checks, list):
            raise TypeError("checks is not a list")
        return checks
    except OSError as exc:
        raise BaselineError(f"--baseline {source}: cannot read {path} ({exc.strerror or exc}); give "
                            "the --out folder of an earlier hil test") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise BaselineError(f"--baseline {source}: {path} is not a hil test verdicts file ({exc})") from None


def _keys(checks: list[dict[str, Any]]) -> dict[tuple, dict[str, Any]]:
    seen: Counter[tuple] = Counter()
    out = {}
    for c in checks:
        base = (c.get("test", ""), c["name"], c.get("unit", ""))
        out[(*base, seen[base])] = c
        seen[base] += 1
    return out


def show(value: float | None, unit: str) -> str:
    """A measured value for a reader: seconds below one in ms."""
    if value is None:
        return "not measured"
    if unit == "s" and abs(value) < 1.0:
        return f"{value * 1e3:.3g} ms"
    return f"{value:.4g}{f' {unit}' if unit else ''}"


@dataclass
class Move:
    test: str
    name: str
    unit: str
    baseline: float | None
    measured: float | None
    change_pct: float | None      # of the larger of the two; None: one side not measured
    verdicts: tuple[str, str]     # (baseline's, this run's)
    note: str = ""

    @property
    def text(self) -> str:
        """``ECU-M02 1.1 → 1.6 ms (+45 %, PASS → PASS, test_tracks_gap_ref_step)``."""
        change = "" if self.change_pct is None else f"{self.change_pct:+.0f} %, "
        return (f"{self.name} {show(self.baseline, self.unit)} → {show(self.measured, self.unit)} "
                f"({change}{self.verdicts[0]} → {self.verdicts[1]}, {self.test})")

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "text": self.text}


@dataclass
class Regression:
    """This run against the baseline: the values that moved, and what could not be matched."""

    baseline: str
    tolerance_pct: float
    compared: int
    moved: list[Move] = field(default_factory=list)
    only_baseline: list[str] = field(default_factory=list)
    only_now: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"baseline": self.baseline, "tolerance_pct": self.tolerance_pct,
                "compared": self.compared, "moved": [m.as_dict() for m in self.moved],
                "only_baseline": self.only_baseline, "only_now": self.only_now}

    def lines(self) -> list[str]:
        head = (f"against the baseline {self.baseline}: {len(self.moved)} of {self.compared} "
                f"measured values moved more than {self.tolerance_pct:g} %")
        out = [head] + [f"  moved  {m.text}" for m in self.moved]
        if self.only_baseline:
            out.append(f"  only in the baseline: {', '.join(self.only_baseline)}")
        if self.only_now:
            out.append(f"  only in this run: {', '.join(self.only_now)}")
        return out


def _moved(a: float | None, b: float | None, tolerance_pct: float) -> tuple[bool, float | None]:
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)):
        return (a is None) != (b is None), None
    scale = max(abs(a), abs(b))
    change = 0.0 if scale == 0 else 100.0 * (b - a) / scale
    return abs(change) > tolerance_pct, change


def compare(baseline: list[dict[str, Any]], checks: list[dict[str, Any]], tolerance_pct: float,
            name: str = "") -> Regression:
    """The :class:`Regression` of ``checks`` (this run's) against ``baseline``'s."""
    old, new = _keys(baseline), _keys(checks)
    both = [k for k in new if k in old]
    reg = Regression(name, tolerance_pct, len(both),
                     only_baseline=[f"{k[1]} ({k[0]})" for k in old if k not in new],
                     only_now=[f"{k[1]} ({k[0]})" for k in new if k not in old])
    for k in both:
        a, b = old[k], new[k]
        moved, change = _moved(a.get("measured"), b.get("measured"), tolerance_pct)
        if moved:
            reg.moved.append(Move(k[0], k[1], k[2], a.get("measured"), b.get("measured"), change,
                                  (a.get("verdict", "?"), b.get("verdict", "?")), b.get("note") or ""))
    return reg


def junit_properties(path: Path, reg: Regression) -> None:
    """Each moved value as a property ``hil_moved`` of its test case in the JUnit XML, and the
    comparison's figures as properties of each test suite (``hil.baseline.*``)."""
    import xml.etree.ElementTree as ET

    if not path.exists():
        return
    tree = ET.parse(path)
    root = tree.getroot()
    suites = [root] if root.tag == "testsuite" else root.findall("testsuite")
    by_test: dict[str, list[Move]] = {}
    for m in reg.moved:
        by_test.setdefault(m.test, []).append(m)
    for suite in suites:
        props = suite.find("properties")
        if props is None:
            props = ET.Element("properties")
            suite.insert(0, props)
        for key, value in (("baseline", reg.baseline), ("baseline.tolerance_pct", reg.tolerance_pct),
                           ("baseline.compared", reg.compared), ("baseline.moved", len(reg.moved))):
            ET.SubElement(props, "property", name=f"hil.{key}", value=str(value))
        for case in suite.iter("testcase"):
            moves = by_test.get(case.get("name", ""), [])
            if not moves:
                continue
            cprops = case.find("properties")
            if cprops is None:
                cprops = ET.Element("properties")
                case.insert(0, cprops)
            for m in moves:
                ET.SubElement(cprops, "property", name="hil_moved", value=m.text)
    tree.write(path, encoding="utf-8", xml_declaration=True)


def html_section(reg: Regression) -> str:
    """The comparison as an HTML section for the `hil test` report."""
    e = html.escape
    rows = "".join(f"<tr><td>{e(m.name)}</td><td>{e(m.test)}</td><td>{e(show(m.baseline, m.unit))}</td>"
                   f"<td>{e(show(m.measured, m.unit))}</td><td>"
                   f"{'—' if m.change_pct is None else f'{m.change_pct:+.0f} %'}</td>"
                   f"<td class={m.verdicts[0]}>{m.verdicts[0]}</td><td class={m.verdicts[1]}>"
                   f"{m.verdicts[1]}</td></tr>" for m in reg.moved)
    table = (f"<table><tr><th>requirement</th><th>test</th><th>baseline</th><th>this run</th>"
             f"<th>change</th><th>baseline verdict</th><th>verdict</th></tr>{rows}</table>"
             if rows else "<p>no value moved</p>")
    apart = "".join(f"<p>{e(t)}: {e(', '.join(v))}</p>" for t, v in (
        ("only in the baseline", reg.only_baseline), ("only in this run", reg.only_now)) if v)
    return (f"<h2>Against the baseline</h2><p>{e(reg.baseline)}: {len(reg.moved)} of {reg.compared} "
            f"measured values moved more than {reg.tolerance_pct:g} % (of the larger of the two)"
            f"</p>{table}{apart}")


__all__ = ["BaselineError", "Move", "Regression", "compare", "html_section", "junit_properties",
           "load_checks", "show"]
