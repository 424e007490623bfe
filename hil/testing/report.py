"""The self-contained HTML report of `hil test`: verdict table and each test's figures inline."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

STYLE = """body{font-family:sans-serif;margin:2em;max-width:70em}table{border-collapse:collapse}
td,th{border:1px solid #ccc;padding:.25em .6em;font-size:90%}.PASS{background:#dfd}
.FAIL{background:#fdd}.SKIP{background:#eee}img{max-width:100%;border:1px solid #ddd}"""


def write_html(path: Path, title: str, outcome: Any, traceability: list[str] | None = None,
               extra: str = "") -> None:
    """One HTML file (figures as data: URIs), readable without a server; ``traceability``: the
    lines naming the device under test, the contract's versions, the bench, date and machine;
    ``extra``: a section of HTML before the tests' (``--baseline``'s comparison)."""
    from hil.testing.requirements import REQUIREMENTS

    e = html.escape
    rows = []
    for c in outcome.checks:
        unit = f" {c['unit']}" if c["unit"] else ""
        m = "—" if c["measured"] is None else f"{c['measured']:.4g}{unit}"
        rows.append(f"<tr class={c['verdict']}><td>{e(c['name'])}</td>"
                    f"<td>{e(REQUIREMENTS.get(c['name'], ''))}</td><td>{e(c['test'])}</td>"
                    f"<td>{e(m)}</td><td>{e(c['op'])} {c['limit']:.4g}{e(unit)}</td>"
                    f"<td>{c['verdict']}</td><td>{e(c.get('note') or '')}</td></tr>")
    sections = []
    for t in outcome.tests:
        imgs = "".join(f'<img alt="{e(t["test"])}" src="data:image/png;base64,{f}">' for f in t["figures"])
        why = f"<p>{e(t['reason'])}</p>" if t["reason"] else ""
        runs = t.get("attempts", [])
        tries = (f"<p>runs: {len(runs)}, attempts {'+'.join(map(str, runs))} (a run the bench could "
                 "not judge is run again)</p>") if any(n > 1 for n in runs) else ""
        sections.append(f"<h3>{e(t['test'])} — {e(t['outcome'])}</h3>{why}{tries}{imgs}")
    verdict = "PASS" if outcome.passed else "FAIL"
    path.write_text(
        f"<!doctype html><html><head><meta charset=utf-8><title>{e(title)}</title>"
        f"<style>{STYLE}</style></head><body><h1>{e(title)}</h1>"
        + "".join(f"<p>{e(line)}</p>" for line in traceability or []) +
        f"<p class={verdict}>verdict: <b>{verdict}</b>, {len(outcome.checks)} checks, "
        f"{outcome.wall_s:.1f} s</p><table><tr><th>requirement</th><th>statement</th><th>test</th>"
        f"<th>measured</th><th>limit</th><th>verdict</th><th>note</th></tr>{''.join(rows)}</table>"
        f"{extra}<h2>Tests</h2>{''.join(sections)}</body></html>", encoding="utf-8")
