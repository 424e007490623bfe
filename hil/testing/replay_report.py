"""The one-file HTML report of `hil replay`: recorded and replayed answers overlaid, divergences
marked, the log's notes and the divergence table."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hil.contract.enums import EcuFault, EcuState  # noqa: E402
from hil.testing.divergence import MAX_LISTED, Answers, Comparison  # noqa: E402
from hil.testing.report import STYLE  # noqa: E402

#: Divergence ticks marked on the figure (the first always, in red).
MARKED = 50


def overlay_png(recorded: Answers, replayed: Answers, comparison: Comparison, tick: float,
                title: str) -> bytes:
    """GAP, STATE and FAULT, F_PZT of the recorded and the replayed answers over bench time,
    each divergence's tick a vertical line (the first one thicker)."""
    fig, axes = plt.subplots(4, 1, figsize=(8, 7), sharex=True,
                             gridspec_kw={"height_ratios": [2, 1, 1, 1.2]})
    panels = (("GAP", 1e6, "GAP [µm]"), ("STATE", 1, "STATE"), ("FAULT", 1, "FAULT"),
              ("F_PZT", 1, "F_PZT [N]"))
    for ax, (sig, scale, label) in zip(axes, panels, strict=True):
        for answers, name, style in ((recorded, "recorded", dict(color="0.55", lw=2.2)),
                                     (replayed, "replayed", dict(color="tab:blue", lw=1.0))):
            k, v = answers.series(sig)
            ax.step(k * tick, v * scale, where="post", label=name, **style)
        ax.set_ylabel(label, fontsize=8)
    for ax, enum in ((axes[1], EcuState), (axes[2], EcuFault)):
        ax.set_yticks([int(s) for s in enum])
        ax.set_yticklabels([s.name.lower() for s in enum], fontsize=6)
    marked = sorted({d.tick for d in comparison.divergences})[:MARKED]
    for i, k in enumerate(marked):
        for ax in axes:
            ax.axvline(k * tick, color="tab:red", lw=1.6 if i == 0 else 0.5, alpha=0.9 if i == 0 else 0.35)
    if comparison.first is not None:
        axes[0].annotate(f"first divergence: tick {comparison.first.tick}, {comparison.first.signal}",
                         (comparison.first.tick * tick, 0.04), xycoords=("data", "axes fraction"),
                         xytext=(3, 0), textcoords="offset points", fontsize=7, color="tab:red",
                         va="bottom", ha="left")
    axes[0].legend(fontsize=7, loc="lower right")
    axes[0].set_title(title, fontsize=9)
    axes[-1].set_xlabel("bench time [s] (TICK x tick)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return buf.getvalue()


def write_replay_html(path: Path, title: str, doc: dict[str, Any], png: bytes | None) -> None:
    """One HTML file (the figure as a data: URI): verdict, first divergence, notes, figure, table."""
    e = html.escape
    cmp = doc["comparison"]
    verdict = "PASS" if doc["passed"] else "FAIL"
    first = cmp["first"]
    head = (f"<p class={verdict}>verdict: <b>{verdict}</b> — {cmp['divergences']} divergences in "
            f"{cmp['ticks_compared']} ticks ({cmp['recorded_answers']} answers recorded, "
            f"{cmp['replayed_answers']} replayed)"
            + (f"; first: <b>{e(first['text'])}</b> ({e(first['signal'])})" if first else "")
            + "</p>")
    props = doc.get("properties")
    if props is not None:
        head += ("<p>properties of the ECU (hil.testing.properties): "
                 + ("all hold" if not props["violations"] else
                    "; ".join(e(v["text"]) for v in props["violations"][:10])) + "</p>")
    notes = "".join(f"<li>{e(n)}</li>" for n in doc["notes"]) or "<li>nothing to note</li>"
    by = "".join(f"<tr><td>{e(k)}</td><td>{v}</td></tr>" for k, v in cmp["by_signal"].items())
    rows = "".join(f"<tr class=FAIL><td>{d['tick']}</td><td>{e(d['signal'])}</td>"
                   f"<td>{e(str(d['recorded']))}</td><td>{e(str(d['replayed']))}</td>"
                   f"<td>{e(d['text'])}</td></tr>" for d in cmp["list"])
    more = (f"<p>{cmp['divergences'] - MAX_LISTED} more not listed</p>"
            if cmp["divergences"] > MAX_LISTED else "")
    img = (f'<img alt="recorded and replayed answers" src="data:image/png;base64,'
           f'{base64.b64encode(png).decode("ascii")}">' if png else "")
    path.write_text(
        f"<!doctype html><html><head><meta charset=utf-8><title>{e(title)}</title>"
        f"<style>{STYLE}</style></head><body><h1>{e(title)}</h1>{head}"
        f"<h2>The log</h2><ul>{notes}</ul>{img}"
        + (f"<h2>Divergences by signal</h2><table><tr><th>signal</th><th>count</th></tr>{by}</table>"
           if by else "")
        + (f"<h2>Divergences</h2><table><tr><th>tick</th><th>signal</th><th>recorded</th>"
           f"<th>replayed</th><th></th></tr>{rows}</table>{more}" if rows else "")
        + "</body></html>", encoding="utf-8")
