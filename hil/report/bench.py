"""The end-of-run summary and figures of a bench run (``hil run``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pct(d: dict | None, unit: str = "µs", digits: int = 0) -> str:
    if not d or d.get("p50") is None:
        return "-"
    return f"p50 {d['p50']:.{digits}f} / p99 {d['p99']:.{digits}f} / max {d['max']:.{digits}f} {unit}"


def _late_pct(m: dict) -> str:
    frac = m.get("late_fraction")
    if frac is None:
        return ""
    st = m.get("tick_stalls") or {}
    if st.get("stalls") is None:
        return f"  ({100 * frac:.1f} % of ticks late)"
    return (f"  ({100 * frac:.1f} % of ticks late: {st['late_after_stall']} catching up after "
            f"{st['stalls']} stalls, max {st['stall_ms_max']:.0f} ms / total {st['stall_ms_total']:.0f} ms; "
            f"{st['late_other']} other)")


def _cycle_lines(m: dict) -> list[str]:
    """One line per message: period and jitter against the DBC cycle time, violations."""
    cycles = m.get("cycle_times") or {}
    if not cycles:
        return []
    lines = [f"  cycle times     ({m.get('cycle_rule', '')})"]
    for name, c in cycles.items():
        if "period_ms" not in c:
            lines.append(f"    {name:<21} n {c['n']:6d}  (not cyclic)")
            continue
        p, j, v = c["period_ms"], c["jitter_ms"], c["violations"]
        lines.append(
            f"    {name:<21} {c['cycle_ms']:5g} ms  n {c['n']:6d}  period p50 {p['p50']:7.3f} / "
            f"p99 {p['p99']:7.3f} / max {p['max']:8.3f} ms  jitter p99 {j['p99']:7.3f} ms  "
            f"violations {v['total']} ({v['slow']} slow, {v['fast']} fast, {v['pct']:.1f} %)")
    return lines


def _node_option_lines(m: dict) -> list[str]:
    """What each node was granted (scheduling, CPU) and what its garbage collector did."""
    nodes = m.get("nodes") or {}
    parts = []
    for name, r in nodes.items():
        if not r or "rt" not in r:
            continue
        rt, g = r["rt"], r.get("gc", {})
        cpus = ",".join(map(str, rt.get("cpus", []))) or "?"
        refused = " (--rt refused)" if rt.get("refused") else ""
        slow = f", slowed to {r['slow_tick_us']:g} µs/tick" if r.get("slow_tick_us") else ""
        parts.append(f"{name} {rt['policy']}{refused} cpu {cpus}, gc {g.get('mode')} "
                     f"{g.get('collections', 0)} collections{slow}")
    if not parts:
        return []
    opts = " ".join(m.get("node_options") or []) or "(none)"
    return [f"  node options    {opts}: " + "; ".join(parts)]


def bench_summary(m: dict) -> str:
    """The end-of-run summary of ``hil run`` as readable text."""
    rms, mil = m.get("rms_body_m"), m.get("mil_rms_body_m")
    diff = m.get("rms_body_diff_pct")
    lines = [
        f"bench run: {m['case']} ({m['clock']} clock, ECU {m['ecu']}) on {m['bus']}",
        f"  result          {m['exit_reason']}  ({m['duration_s']:g} s simulated in {m['wall_s']:.1f} s)",
        f"  ticks           {m['ticks']}  late {m['late_ticks']}  stale ECU answers {m['stale_status']}"
        f"  answer timeouts {m['answer_timeouts']}",
        f"  frames          logged {m['frames_logged']}  lost {m['frames_lost']}  "
        f"E2E errors {m['e2e_errors']}",
        f"  tick lateness   {_pct(m.get('tick_lateness_us'))}{_late_pct(m)}",
        f"  tick processing {_pct(m.get('tick_processing_us'))}",
        f"  loop latency    {_pct(m.get('loop_latency_us'))}  "
        f"({_pct(m.get('loop_latency_ticks'), 'ticks', 1)}; frame sent -> answer received)",
        f"   from the tick  {_pct(m.get('loop_latency_from_tick_us'))}  (plant physics included)",
        *_cycle_lines(m),
        *_node_option_lines(m),
        f"  body RMS        bench {rms * 1e3 if rms else float('nan'):.4f} mm   "
        f"simulation of the same bench {mil * 1e3 if mil else float('nan'):.4f} mm   "
        f"difference {diff if diff is not None else float('nan'):+.4f} %",
        f"  valve active    {m['valve_active_s']:.3f} s",
        f"  run folder      {m['out']}",
    ]
    return "\n".join(lines)


def bench_figures(out: Path, sig: dict[str, np.ndarray], metrics: dict) -> list[Path]:
    """Signals of a bench run, and the histogram of its timing."""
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
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right")
    fig.tight_layout()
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
    log = out / "bus.asc"
    if log.exists() and metrics.get("cycle_times"):
        paths.append(cycle_figure(log, out / "cycle_times.png"))
    return paths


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
