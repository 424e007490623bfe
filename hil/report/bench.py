"""The end-of-run summary and figures of a bench run (``hil run``); injected faults are lines of
the summary and shaded spans of the figures (signals.png, ecu_state.png)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

WIDTH = 100


def _pct(d: dict | None, unit: str = "µs", digits: int = 0) -> str:
    if not d or d.get("p50") is None:
        return "-"
    return (f"p50 {d['p50']:.{digits}f}  p99 {d['p99']:.{digits}f}  max {d['max']:.{digits}f} "
            f"{unit}")


def _mm(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e3:.4f} mm"


def _cycle_lines(m: dict) -> list[str]:
    """Messages whose cycle times broke the rule (one line each), or one line saying none did."""
    cycles = m.get("cycle_times") or {}
    bad = {n: c for n, c in cycles.items() if c.get("violations", {}).get("total")}
    if not cycles:
        return []
    if not bad:
        return [f"  cycle times    all {len(cycles)} messages within 0.5-1.5 x their DBC cycle"]
    lines = ["  cycle times    (period outside 0.5-1.5 x the DBC cycle)"]
    for name, c in bad.items():
        v, p = c["violations"], c["period_ms"]
        lines.append(f"    {name:<20} {c['cycle_ms']:4g} ms: {v['total']} of {c['n'] - 1} periods "
                     f"({v['slow']} long, {v['fast']} short), longest {p['max']:.1f} ms")
    return lines


def _check_lines(m: dict) -> list[str]:
    """One line per check of the verdict: ok or FAIL, measured against its limit."""
    lines = []
    for c in (m.get("verdict") or {}).get("checks", []):
        unit = f" {c['unit']}" if c.get("unit") else ""
        measured = "-" if c["measured"] is None else f"{c['measured']:.4g}{unit}"
        lines.append(f"  {'ok  ' if c['verdict'] == 'PASS' else 'FAIL'}  {c['name']}: {measured} "
                     f"(limit {c['op']} {c['limit']:.4g}{unit})")
    return lines


def _ecu_line(m: dict) -> list[str]:
    ecu = m.get("ecu_state")
    if not ecu:
        return []
    seq = ecu["state_sequence"]
    trace = " -> ".join(seq[:6]) + (f" ... ({len(seq) - 1} changes)" if len(seq) > 6 else "")
    return [f"  ECU state      {trace or '-'}; {len(ecu['safe_entries'])} SAFE entries, "
            f"{ecu['time_in_safe_s']:.3f} s in SAFE"]


def _foreign_lines(m: dict) -> list[str]:
    """Foreign traffic, as the runner read it (one line per kind seen), and what each process
    refused of it; nothing without any."""
    from hil.bench.foreign import KINDS, LABELS, present

    foreign = m.get("foreign")
    if not present(foreign):
        return []
    lines = [f"  foreign        {foreign[k]['count']} {LABELS[k]}, peak {foreign[k]['peak_per_s']:.0f}/s"
             for k in KINDS if foreign[k]["count"]]
    refused = {p: c.get("rejected") for p, c in (m.get("bus_counts") or {}).items()
               if c.get("rejected") is not None}
    if any(refused.values()):
        lines.append("                 refused by " + ", ".join(f"{p} {n}" for p, n in refused.items()))
    return lines


def _fault_lines(m: dict) -> list[str]:
    """One line per injected fault: its window and the ECU's reaction."""
    reactions = {r["fault"]: r for r in m.get("fault_reactions") or []}
    lines = []
    for w in m.get("faults") or []:
        if w["start_s"] is None:
            lines.append(f"  fault          {w['label']}: never started (after the run's end)")
            continue
        r = reactions.get(w["label"], {})
        safe = "" if r.get("safe_after_ms") is None else f", SAFE +{r['safe_after_ms']:.3g} ms"
        left = "" if r.get("left_safe_after_ms") is None else f", left +{r['left_safe_after_ms']:.3g} ms"
        expect = " (SAFE expected)" if w["expects_safe"] else ""
        lines.append(f"  fault          {w['label']} ({w['transmitter'].lower()}) "
                     f"{w['start_s']:.4g}-{w['end_s']:.4g} s{safe}{left}{expect}")
    return lines


def fault_events(windows: list[dict]) -> list:
    """The fault windows of a run's metrics as start / end edges (for the figures' shading)."""
    from hil.bench.faults import FaultEvent

    events = []
    for w in windows:
        if w["start_s"] is not None:
            events.append(FaultEvent(w["start_s"], "start", w["label"], w["kind"]))
            if w["ended"]:
                events.append(FaultEvent(w["end_s"], "end", w["label"], w["kind"]))
    return sorted(events, key=lambda e: e.t)


def bench_summary(m: dict) -> str:
    """The end-of-run summary of ``hil run``: the verdict first, every line within 100 columns."""
    simulated = m.get("simulated_s", m["duration_s"])
    st = m.get("tick_stalls") or {}
    late = "-" if m.get("late_ticks") is None else (
        f"{m['late_ticks']} ({100 * (m.get('late_fraction') or 0):.1f} %)")
    stalls = "" if st.get("stalls") is None else (
        f", {st['late_after_stall']} of them after {st['stalls']} stalls")
    diff = m.get("rms_body_diff_pct")
    lines = [
        f"{m['verdict']['verdict']}  {m['case']}, {m['clock']} clock, {simulated:g} of {m['duration_s']:g} s "
        f"simulated in {m['wall_s']:.1f} s",
        f"  result         {m['exit_reason']}",
        *_check_lines(m),
        f"  ticks          {m['ticks']} run, {m['ticks_recorded']} recorded, late {late}{stalls}",
        f"  missed answers {m['answer_timeouts']} ticks without, {m['stale_status']} with an older one",
        f"  frames         {m['frames_logged']} logged, {m['frames_lost']} lost, "
        f"{m['e2e_errors']} E2E errors",
        f"  tick lateness  {_pct(m.get('tick_lateness_us'))}",
        f"  loop latency   {_pct(m.get('loop_latency_us'))} (PLANT_STATE sent -> ECU_STATUS back)",
        *_cycle_lines(m),
        f"  body RMS       {_mm(m.get('rms_body_m'))} (single-process simulation "
        f"{_mm(m.get('mil_rms_body_m'))}" + ("" if diff is None else f", {diff:+.4f} %") + ")",
        f"  valve active   {m['valve_active_s']:.3f} s",
        *_ecu_line(m),
        *_fault_lines(m),
        *_foreign_lines(m),
        f"  bus            {m['bus']} (ECU {m['ecu']}, plant {m.get('plant', 'process')}, "
        f"controller {m.get('controller', 'process')})",
        f"  run folder     {m['out']}",
    ]
    return "\n".join(line if len(line) <= WIDTH else line[:WIDTH - 1] + "…" for line in lines)


def bench_figures(out: Path, sig: dict[str, np.ndarray], metrics: dict, log: Path) -> list[Path]:
    """Signals of a bench run, and the histogram of its timing."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = signals_figure(sig, metrics)
    paths = [out / "signals.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)
    samples = out / "plant.npz"
    if samples.exists():
        data = np.load(samples)
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
        for ax, key, title in ((axes[0], "lateness_us", "tick lateness"),
                               (axes[1], "loop_latency_us", "loop latency (plant → ECU → plant)")):
            v = data[key] if key in data else np.empty(0)
            if v.size:
                ax.hist(np.clip(v, 0, None), bins=60, log=True)
            ax.set(xlabel="µs", ylabel="ticks", title=title)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        paths.append(out / "timing_histogram.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    if log.exists() and metrics.get("cycle_times"):
        paths.append(cycle_figure(log, out / "cycle_times.png"))
    return paths


def signals_figure(sig: dict[str, np.ndarray], metrics: dict) -> Any:
    """``signals.png``: body and wheel, GAP and GAP_REF, C_opt, each axes with a shaded span
    per injected fault of ``metrics``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    axes[0].plot(sig["t"], sig["ys"] * 1e3, label="body")
    axes[0].plot(sig["t"], sig["yr"] * 1e3, label="wheel", alpha=0.7)
    axes[0].set(ylabel="displacement [mm]", title=f"Bench run {metrics['case']} ({metrics['clock']})")
    axes[1].plot(sig["t"], sig["gap_ref"] * 1e6, label="GAP_ref")
    axes[1].plot(sig["t"], sig["gap"] * 1e6, label="GAP", alpha=0.8)
    axes[1].set(ylabel="GAP [µm]")
    axes[2].plot(sig["t"], sig["c_opt"], label="C_opt")
    axes[2].set(ylabel="C_opt [Ns/m]", xlabel="time [s]")
    events = fault_events(metrics.get("faults") or [])
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right")
        if events:
            from hil.testing.figures import shade_faults

            shade_faults(ax, events, float(sig["t"][-1]) if sig["t"].size else 0.0)
    fig.tight_layout()
    return fig


def cycle_figure(log: Path, path: Path) -> Path:
    """Histogram of period / DBC cycle time of every cyclic message in a bus log, with the
    violation limits of :mod:`hil.bench.cycle`."""
    import matplotlib
    matplotlib.use("Agg")
    import can
    import matplotlib.pyplot as plt

    from hil.bench.cycle import FAST, SLOW, timestamps_by_message
    from hil.contract.codec import Codec, load_database

    codec = Codec(load_database())
    times = timestamps_by_message(can.LogReader(str(log)), codec)
    fig, ax = plt.subplots(figsize=(9, 4))
    bins = np.linspace(0.0, 3.0, 121)
    for name, t in sorted(times.items()):
        cycle = codec.cycle_time(name)
        if not cycle or t.size < 2:
            continue
        ratio = np.clip(np.diff(t) / cycle, 0.0, 3.0)
        ax.hist(ratio, bins=bins, histtype="step", log=True, label=f"{name} ({cycle * 1e3:g} ms)")
    for limit in (FAST, SLOW):
        ax.axvline(limit, color="red", ls="--", lw=1)
    ax.set(xlabel="period / DBC cycle time (clipped at 3; red: violation limits)", ylabel="periods",
           title="Cycle times of the bus log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
