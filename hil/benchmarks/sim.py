"""``hil bench sim``: how much faster than real time the paper-step simulation runs.

Each case of the configuration runs once to compile (numba) and warm up, then ``--repeat`` times;
the median wall time gives the real-time factor (simulated seconds per wall second) at the
paper's step. Side by side in the same run, the passive case is simulated by python-control
(``control.forced_response`` of the linear quarter car with C fixed, road input w = [yW, dyW] on
the same time grid): its body RMS must agree with the numba RK4 within ``--tolerance``, and
every case's speed is given relative to it (the ratio holds on a shared machine where absolute
speeds do not); the goal is every case at least ``SPEED_GOAL`` times python-control's.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from hil.config import Config

TARGET_FACTOR = 50.0
SPEED_GOAL = 5.0             # every case vs python-control's passive forced_response


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeat", type=int, default=5, help="timed runs per case (median; default 5)")
    p.add_argument("--tolerance", type=float, default=0.5,
                   help="largest passive body-RMS difference to python-control [%%] (default 0.5)")


def passive_python_control(cfg: Config, c: float) -> tuple[dict, float]:
    """The passive case with python-control: (metrics, wall time [s])."""
    import control

    from hil.plant.road import from_config as road_from_config
    from hil.plant.vehicle import QuarterCar
    from hil.studies.simulate import steps

    dt, n = cfg.simulation.dt, steps(cfg)
    car = QuarterCar.from_config(cfg.vehicle)
    t = dt * np.arange(n + 1)
    t0 = time.perf_counter()
    yw, dyw = road_from_config(cfg.road).at(t)
    sys_ = control.ss(car.a(c), car.e(), np.eye(4), np.zeros((4, 2)))
    resp = control.forced_response(sys_, T=t, U=np.vstack([yw, dyw]))
    wall = time.perf_counter() - t0
    x = np.asarray(resp.states)[:, 1:]   # samples 1..n, as the simulation records them
    return ({"rms_body_m": float(np.sqrt(np.mean(x[0] ** 2))),
             "rms_wheel_m": float(np.sqrt(np.mean(x[1] ** 2)))}, wall)


def _time(fn, repeat: int) -> tuple[float, object]:
    out = fn()                                   # compile + warm up, not timed
    walls = []
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls), out


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import print_json
    from hil.studies.simulate import run_case

    duration, dt = cfg.simulation.duration, cfg.simulation.dt
    print(f"hil bench sim: {duration} s at dt = {dt:g} s, median of {args.repeat} runs after a "
          f"warm-up", file=sys.stderr)
    cases = {}
    for name in cfg.cases:
        print(f"  {name} ...", file=sys.stderr)
        wall, res = _time(lambda name=name: run_case(cfg, name), args.repeat)
        cases[name] = {"wall_s": wall, "realtime_factor": duration / wall,
                       "rms_body_m": res.metrics["rms_body_m"],
                       "meets_target": duration / wall >= TARGET_FACTOR}
    passive = next((n for n, c in cfg.cases.items() if c.mode == "passive"), None)
    comparison = None
    if passive is not None:
        print("  passive with python-control ...", file=sys.stderr)
        c = cfg.cases[passive].c
        wall_pc, (m_pc, _) = _time(lambda: passive_python_control(cfg, c), max(1, args.repeat // 2))
        ours = cases[passive]
        diff = 100.0 * (ours["rms_body_m"] / m_pc["rms_body_m"] - 1.0)
        comparison = {"case": passive, "c": c,
                      "rms_body_m": {"hil": ours["rms_body_m"], "python_control": m_pc["rms_body_m"]},
                      "rms_difference_pct": diff, "tolerance_pct": args.tolerance,
                      "agrees": abs(diff) <= args.tolerance,
                      "python_control_wall_s": wall_pc,
                      "python_control_realtime_factor": duration / wall_pc,
                      "speed_ratio_hil_over_python_control": wall_pc / ours["wall_s"],
                      "speed_goal": SPEED_GOAL}
        for cs in cases.values():
            cs["speed_over_python_control"] = wall_pc / cs["wall_s"]
            cs["meets_speed_goal"] = cs["speed_over_python_control"] >= SPEED_GOAL
    doc = {"duration_s": duration, "dt_s": dt, "steps": int(round(duration / dt)),
           "target_factor": TARGET_FACTOR, "cases": cases, "python_control": comparison}
    if args.json:
        print_json(doc)
    else:
        print(f"{'case':<10} {'wall [ms]':>10} {'x real time':>12} {'>= 50x':>7} {'RMS body [m]':>14}"
              f" {'x python-control':>17}")
        for name, cs in cases.items():
            ratio = (f"{cs['speed_over_python_control']:11.1f} "
                     f"{'(ok)' if cs['meets_speed_goal'] else f'(<{SPEED_GOAL:g}x)':>5}"
                     if comparison is not None else "")
            print(f"{name:<10} {1e3 * cs['wall_s']:10.1f} {cs['realtime_factor']:12.1f} "
                  f"{'yes' if cs['meets_target'] else 'NO':>7} {cs['rms_body_m']:14.7f} {ratio}")
        if comparison is not None:
            cp = comparison
            print(f"{'python-control':<10} {1e3 * cp['python_control_wall_s']:10.1f} "
                  f"{cp['python_control_realtime_factor']:12.1f} {'':>7} "
                  f"{cp['rms_body_m']['python_control']:14.7f}")
            print(f"passive body RMS: hil vs python-control {cp['rms_difference_pct']:+.4f} % "
                  f"(tolerance {cp['tolerance_pct']} %: {'ok' if cp['agrees'] else 'FAIL'}); "
                  f"hil is {cp['speed_ratio_hil_over_python_control']:.1f}x faster")
    ok = comparison is None or comparison["agrees"]
    return 0 if ok else 1
