"""The figure of a test bench run: GAP against GAP_REF, the ECU's STATE and FAULT, fault windows."""

from __future__ import annotations

import io
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hil.contract.enums import EcuFault, EcuState  # noqa: E402


def shade_faults(ax: Any, events: list, end: float) -> None:
    """Each injected fault's window as a shaded band, labelled at its start."""
    starts = {}
    for ev in events:
        if ev.edge == "start":
            starts[ev.label] = ev.t
        elif ev.label in starts:
            ax.axvspan(starts.pop(ev.label), ev.t, color="tab:red", alpha=0.15)
    for t0 in starts.values():
        ax.axvspan(t0, end, color="tab:red", alpha=0.15)
    for ev in events:
        if ev.edge == "start":
            ax.annotate(ev.label, (ev.t, 1.0), xycoords=("data", "axes fraction"), fontsize=7,
                        rotation=90, va="top", ha="right", color="tab:red")


def _state_axes(ax: Any, t: Any, state: Any, fault: Any) -> None:
    """STATE on ``ax`` with its labels, FAULT on a twin axis with its own."""
    ax.step(t, state, where="post", color="tab:blue")
    ax.set_yticks([int(s) for s in EcuState])
    ax.set_yticklabels([s.name.lower() for s in EcuState], fontsize=7, color="tab:blue")
    tw = ax.twinx()
    tw.step(t, fault, where="post", color="tab:orange", alpha=0.8)
    tw.set_yticks([int(f) for f in EcuFault])
    tw.set_yticklabels([f.name.lower() for f in EcuFault], fontsize=6, color="tab:orange")


def result_png(result: Any, title: str) -> bytes:
    """A PNG of ``result`` (a :class:`hil.Result`): :func:`result_figure`."""
    fig = result_figure(result, title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return buf.getvalue()


def result_figure(result: Any, title: str) -> Any:
    """The figure of ``result``: GAP and GAP_REF above, STATE and FAULT below, each axes with a
    shaded span per injected fault."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True,
                                   gridspec_kw={"height_ratios": [2, 1]})
    t, gap = result.signal("ECU_STATUS.GAP")
    tr, ref = result.signal("GAP_CMD.GAP_REF")
    ax1.plot(tr, ref * 1e6, lw=1, label="GAP_REF (GAP_CMD)", color="0.5", drawstyle="steps-post")
    ax1.plot(t, gap * 1e6, lw=1.2, label="GAP (ECU_STATUS)")
    ax1.set_ylabel("gap [µm]")
    ax1.legend(fontsize=7, loc="lower right")
    ax1.set_title(title, fontsize=9)
    ts, state = result.signal("ECU_STATUS.STATE")
    _, fault = result.signal("ECU_STATUS.FAULT")
    _state_axes(ax2, ts, state, fault)
    ax2.set_xlabel("bench time [s]")
    for ax in (ax1, ax2):
        shade_faults(ax, result.events, result.duration)
    fig.tight_layout()
    return fig


def ecu_state_png(t: Any, state: Any, fault: Any, path: Any, events: list | None = None) -> None:
    """The ECU's STATE and FAULT over a run (``hil run``'s ``ecu_state.png``)."""
    fig = ecu_state_figure(t, state, fault, events)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def ecu_state_figure(t: Any, state: Any, fault: Any, events: list | None = None) -> Any:
    """The figure of :func:`ecu_state_png`, a shaded span per fault of ``events``."""
    fig, ax = plt.subplots(figsize=(8, 2.6))
    _state_axes(ax, t, state, fault)
    ax.set_xlabel("t [s]")
    ax.set_title("ECU_STATUS.STATE (left) and .FAULT (right)", fontsize=8)
    if events:
        shade_faults(ax, events, float(t[-1]) if len(t) else 0.0)
    fig.tight_layout()
    return fig
