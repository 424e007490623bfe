"""The end-of-run summary and figures of a bench run (``hil run``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pct(d: dict | None, unit: str = "µs") -> str:
    if not d or d.get("p50") is None:
        return "-"
    return f"p50 {d['p50']:.0f} / p99 {d['p99']:.0f} / max {d['max']:.0f} {unit}"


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
        f"  tick lateness   {_pct(m.get('tick_lateness_us'))}",
        f"  loop latency    {_pct(m.get('loop_latency_us'))}  "
        f"({_pct(m.get('loop_latency_ticks'), 'ticks').replace('.0f', '')})",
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
            v = data[key]
            if v.size:
                ax.hist(np.clip(v, 0, None), bins=60, log=True)
            ax.set(xlabel="µs", ylabel="ticks", title=title)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        paths.append(out / "timing_histogram.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
