"""Relay-feedback auto-tune of the valve PID (the paper: Cardoso & Ribeiro 2003, simplified).

Identification, on the valve model simulated with the firmware's own discrete loop:

1. DC gain, biased relay with hysteresis directly on the valve: over whole oscillation periods
   K = integral(GAP) / integral(U) (Shen, Wu & Yu 1996), independent of the period.
2. Gain near the natural frequency, relay in series with an integrator: the loop then oscillates
   where the valve's phase is -90 deg, i.e. at its natural frequency; the first Fourier harmonics
   of GAP and U over whole periods give the complex gain G(jw) there.

A second-order model K / (s^2/wn^2 + 2 zeta s/wn + 1) through these two points gives
Re(K/G) = 1 - (w/wn)^2 and Im(K/G) = 2 zeta w/wn, hence MV, CV and KV.

Tuning: the gains minimise the squared error between the loop's step response (identified model,
same discrete PID, saturation included) and a desired response, a second-order one with the
specified damping (0.707) and 2 % settling at 80 % of the target time. The search (Nelder-Mead
on log gains) starts from a pole placement on the identified model: closed-loop characteristic
polynomial MV (s + 3w)(s^2 + 2 zeta w s + w^2). Deterministic, well under a second.

The paper's gains (KP 3.81e2, KI 2.18e9, KD 13.13e3) read in SI units are stable but do not meet
its own specification: closed-loop poles about -6.58e4 and -42 +- 405j, zeta about 0.10, 2 %
settling about 50 ms (see ``hil tune``). They are kept as the ``paper`` gain set.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from scipy.optimize import minimize

from firmware_sim.valve_loop import (
    GAP,
    INTEGRATOR,
    PidGains,
    ValveParams,
    initial_state,
    pack_valve_loop,
    valve_pid_step,
)

_STEP_FROM, _STEP_TO = 50e-6, 150e-6
_ZETA_WEIGHT = 10.0       # penalty on a closed-loop damping below the specification


@dataclass(frozen=True)
class TuneSpec:
    """Auto-tune targets and relay-test settings."""

    settling_time: float = 0.002
    zeta: float = 0.707
    derivative_filter: float = 10.0
    relay_amplitude: float = 20.0     # [N]
    relay_cycles: int = 12

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> TuneSpec:
        p = cfg["pid"]
        return cls(float(p["settling_time"]), float(p["zeta"]), float(p["derivative_filter"]))


@dataclass(frozen=True)
class StepMetrics:
    settling_time_s: float    # last exit from the +-2 % band of the step
    overshoot_pct: float
    rise_time_s: float        # 10 % to 90 %
    peak_force_n: float
    saturated: bool


@dataclass(frozen=True)
class TuneResult:
    gains: PidGains
    dc_gain: float                 # identified static gain [m/N]
    ultimate_gain: float           # |G(jw_u)| at the integrator-relay oscillation [m/N]
    ultimate_frequency: float      # w_u [rad/s]
    identified: ValveParams
    closed_loop_zeta: float        # damping of the dominant closed-loop pole pair
    predicted: StepMetrics         # step on the identified model


@njit(cache=True)
def _relay_run(coeffs: np.ndarray, u0: float, n_settle: int, bias: float, amp: float,
               hyst: float, integrate: bool, dt: float, n: int
               ) -> tuple[np.ndarray, np.ndarray, float]:
    """Relay experiment on the open valve around the rest point of force ``u0``.

    The PID gains are zero, so the valve force is whatever is held in the integrator slot. The
    valve first settles under ``u0`` for ``n_settle`` samples; its GAP g0 is the relay's
    reference. Returns GAP and force deviations from (g0, u0) during the relay, and g0.
    """
    state = np.zeros(6)
    state[INTEGRATOR] = u0
    for _ in range(n_settle):
        valve_pid_step(state, coeffs, 0.0, 0.0)
    g0 = state[GAP]
    gaps = np.empty(n)
    forces = np.empty(n)
    out = 1.0
    du = 0.0
    for k in range(n):
        e = g0 - state[GAP]
        if e > hyst:
            out = 1.0
        elif e < -hyst:
            out = -1.0
        if integrate:
            du += amp * out * dt
        else:
            du = bias + amp * out
        state[INTEGRATOR] = u0 + du
        valve_pid_step(state, coeffs, 0.0, 0.0)
        forces[k] = du
        gaps[k] = state[GAP] - g0
    return gaps, forces, g0


def _whole_periods(x: np.ndarray, cycles: int) -> slice:
    """Indices spanning the last ``cycles`` whole periods (upward mean crossings) of ``x``."""
    tail = x[len(x) // 2:]
    s = np.signbit(tail - tail.mean())
    ups = np.flatnonzero(s[:-1] & ~s[1:]) + len(x) // 2
    if len(ups) < 3:
        raise RuntimeError("relay test did not oscillate")
    ups = ups[-min(cycles, len(ups) - 1) - 1:]
    return slice(int(ups[0]), int(ups[-1]))


def relay_identify(valve: ValveParams, spec: TuneSpec) -> tuple[float, complex, float]:
    """(DC gain, G(jw_u), w_u) from the two relay experiments on the valve model."""
    coeffs = pack_valve_loop(valve, PidGains(0.0, 0.0, 0.0, spec.derivative_filter))
    dt = valve.dt
    u0 = 0.2 * valve.force_limit                    # rest point near mid GAP
    n_settle = int(round(0.1 / dt))
    n = int(round(spec.relay_cycles * 4 * 2 * math.pi / valve.wn / dt)) + 2000
    amp = spec.relay_amplitude
    g, u, g0 = _relay_run(coeffs, u0, n_settle, 0.0, 0.0, 0.0, False, dt, 1)
    hyst = 0.05 * amp * g0 / u0                     # 5 % of the expected static swing
    g, u, _ = _relay_run(coeffs, u0, n_settle, 0.3 * amp, amp, hyst, False, dt, n)
    w = _whole_periods(g, spec.relay_cycles)
    dc_gain = float(g[w].sum() / u[w].sum())
    # near resonance the valve amplifies ~1/(2 zeta): a 20x smaller force swing keeps the GAP
    # excursion of both tests alike (and away from the seat)
    g, u, _ = _relay_run(coeffs, u0, n_settle, 0.0, 0.05 * amp * valve.wn, 0.0, True, dt, n)
    w = _whole_periods(g, spec.relay_cycles)
    period = (w.stop - w.start) * dt / spec.relay_cycles
    omega = 2 * math.pi / period
    phasor = np.exp(-1j * omega * dt * np.arange(w.stop - w.start))
    # g[k] is sampled at the end of the sample in which u[k] is held: the held force's fundamental
    # lags its samples by dt/2 (amplitude sinc(w dt/2)) and GAP is read dt later.
    x = omega * dt / 2
    hold = np.exp(-1j * x) * math.sin(x) / x
    gain = complex(np.dot(g[w] - g[w].mean(), phasor) * np.exp(1j * omega * dt)
                   / (np.dot(u[w] - u[w].mean(), phasor) * hold))
    return dc_gain, gain, omega


def _trajectory(valve: ValveParams, gains: PidGains, gap0: float, gap1: float, n: int,
                f_valve: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    coeffs = pack_valve_loop(valve, gains)
    return _run_steps(initial_state(coeffs, gap0, f_valve), coeffs, gap1, f_valve, n)


@njit(cache=True)
def _run_steps(state: np.ndarray, coeffs: np.ndarray, gap_ref: float, f_valve: float,
               n: int) -> tuple[np.ndarray, np.ndarray]:
    gaps = np.empty(n + 1)
    forces = np.empty(n + 1)
    gaps[0] = state[GAP]
    forces[0] = state[5]
    for k in range(n):
        forces[k + 1] = valve_pid_step(state, coeffs, gap_ref, f_valve)
        gaps[k + 1] = state[GAP]
    return gaps, forces


def step_trajectory(valve: ValveParams, gains: PidGains, gap0: float = _STEP_FROM,
                    gap1: float = _STEP_TO, duration: float = 0.01,
                    f_valve: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time [s], GAP [m] and PZT force [N] of a GAP_ref step from rest at ``gap0``."""
    n = int(round(duration / valve.dt))
    gaps, forces = _trajectory(valve, gains, gap0, gap1, n, f_valve)
    return np.arange(n + 1) * valve.dt, gaps, forces


def metrics(t: np.ndarray, gap: np.ndarray, force: np.ndarray, gap0: float, gap1: float,
            force_limit: float) -> StepMetrics:
    """Step metrics of a sampled response (settling is inf if it never stays in the band)."""
    y = (gap - gap0) / (gap1 - gap0)
    outside = np.flatnonzero(np.abs(y - 1) > 0.02)
    settling = 0.0 if len(outside) == 0 else (
        math.inf if outside[-1] == len(y) - 1 else float(t[outside[-1] + 1]))
    above10, above90 = np.flatnonzero(y >= 0.1), np.flatnonzero(y >= 0.9)
    rise = float(t[above90[0]] - t[above10[0]]) if len(above90) else math.inf
    return StepMetrics(settling, float(max(0.0, 100 * (y.max() - 1))), rise,
                       float(np.abs(force).max()),
                       bool(np.any(np.abs(force) >= force_limit * (1 - 1e-12))))


def step_response(valve: ValveParams, gains: PidGains, gap0: float = _STEP_FROM,
                  gap1: float = _STEP_TO, duration: float = 0.01) -> StepMetrics:
    """Metrics of a GAP_ref step with the firmware's discrete loop (F_valve = 0)."""
    t, g, f = step_trajectory(valve, gains, gap0, gap1, duration)
    return metrics(t, g, f, gap0, gap1, valve.force_limit)


def closed_loop_poles(valve: ValveParams, gains: PidGains) -> np.ndarray:
    """Continuous closed-loop poles: MV s^3 + (CV + KD) s^2 + (KV + KP) s + KI (filter omitted)."""
    return np.roots([valve.mv, valve.cv + gains.kd, valve.kv + gains.kp, gains.ki])


def dominant_zeta(valve: ValveParams, gains: PidGains) -> float:
    """Smallest damping ratio of the closed-loop complex poles (1 if all are real)."""
    poles = closed_loop_poles(valve, gains)
    pair = poles[np.abs(poles.imag) > 1e-9 * np.abs(poles)]
    return float(np.min(-pair.real / np.abs(pair))) if len(pair) else 1.0


def _desired(t: np.ndarray, zeta: float, omega: float) -> np.ndarray:
    wd = omega * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * omega * t) * (np.cos(wd * t) + zeta * omega / wd * np.sin(wd * t))


@functools.lru_cache(maxsize=8)
def autotune(valve: ValveParams, spec: TuneSpec) -> TuneResult:
    """Relay identification then gain search on the identified model (cached in-process)."""
    dc, g_u, w_u = relay_identify(valve, spec)
    ratio = dc / g_u
    wn = w_u / math.sqrt(1 - ratio.real)
    zeta_v = ratio.imag * wn / (2 * w_u)
    ident = ValveParams(mv=1 / (dc * wn**2), kv=1 / dc, cv=2 * zeta_v / (dc * wn),
                        force_limit=valve.force_limit, dt=valve.dt)
    # desired response: 2 % settling ~ 4 / (zeta w) at 80 % of the target time
    omega = 4.0 / (spec.zeta * 0.8 * spec.settling_time)
    n = int(round(5 * spec.settling_time / valve.dt))
    t = np.arange(n + 1) * valve.dt
    target = _desired(t, spec.zeta, omega)
    p = 3.0 * omega
    start = np.log([ident.mv * (omega**2 + 2 * spec.zeta * omega * p) - ident.kv + 1.0,
                    ident.mv * p * omega**2,
                    max(ident.mv * (p + 2 * spec.zeta * omega) - ident.cv, 1.0)])

    def gains_of(x: np.ndarray) -> PidGains:
        kp, ki, kd = np.exp(x)
        return PidGains(float(kp), float(ki), float(kd), spec.derivative_filter)

    def cost(x: np.ndarray) -> float:
        gaps, _ = _trajectory(ident, gains_of(x), _STEP_FROM, _STEP_TO, n)
        y = (gaps - _STEP_FROM) / (_STEP_TO - _STEP_FROM)
        if not np.all(np.isfinite(y)):
            return 1e12
        shortfall = max(0.0, spec.zeta - dominant_zeta(ident, gains_of(x)))
        return float(np.sum((y - target) ** 2)) + _ZETA_WEIGHT * shortfall**2

    best = minimize(cost, start, method="Nelder-Mead",
                    options={"xatol": 1e-4, "fatol": 1e-9, "maxfev": 600})
    gains = gains_of(best.x)
    return TuneResult(gains, dc, abs(g_u), w_u, ident, dominant_zeta(ident, gains),
                      step_response(ident, gains))


def resolve_gains(cfg: dict[str, Any]) -> PidGains:
    """PID gains per ``pid.gains``: autotune (default), paper or manual."""
    which = cfg["pid"]["gains"]
    if which == "autotune":
        return autotune(ValveParams.from_config(cfg), TuneSpec.from_config(cfg)).gains
    return PidGains.from_config(cfg, which)
