"""The whole hierarchy in one process, at the paper's step (Table 2).

Each step of ``simulation.dt``, in the order of the paper's STEPS 2-5: the supervisor reads the
state and Vx and sets GAP_ref; the PID moves the valve one step against the valve-core force at
the last GAP and the actual Vx; the direct model gives the bellows force at the new GAP; the car
advances one RK4 step. The passive case is the car with C fixed (no valve, as in the paper).

The bench-shaped simulation (rates, one-tick delays, DBC quantization) is :mod:`hil.studies.mil`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from firmware_sim.autotune import resolve_gains
from firmware_sim.valve_loop import GAP, ValveParams, initial_state, pack_valve_loop, valve_pid_step
from hil.config import Config
from hil.plant.damper import DamperParams, pack_inverse
from hil.plant.direct import direct_bellows_force, direct_valve_force, load_direct_model
from hil.plant.road import from_config as road_from_config
from hil.plant.vehicle import QuarterCar, car_step
from hil.supervision.lqr import kalman_from_config, lqr_from_config
from hil.supervision.supervisor import MODE_ACTIVE, SupervisorParams, kalman_step, supervisor_step

SIGNALS = ("t", "ys", "yr", "dys", "dyr", "yw", "vx", "force", "gap", "gap_ref", "c_opt",
           "mode", "f_valve", "f_pzt", "acc_body", "acc_wheel")


@dataclass
class CaseResult:
    name: str
    signals: dict[str, np.ndarray]
    metrics: dict = field(default_factory=dict)


@njit(cache=True)
def _active_loop(car, dt, n, road, damper, inv, valve_coeffs, valve_state, sup, k,
                 use_kalman, ad, bd, cm, dm, mk, noise, out):
    x = np.zeros(4)
    acc = np.zeros(2)
    xa = np.zeros(5)
    y = np.zeros(3)
    c_opt = sup[2]
    f_prev = 0.0
    for i in range(n):
        vx = x[2] - x[3]
        gap = valve_state[GAP]
        if use_kalman:
            f_now = direct_bellows_force(damper, gap, vx)
            y[0] = x[0] - x[1] + noise[i, 0]
            y[1] = acc[0] + noise[i, 1]
            y[2] = acc[1] + noise[i, 2]
            kalman_step(xa, ad, bd, cm, dm, mk, y, f_prev, f_now)
            f_prev = f_now
            xs = xa[:4]
        else:
            xs = x
        mode, c_opt, gap_ref = supervisor_step(sup, k, xs, vx, gap, c_opt, damper, inv)
        f_valve = direct_valve_force(damper, gap, vx)
        f_pzt = valve_pid_step(valve_state, valve_coeffs, gap_ref, f_valve)
        gap = valve_state[GAP]
        f = car_step(car, x, dt, damper, gap, 0.0, road, i, acc)
        out[i, 0] = (i + 1) * dt
        out[i, 1:5] = x
        out[i, 5] = road[2 * i + 2, 0]
        out[i, 6] = x[2] - x[3]
        out[i, 7] = f
        out[i, 8] = gap
        out[i, 9] = gap_ref
        out[i, 10] = c_opt
        out[i, 11] = mode
        out[i, 12] = f_valve
        out[i, 13] = f_pzt
        out[i, 14:16] = acc


@njit(cache=True)
def _passive_loop(car, dt, n, road, damper, c, out):
    x = np.zeros(4)
    acc = np.zeros(2)
    for i in range(n):
        f = car_step(car, x, dt, damper, 0.0, c, road, i, acc)
        out[i, 0] = (i + 1) * dt
        out[i, 1:5] = x
        out[i, 5] = road[2 * i + 2, 0]
        out[i, 6] = x[2] - x[3]
        out[i, 7] = f
        out[i, 14:16] = acc


def steps(cfg: Config) -> int:
    return int(round(cfg["simulation"]["duration"] / cfg["simulation"]["dt"]))


def sensor_noise(cfg: Config, n: int) -> np.ndarray:
    """Seeded white noise of the LQG sensors [deflection, acc body, acc wheel], one row a sample."""
    k = cfg["supervisor"]["kalman"]
    std = np.array([k["deflection_noise"], k["acc_body_noise"], k["acc_wheel_noise"]])
    return np.random.default_rng(k["seed"]).standard_normal((n, 3)) * std


def run_case(cfg: Config, name: str) -> CaseResult:
    """One case of ``cfg['cases']`` at the paper's step."""
    case = cfg["cases"][name]
    dt, n = cfg["simulation"]["dt"], steps(cfg)
    car = QuarterCar.from_config(cfg).packed()
    road = road_from_config(cfg).half_steps(dt, n)
    out = np.zeros((n, len(SIGNALS)))
    if case["mode"] == "passive":
        _passive_loop(car, dt, n, road, load_direct_model(cfg).packed, case["c"], out)
    else:
        model = load_direct_model(cfg)
        d = DamperParams.from_config(cfg)
        valve = ValveParams.from_config(cfg)
        coeffs = pack_valve_loop(valve, resolve_gains(cfg))
        state = initial_state(coeffs, d.gap_max)
        sup = SupervisorParams.from_config(cfg, case["index"], dt).packed()
        k = lqr_from_config(cfg).k
        use_kalman = cfg["supervisor"]["estimator"] == "kalman"
        if use_kalman:
            kal = kalman_from_config(cfg, dt)
            ad, bd, cm, dm, mk = kal.ad, kal.bd, kal.c, kal.d, kal.m
            noise = sensor_noise(cfg, n)
        else:   # not used by the loop; typed placeholders
            ad, bd, cm, dm, mk = np.zeros((5, 5)), np.zeros(5), np.zeros((3, 5)), np.zeros(3), \
                np.zeros((5, 3))
            noise = np.zeros((1, 3))
        _active_loop(car, dt, n, road, model.packed, pack_inverse(d), coeffs, state, sup, k,
                     use_kalman, ad, bd, cm, dm, mk, noise, out)
    signals = {s: out[:, j] for j, s in enumerate(SIGNALS)}
    return CaseResult(name, signals, case_metrics(signals, dt))


def active_intervals(t: np.ndarray, active: np.ndarray, merge_gap: float = 0.05) -> list[list[float]]:
    """Intervals [start, end] where the control was active, merging gaps shorter than ``merge_gap``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], active.astype(int), [0]])))
    spans: list[list[float]] = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        start, end = float(t[a]), float(t[b - 1])
        if spans and start - spans[-1][1] < merge_gap:
            spans[-1][1] = end
        else:
            spans.append([start, end])
    return spans


def obstacle_times(cfg: Config) -> list[float]:
    """Time [s] at which the tyre reaches each bump of a ``bumps`` road (else [])."""
    if cfg["road"]["profile"] != "bumps":
        return []
    v = cfg["road"]["speed_kmh"] / 3.6
    return sorted(b["position"] / v for b in cfg["road"]["bumps"])


def active_per_obstacle(cfg: Config, sig: dict[str, np.ndarray]) -> list[float]:
    """Valve active time [s] from each obstacle to the next (or to the end of the run)."""
    times = obstacle_times(cfg)
    t, active = sig["t"], sig["mode"] == MODE_ACTIVE
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    edges = times + [float("inf")]
    return [float(np.count_nonzero(active & (t >= a) & (t < b)) * dt)
            for a, b in zip(edges[:-1], edges[1:], strict=True)]


def case_metrics(sig: dict[str, np.ndarray], dt: float) -> dict:
    active = sig["mode"] == MODE_ACTIVE
    return {
        "rms_body_m": float(np.sqrt(np.mean(sig["ys"] ** 2))),
        "rms_wheel_m": float(np.sqrt(np.mean(sig["yr"] ** 2))),
        "max_body_m": float(np.max(np.abs(sig["ys"]))),
        "valve_active_s": float(np.count_nonzero(active) * dt),
        "active_intervals_s": active_intervals(sig["t"], active),
        "max_force_n": float(np.max(np.abs(sig["force"]))),
        "max_valve_force_n": float(np.max(np.abs(sig["f_valve"]))),
    }


def run_all(cfg: Config, names: list[str] | None = None,
            run_one: Callable[[Config, str], CaseResult] = run_case) -> dict[str, CaseResult]:
    """All cases (passive first), with reductions against the passive body RMS.

    ``run_one`` runs one case: :func:`run_case` (the paper's step) or
    :func:`hil.studies.mil.run_bench_case` (the bench in one process)."""
    names = names or list(cfg["cases"])
    results = {name: run_one(cfg, name) for name in names}
    for r in results.values():
        r.metrics["valve_active_per_obstacle_s"] = active_per_obstacle(cfg, r.signals)
    passive = next((r for r in results.values() if cfg["cases"][r.name]["mode"] == "passive"), None)
    for r in results.values():
        is_passive = cfg["cases"][r.name]["mode"] == "passive"
        r.metrics["reduction_pct"] = (None if is_passive or passive is None else
                                      100.0 * (1.0 - r.metrics["rms_body_m"]
                                               / passive.metrics["rms_body_m"]))
    return results


# --- Table 2 calibration and the map of the open readings ------------------------------------

PASSIVE_TARGET_M = 0.00123   # the paper's passive body RMS (Table 2)


def track(cfg: Config, length: float, spacing_s: float, tail_s: float, height: float = 0.01,
          lead_s: float = 0.225) -> Config:
    """``cfg`` with two Hanning bumps of ``length`` [m] and ``height`` [m], the first reached
    after ``lead_s``, the second ``spacing_s`` later, and the run ending ``tail_s`` after it."""
    import copy
    out = copy.deepcopy(cfg)
    v = out["road"]["speed_kmh"] / 3.6
    out["road"]["profile"] = "bumps"
    out["road"]["bumps"] = [{"position": lead_s * v, "height": height, "length": length},
                            {"position": (lead_s + spacing_s) * v, "height": height,
                             "length": length}]
    out["simulation"]["duration"] = lead_s + spacing_s + tail_s
    return out


def calibrate_height(cfg: Config, target: float = PASSIVE_TARGET_M) -> tuple[Config, float]:
    """Scale every bump height so that the passive body RMS is ``target``.

    The passive car (C fixed, linear damper) is linear in the road, so one run gives the scale.
    Returns the scaled configuration and the scale factor.
    """
    import copy
    passive = next(n for n, c in cfg["cases"].items() if c["mode"] == "passive")
    rms = run_case(cfg, passive).metrics["rms_body_m"]
    scale = target / rms
    out = copy.deepcopy(cfg)
    for b in out["road"]["bumps"]:
        b["height"] *= scale
    return out, scale


READINGS = {   # name -> (supervisor.c_update, supervisor.open_mode, supervisor.rate_on)
    "acc/inst/cmd": ("accumulate", "instant", "command"),
    "acc/rate/cmd": ("accumulate", "rate_limited", "command"),
    "acc/inst/act": ("accumulate", "instant", "actual"),
    "acc/rate/act": ("accumulate", "rate_limited", "actual"),
    "off/inst/cmd": ("offset", "instant", "command"),
    "off/rate/cmd": ("offset", "rate_limited", "command"),
}


def sweep(cfg: Config, lengths: list[float], spacings: list[float], tails: list[float],
          readings: list[str], q_sets: list[str], q_scales: list[float] | None = None,
          progress=None) -> list[dict]:
    """The map of Table 2 over track geometry and the open readings.

    For each geometry the bump height is calibrated so that passive body RMS = 1.23 mm; then
    each reading x Q set x Q scale runs the active cases. One record per combination, with the
    reduction [%], body/wheel RMS and valve active time per case.
    """
    import copy
    records = []
    q_scales = q_scales or [1.0]
    active = [n for n, c in cfg["cases"].items() if c["mode"] == "active"]
    for length in lengths:
        for spacing in spacings:
            for tail in tails:
                geo, scale = calibrate_height(track(cfg, length, spacing, tail))
                height = geo["road"]["bumps"][0]["height"]
                p_wheel = run_case(geo, "passive").metrics["rms_wheel_m"]
                for reading in readings:
                    for q_set in q_sets:
                        for qs in q_scales:
                            c = copy.deepcopy(geo)
                            s = c["supervisor"]
                            s["c_update"], s["open_mode"], s["rate_on"] = READINGS[reading]
                            c["lqr"]["q_set"] = q_set
                            key = "q_text" if q_set == "text" else "q_paper"
                            c["lqr"][key] = [q * qs for q in c["lqr"][key]]
                            rec = {"length_m": length, "spacing_s": spacing, "tail_s": tail,
                                   "duration_s": c["simulation"]["duration"],
                                   "height_m": height, "reading": reading, "q_set": q_set,
                                   "q_scale": qs, "passive_wheel_m": p_wheel}
                            for name in active:
                                r = run_case(c, name)
                                m = r.metrics
                                rec[name] = {
                                    "reduction_pct": 100.0 * (1 - m["rms_body_m"] / PASSIVE_TARGET_M),
                                    "rms_body_m": m["rms_body_m"], "rms_wheel_m": m["rms_wheel_m"],
                                    "valve_active_s": m["valve_active_s"],
                                    "active_per_obstacle_s": active_per_obstacle(c, r.signals)}
                            records.append(rec)
                            if progress is not None:
                                progress(rec)
    return records
