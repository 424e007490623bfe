"""The whole hierarchy in one process, at the paper's step (Table 2).

Each step of ``simulation.dt``, in the order of the paper's STEPS 2-5: the supervisor reads the
state and Vx and sets GAP_ref; the PID moves the valve one step against the valve-core force at
the last GAP and the actual Vx; the direct model gives the bellows force at the new GAP; the car
advances one RK4 step. The passive case is the car with C fixed (no valve, as in the paper).

The bench-shaped simulation (rates, one-tick delays, DBC quantization) is :mod:`hil.studies.mil`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit

from firmware_sim.valve_loop import (
    GAP,
    ValveLoop,
    ValveParams,
    initial_state,
    pack_valve_loop,
    valve_pid_step,
)
from hil.config_types import BumpConfig, Config
from hil.design.autotune import resolve_gains
from hil.plant.damper import InverseParams, pack_inverse
from hil.plant.direct import (
    DirectArrays,
    direct_bellows_force,
    direct_valve_force,
    load_direct_model,
)
from hil.plant.road import from_config as road_from_config
from hil.plant.signals import active_intervals, sensor_noise
from hil.plant.vehicle import CarParams, QuarterCar, car_step
from hil.supervision.lqr import KalmanDesign, kalman_from_config, lqr_from_config
from hil.supervision.supervisor import (
    MODE_ACTIVE,
    Law,
    initial_demand,
    kalman_step,
    law_from_config,
    law_step,
)


class Trace(NamedTuple):
    """The recorded signals, one array each, one sample per step (after the step)."""

    t: np.ndarray
    ys: np.ndarray
    yr: np.ndarray
    dys: np.ndarray
    dyr: np.ndarray
    yw: np.ndarray
    dyw: np.ndarray
    vx: np.ndarray
    force: np.ndarray
    gap: np.ndarray
    gap_ref: np.ndarray
    c_opt: np.ndarray
    mode: np.ndarray
    f_valve: np.ndarray
    f_pzt: np.ndarray
    acc_body: np.ndarray
    acc_wheel: np.ndarray

    @classmethod
    def zeros(cls, n: int) -> Trace:
        return cls(*(np.zeros(n) for _ in cls._fields))


SIGNALS = Trace._fields


class Car(NamedTuple):
    """What the car step needs: the quarter car, the damper model and the road at half steps."""

    params: CarParams
    damper: DirectArrays
    road: np.ndarray
    dt: float


class Valve(NamedTuple):
    """The ECU's valve loop (firmware_sim's coefficients and state) and the damper's inverse."""

    loop: ValveLoop
    state: np.ndarray
    inverse: InverseParams


class Estimator(NamedTuple):
    """The LQG's Kalman filter, its seeded sensor noise, and whether the law reads it."""

    enabled: bool
    kf: KalmanDesign
    noise: np.ndarray          # (n, 3): deflection, body and wheel acceleration


@dataclass
class CaseResult:
    name: str
    signals: dict[str, np.ndarray]
    metrics: dict = field(default_factory=dict)


@njit(cache=True, inline="always")
def _record(tr: Trace, i: int, dt: float, x: np.ndarray, car: Car, f: float,
            acc: np.ndarray) -> None:
    tr.t[i] = (i + 1) * dt
    tr.ys[i] = x[0]
    tr.yr[i] = x[1]
    tr.dys[i] = x[2]
    tr.dyr[i] = x[3]
    tr.yw[i] = car.road[2 * i + 2, 0]
    tr.dyw[i] = car.road[2 * i + 2, 1]
    tr.vx[i] = x[2] - x[3]
    tr.force[i] = f
    tr.acc_body[i] = acc[0]
    tr.acc_wheel[i] = acc[1]


@njit(cache=True)
def _active_loop(car: Car, valve: Valve, law: Law, est: Estimator, tr: Trace) -> None:
    x = np.zeros(4)
    acc = np.zeros(2)
    xa = np.zeros(5)
    y = np.zeros(3)
    demand = initial_demand(law, valve.state[GAP])
    f_prev = 0.0
    params, damper, road, dt = car.params, car.damper, car.road, car.dt
    state, loop, inverse = valve.state, valve.loop, valve.inverse
    for i in range(tr.t.shape[0]):
        vx = x[2] - x[3]
        gap = state[GAP]
        if est.enabled:
            f_now = direct_bellows_force(damper, gap, vx)
            y[0] = x[0] - x[1] + est.noise[i, 0]
            y[1] = acc[0] + est.noise[i, 1]
            y[2] = acc[1] + est.noise[i, 2]
            kalman_step(xa, est.kf, y, f_prev, f_now)
            f_prev = f_now
            xs = xa[:4]
        else:
            xs = x
        demand = law_step(law, xs, xs[2] - xs[3], gap, demand, damper, inverse)
        f_valve = direct_valve_force(damper, gap, vx)
        tr.f_pzt[i] = valve_pid_step(state, loop, demand.gap_ref, f_valve)
        gap = state[GAP]
        f = car_step(params, x, dt, damper, gap, 0.0, road, i, acc)
        _record(tr, i, dt, x, car, f, acc)
        tr.gap[i] = gap
        tr.gap_ref[i] = demand.gap_ref
        tr.c_opt[i] = demand.c_opt
        tr.mode[i] = demand.mode
        tr.f_valve[i] = f_valve


@njit(cache=True)
def _passive_loop(car: Car, c: float, tr: Trace) -> None:
    x = np.zeros(4)
    acc = np.zeros(2)
    params, damper, road, dt = car.params, car.damper, car.road, car.dt
    for i in range(tr.t.shape[0]):
        f = car_step(params, x, dt, damper, 0.0, c, road, i, acc)
        _record(tr, i, dt, x, car, f, acc)


def steps(cfg: Config) -> int:
    return int(round(cfg.simulation.duration / cfg.simulation.dt))


class _Designs(NamedTuple):
    """What a configuration's controllers are designed to, once."""

    valve_loop: ValveLoop      # firmware_sim's valve loop, auto-tuned PID
    lqr_gain: np.ndarray
    kalman: KalmanDesign


_DESIGNS: dict[tuple[Config, float], _Designs] = {}


def _designs(cfg: Config, dt: float) -> _Designs:
    """The PID coefficients (auto-tune), LQR gain and Kalman filter of ``cfg`` at period ``dt``,
    designed once per configuration in a process (like the direct model: setup, not per-run
    work; it also keeps the BLAS calls of the design, and their spinning worker threads, out
    of the timed loop)."""
    key = (cfg, dt)
    if key not in _DESIGNS:
        valve = ValveParams.from_config(cfg.valve)
        _DESIGNS[key] = _Designs(pack_valve_loop(valve, resolve_gains(valve, cfg.pid)),
                                 lqr_from_config(cfg.vehicle, cfg.damper, cfg.lqr).k,
                                 kalman_from_config(cfg.vehicle, cfg.supervisor.kalman, dt))
    return _DESIGNS[key]


def run_case(cfg: Config, name: str) -> CaseResult:
    """One case of ``cfg.cases`` at the paper's step."""
    case = cfg.cases[name]
    dt, n = cfg.simulation.dt, steps(cfg)
    model = load_direct_model(cfg.damper)
    car = Car(QuarterCar.from_config(cfg.vehicle).packed(), model.packed,
              road_from_config(cfg.road).half_steps(dt, n), dt)
    tr = Trace.zeros(n)
    if case.mode == "passive":
        _passive_loop(car, case.c, tr)
    else:
        d = cfg.damper
        design = _designs(cfg, dt)
        loop = design.valve_loop
        valve = Valve(loop, initial_state(loop, d.gap_max), pack_inverse(d))
        law = law_from_config(case, cfg.supervisor, cfg.damper, cfg.strategies, dt,
                              design.lqr_gain)
        use_kalman = cfg.supervisor.estimator == "kalman"
        est = Estimator(use_kalman, design.kalman,
                        sensor_noise(cfg.supervisor.kalman, n) if use_kalman else np.zeros((0, 3)))
        _active_loop(car, valve, law, est, tr)
    signals = tr._asdict()
    return CaseResult(name, signals, case_metrics(signals, dt))


def obstacle_times(cfg: Config) -> list[float]:
    """Time [s] at which the tyre reaches each bump of a ``bumps`` road (else [])."""
    if cfg.road.profile != "bumps":
        return []
    return sorted(b.position / cfg.road.speed for b in cfg.road.bumps)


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
    names = names or list(cfg.cases)
    results = {name: run_one(cfg, name) for name in names}
    for r in results.values():
        r.metrics["valve_active_per_obstacle_s"] = active_per_obstacle(cfg, r.signals)
    passive = next((r for r in results.values() if cfg.cases[r.name].mode == "passive"), None)
    for r in results.values():
        is_passive = cfg.cases[r.name].mode == "passive"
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
    v = cfg.road.speed
    bumps = (BumpConfig(lead_s * v, height, length),
             BumpConfig((lead_s + spacing_s) * v, height, length))
    return dataclasses.replace(
        cfg, road=dataclasses.replace(cfg.road, profile="bumps", bumps=bumps),
        simulation=dataclasses.replace(cfg.simulation, duration=lead_s + spacing_s + tail_s))


def calibrate_height(cfg: Config, target: float = PASSIVE_TARGET_M) -> tuple[Config, float]:
    """Scale every bump height so that the passive body RMS is ``target``.

    The passive car (C fixed, linear damper) is linear in the road, so one run gives the scale.
    Returns the scaled configuration and the scale factor.
    """
    passive = next(n for n, c in cfg.cases.items() if c.mode == "passive")
    rms = run_case(cfg, passive).metrics["rms_body_m"]
    scale = target / rms
    return with_bumps(cfg, tuple(dataclasses.replace(b, height=b.height * scale)
                                 for b in cfg.road.bumps)), scale


def with_bumps(cfg: Config, bumps: tuple[BumpConfig, ...]) -> Config:
    """``cfg`` on a road with ``bumps`` instead of its own."""
    return dataclasses.replace(cfg, road=dataclasses.replace(cfg.road, bumps=bumps))
