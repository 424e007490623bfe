"""The whole hierarchy in one process, at the paper's step (Table 2).

Each step of ``simulation.dt``, in the order of the paper's STEPS 2-5: the supervisor reads the
state and Vx and sets GAP_ref; the PID moves the valve one step against the valve-core force at
the last GAP and the actual Vx; the direct model gives the bellows force at the new GAP; the car
advances one RK4 step. The passive case is the car with C fixed (no valve, as in the paper).

The bench-shaped simulation (rates, one-tick delays, DBC quantization) is :mod:`hil.mil`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from firmware_sim.autotune import resolve_gains
from firmware_sim.valve_loop import GAP, ValveParams, initial_state, pack_valve_loop, valve_pid_step
from hil.config import Config
from hil.lqr import kalman_from_config, lqr_from_config
from hil.models.damper import DamperParams, pack_inverse
from hil.models.direct import direct_bellows_force, direct_valve_force, load_direct_model
from hil.models.road import from_config as road_from_config
from hil.models.vehicle import QuarterCar, car_step
from hil.supervisor import MODE_ACTIVE, SupervisorParams, kalman_step, supervisor_step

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
        kal = kalman_from_config(cfg, dt)
        use_kalman = cfg["supervisor"]["estimator"] == "kalman"
        noise = sensor_noise(cfg, n) if use_kalman else np.zeros((n, 3))
        _active_loop(car, dt, n, road, model.packed, pack_inverse(d), coeffs, state, sup, k,
                     use_kalman, kal.ad, kal.bd, kal.c, kal.d, kal.m, noise, out)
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


def run_all(cfg: Config, names: list[str] | None = None) -> dict[str, CaseResult]:
    """All cases (passive first), with reductions against the passive body RMS."""
    names = names or list(cfg["cases"])
    results = {name: run_case(cfg, name) for name in names}
    passive = next((r for r in results.values() if cfg["cases"][r.name]["mode"] == "passive"), None)
    for r in results.values():
        is_passive = cfg["cases"][r.name]["mode"] == "passive"
        r.metrics["reduction_pct"] = (None if is_passive or passive is None else
                                      100.0 * (1.0 - r.metrics["rms_body_m"]
                                               / passive.metrics["rms_body_m"]))
    return results
