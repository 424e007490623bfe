"""``hil tune``: relay-test identification of the valve and the PID gain sets side by side."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

from hil.config import Config, sub_steps

GAIN_SETS = ("paper", "manual", "autotune")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("tune", parents=[common],
                       help="relay auto-tune of the valve PID; paper, manual and auto-tuned gains compared")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="write step_responses.png (continuous and digital) into DIR")
    p.set_defaults(func=run)


def ecu_dt(cfg: Config) -> float:
    """The PID step inside the ECU: the bench tick split into whole sub-steps of valve.dt."""
    tick = cfg.bench.tick
    return tick / sub_steps(tick, cfg.valve.dt)


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def evaluate(cfg: Config) -> dict[str, Any]:
    """Identification and per-set metrics, as one JSON-ready document."""
    from firmware_sim.valve_loop import PidGains, ValveParams
    from hil.design.autotune import TuneSpec, autotune, continuous_metrics, digital_metrics

    valve = ValveParams.from_config(cfg.valve)
    spec = TuneSpec.from_config(cfg.pid)
    res = autotune(valve, spec)
    ident = res.identified
    dts = sorted({valve.dt, ecu_dt(cfg)}, reverse=True)
    doc: dict[str, Any] = {
        "spec": {"settling_time_s": spec.settling_time, "zeta": spec.zeta,
                 "derivative_filter": spec.derivative_filter, "force_limit_n": valve.force_limit},
        "identification": {
            "dc_gain_m_per_n": res.dc_gain, "ultimate_gain_m_per_n": res.ultimate_gain,
            "ultimate_frequency_rad_s": res.ultimate_frequency,
            "mv": ident.mv, "cv": ident.cv, "kv": ident.kv, "wn_rad_s": ident.wn, "zeta": ident.zeta,
            "true": {"mv": valve.mv, "cv": valve.cv, "kv": valve.kv, "wn_rad_s": valve.wn},
        },
        "in_use": cfg.pid.gains,
        "gain_sets": {},
    }
    for name in GAIN_SETS:
        g = res.gains if name == "autotune" else PidGains.from_config(cfg.pid, name)
        c = continuous_metrics(valve, g)
        row: dict[str, Any] = {
            "kp": g.kp, "ki": g.ki, "kd": g.kd, "derivative_filter": g.derivative_filter,
            "continuous": {"stable": c.stable, "settling_time_s": _num(c.settling_time_s),
                           "overshoot_pct": _num(c.overshoot_pct), "zeta": c.zeta,
                           "poles": [[p.real, p.imag] for p in c.poles]},
            "digital": [],
        }
        for dt in dts:
            d = digital_metrics(dataclasses.replace(valve, dt=dt), g)
            row["digital"].append({
                "dt_s": dt, "stable": d.stable, "max_abs_z": d.max_abs_z,
                "zeta": d.zeta if d.stable else None,
                "settling_time_s": _num(d.step.settling_time_s),
                "overshoot_pct": _num(d.step.overshoot_pct),
                "peak_force_n": d.step.peak_force_n, "saturated": d.step.saturated})
        doc["gain_sets"][name] = row
    return doc


def _ms(x: float | None) -> str:
    return "   inf" if x is None else f"{1e3 * x:6.2f}"


def _pct(x: float | None) -> str:
    return "   inf" if x is None else f"{x:6.1f}"


def print_report(doc: dict[str, Any]) -> None:
    i, sp = doc["identification"], doc["spec"]
    print("relay-feedback identification of the valve (firmware's discrete loop):")
    print(f"  DC gain          {i['dc_gain_m_per_n']:.5e} m/N  (1/KV = {1 / i['true']['kv']:.5e})")
    wu = i["ultimate_frequency_rad_s"]
    print(f"  ultimate gain    {i['ultimate_gain_m_per_n']:.5e} m/N at "
          f"wu = {wu:.1f} rad/s ({wu / 2 / math.pi:.1f} Hz)")
    t = i["true"]
    print(f"  identified       MV {i['mv']:.4f} kg  CV {i['cv']:.2f} Ns/m  KV {i['kv']:.4e} N/m  "
          f"wn {i['wn_rad_s']:.1f} rad/s  zeta {i['zeta']:.4f}")
    print(f"  model            MV {t['mv']:.4f} kg  CV {t['cv']:.2f} Ns/m  KV {t['kv']:.4e} N/m  "
          f"wn {t['wn_rad_s']:.1f} rad/s")
    print(f"spec: 2 % settling < {1e3 * sp['settling_time_s']:.1f} ms, zeta {sp['zeta']}; "
          f"derivative filter N = {sp['derivative_filter']:g}, force limit {sp['force_limit_n']:g} N; "
          f"step 50 -> 150 um")
    print(f"gain sets (pid.gains = {doc['in_use']} is in use):")
    cols = f"{'ts ms':>6s} {'OS %':>6s} {'zeta':>5s}"
    head = f"  {'set':9s} {'KP':>9s} {'KI':>9s} {'KD':>9s} | continuous: {cols}"
    sets = doc["gain_sets"]
    for d in next(iter(sets.values()))["digital"]:
        head += f" | digital dt={1e6 * d['dt_s']:.2f}us: {cols} {'|z|max':>6s} {'Fpk N':>6s}"
    print(head)
    for name, r in sets.items():
        c = r["continuous"]
        line = (f"  {name:9s} {r['kp']:9.3e} {r['ki']:9.3e} {r['kd']:9.3e} | "
                f"{'stable' if c['stable'] else 'UNSTABLE':>10s}: {_ms(c['settling_time_s'])} "
                f"{_pct(c['overshoot_pct'])} {c['zeta']:5.3f}")
        for d in r["digital"]:
            z = "  -  " if d["zeta"] is None else f"{d['zeta']:5.3f}"
            line += (f" | {'stable' if d['stable'] else 'UNSTABLE':>21s}: {_ms(d['settling_time_s'])} "
                     f"{_pct(d['overshoot_pct'])} {z} {d['max_abs_z']:6.3f} {d['peak_force_n']:6.0f}")
        print(line)
    print("  continuous: PID with the derivative filter, python-control step_info; zeta = least damping "
          "of the closed-loop poles")
    print("  digital: eigenvalues z of the sampled loop (zeta of ln z / dt), simulated step with the force "
          "limit (inf: never settles)")


def plot(cfg: Config, doc: dict[str, Any], out: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import control
    import matplotlib.pyplot as plt
    import numpy as np

    from firmware_sim.valve_loop import PidGains, ValveParams
    from hil.design.autotune import continuous_loop, step_trajectory

    valve = ValveParams.from_config(cfg.valve)
    fig, axes = plt.subplots(len(doc["gain_sets"]), 1, figsize=(8, 9), sharex=False)
    for ax, (name, r) in zip(axes, doc["gain_sets"].items(), strict=True):
        g = PidGains(r["kp"], r["ki"], r["kd"], r["derivative_filter"])
        horizon = 0.15 if name == "paper" else 0.006
        tc = np.linspace(0, horizon, 3000)
        _, yc = control.step_response(continuous_loop(valve, g), tc)
        ax.plot(1e3 * tc, 50 + 100 * np.asarray(yc), label="continuous")
        for d in r["digital"]:
            t, gap, _ = step_trajectory(dataclasses.replace(valve, dt=d["dt_s"]), g, duration=horizon)
            ax.step(1e3 * t, 1e6 * gap, where="post", label=f"digital dt={1e6 * d['dt_s']:.2f} us")
        ax.axhspan(148, 152, color="0.85", zorder=0)
        ax.set_ylim(0, 250)
        ax.set_ylabel("GAP [um]")
        ax.set_title(f"{name}: KP {r['kp']:.3g}, KI {r['ki']:.3g}, KD {r['kd']:.3g}")
        ax.legend(loc="lower right", fontsize=8)
    axes[-1].set_xlabel("t [ms]")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / "step_responses.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run(args: argparse.Namespace, cfg: Config) -> int:
    print("hil tune: relay identification and auto-tune ...", file=sys.stderr)
    doc = evaluate(cfg)
    if args.out:
        path = plot(cfg, doc, Path(args.out))
        doc["plot"] = str(path)
        print(f"hil tune: wrote {path}", file=sys.stderr)
    if args.json:
        from hil.cli import print_json
        print_json(doc)
    else:
        print_report(doc)
    return 0
