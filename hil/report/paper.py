"""Tables, CSV signal files and figures in the layout of the paper's Figures 6-13."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from hil.config_types import Cases
from hil.contract.enums import Mode

PAPER_TABLE2 = {  # case: (performance index, body RMS [m], reduction [%])
    "passive": (None, 0.00123, None),
    "active1": (1e-2, 0.00077, 38.0),
    "active2": (1e-4, 0.00048, 61.0),
}


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table2(metrics: dict[str, dict], cases: Cases) -> str:
    """Table 2 beside the paper's numbers, as aligned text."""
    head = (f"{'case':<9} {'index':>8} {'RMS body [m]':>13} {'paper':>9} {'reduction':>10} "
            f"{'paper':>6} {'RMS wheel [m]':>14} {'active [s]':>10}  per obstacle [s]")
    lines = [head, "-" * len(head)]
    for name, m in metrics.items():
        paper = PAPER_TABLE2.get(name, (None, None, None))
        index = cases[name].index
        red = m.get("reduction_pct")
        lines.append(
            f"{name:<9} {_fmt(index, '8.0e'):>8} {m['rms_body_m']:13.5f} {_fmt(paper[1], '9.5f'):>9} "
            f"{_fmt(red, '9.1f') + ' %' if red is not None else '-':>10} "
            f"{_fmt(paper[2], '5.0f') + ' %' if paper[2] is not None else '-':>6} "
            f"{m['rms_wheel_m']:14.5f} {m.get('valve_active_s', 0.0):10.3f}  "
            + " / ".join(f"{a:.2f}" for a in m.get("valve_active_per_obstacle_s", [])))
    return "\n".join(lines)


def table2_bands_text(bands: list) -> str:
    """Table 2's reductions as bands (:func:`hil.studies.table2.table2_bands`) beside the paper."""
    head = (f"{'case':<9} {'reduction':>10} {'paper':>6} {'over road phase':>17} "
            f"{'over bump length':>17} {'rate limit binds':>17}")
    lines = [head, "-" * len(head)]
    for b in bands:
        paper = PAPER_TABLE2.get(b.case, (None, None, None))[2]
        lines.append(f"{b.case:<9} {b.point_pct:8.1f} % {_fmt(paper, '4.0f') + ' %':>6} "
                     f"{b.phase_pct[0]:7.1f}-{b.phase_pct[1]:.1f} % {b.length_pct[0]:7.1f}-"
                     f"{b.length_pct[1]:.1f} % {b.rate_limit_binds_pct:15.1f} %")
    return "\n".join(lines)


def write_rows(path: Path, rows: list[dict]) -> None:
    """Records as a CSV table, one column per key (the keys of the first record)."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else [])
        w.writeheader()
        w.writerows(rows)


def compare_figure(path: Path, rows: list) -> Path:
    """Comfort (W_k acceleration RMS) against road holding (dynamic tyre load / static), one
    panel per road, every strategy a labelled point, the Pareto front joined."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.studies.compare import pareto_front

    roads = list(dict.fromkeys(r.road for r in rows))
    fig, axes = plt.subplots(1, len(roads), figsize=(4.2 * len(roads), 4), squeeze=False)
    for ax, road in zip(axes[0], roads, strict=True):
        block = [r for r in rows if r.road == road]
        pts = [(r.metrics["wk_acc_rms_ms2"], 100 * r.metrics["tyre_load_rms_rel"]) for r in block]
        front = sorted(pareto_front(pts), key=lambda i: pts[i][0])
        for (x, y), r in zip(pts, block, strict=True):
            ax.plot(x, y, "o", color="C3" if r.mode == "active" else "C0")
            ax.annotate(r.case, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "k--", lw=1,
                label="Pareto front")
        ax.set(title=road, xlabel="W_k weighted body acc. RMS [m/s²]",
               ylabel="dynamic tyre load RMS [% of static]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sweep_figures(stem: Path, rows: list[dict], keys: list[str], metric: str) -> list[Path]:
    """One figure per pair of numeric swept keys: every cell at (key1, key2), coloured by
    ``metric`` averaged over the other keys. Written as ``<stem>_<key1>__<key2>.png``."""
    import itertools

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def num(v) -> float | None:
        try:
            return float(v)
        except (TypeError, ValueError):
            return None

    ok = [r for r in rows if not r.get("error") and num(r.get(metric)) is not None]
    numeric = [k for k in keys if ok and all(num(r.get(k)) is not None for r in ok)]
    written = []
    for a, b in itertools.combinations(numeric, 2):
        groups: dict[tuple[float, float], list[float]] = {}
        for r in ok:
            groups.setdefault((num(r[a]), num(r[b])), []).append(num(r[metric]))
        xy = np.array(list(groups))
        z = np.array([np.mean(v) for v in groups.values()])
        fig, ax = plt.subplots(figsize=(5.5, 4.2))
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=z, cmap="viridis", s=40)
        fig.colorbar(sc, ax=ax, label=f"{metric} (mean over the other keys)")
        for j, set_scale in ((0, ax.set_xscale), (1, ax.set_yscale)):
            vals = xy[:, j]
            if vals.min() > 0 and vals.max() / vals.min() > 50:
                set_scale("log")
        ax.set(xlabel=a, ylabel=b, title=f"{metric} over {a} x {b}")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = stem.parent / f"{stem.name}_{a}__{b}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written


def write_csv(path: Path, signals: dict[str, np.ndarray], every: int = 1) -> None:
    """Signals as columns, one row per sample (``every``-th sample)."""
    names = list(signals)
    data = np.column_stack([signals[n] for n in names])[::every]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        w.writerows(data.tolist())


def paper_figures(out: Path, results: dict, road_name: str = "") -> list[Path]:
    """Figures 6-13 of the paper from simulation results (``CaseResult`` by case name)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    passive = results.get("passive")
    any_case = next(iter(results.values()))
    t = any_case.signals["t"]
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(t, any_case.signals["yw"] * 1e3, "k")
    ax.set(xlabel="time [s]", ylabel="road height [mm]", title=f"Rolling track profile {road_name}")
    ax.grid(alpha=0.3)
    save(fig, "fig06_track.png")

    for name, r in results.items():
        if passive is None or r is passive:
            continue
        s, p = r.signals, passive.signals
        for what, scale, unit, fig_name in (("y", 1e3, "mm", "displacement"),
                                            ("dy", 1.0, "m/s", "velocity")):
            fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
            for ax, body, label in ((axes[0], "s", "car body"), (axes[1], "r", "wheel")):
                ax.plot(p["t"], p[f"{what}{body}"] * scale, "k--", lw=1, label="passive")
                ax.plot(s["t"], s[f"{what}{body}"] * scale, "C0", lw=1, label=name)
                ax.set(ylabel=f"{label} [{unit}]")
                ax.grid(alpha=0.3)
                ax.legend(loc="upper right")
            axes[0].set_title(f"{fig_name.capitalize()}s of car body and wheel, {name}")
            axes[1].set_xlabel("time [s]")
            save(fig, f"fig_{fig_name}_{name}.png")
        fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        axes[0].plot(p["t"], p["force"], "k--", lw=1, label="passive")
        axes[0].plot(s["t"], s["force"], "C0", lw=1, label=f"{name} bellows")
        axes[0].set(ylabel="damping force [N]")
        axes[1].plot(s["t"], s["f_valve"], "C1", lw=1, label=f"{name} valve core")
        axes[1].set(ylabel="valve-core force [N]")
        axes[2].plot(s["t"], s["gap"] * 1e6, "C2", lw=1, label="GAP")
        axes[2].plot(s["t"], s["gap_ref"] * 1e6, "C3", lw=0.8, alpha=0.7, label="GAP_ref")
        axes[2].set(ylabel="valve GAP [µm]", xlabel="time [s]")
        for ax in axes:
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right")
        axes[0].set_title(f"Forces and valve position, {name}")
        save(fig, f"fig_forces_{name}.png")
        active = np.flatnonzero(s["mode"] == Mode.ACTIVE)
        if active.size:
            a = active[0]
            b = min(a + max(50, int(0.05 / max(t[1] - t[0], 1e-9))), t.size)
            fig, ax = plt.subplots(figsize=(8, 3.5))
            ax.plot(s["t"][a:b], s["gap_ref"][a:b] * 1e6, "C3", label="GAP_ref")
            ax.plot(s["t"][a:b], s["gap"][a:b] * 1e6, "C2", label="GAP")
            ax.set(xlabel="time [s]", ylabel="GAP [µm]", title=f"PID tracking detail, {name}")
            ax.grid(alpha=0.3)
            ax.legend()
            save(fig, f"fig13_pid_detail_{name}.png")
    return written

