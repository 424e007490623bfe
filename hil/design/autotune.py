"""Relay-feedback auto-tune of the valve PID (the paper: Cardoso & Ribeiro 2003, simplified).

Identification, on the valve model simulated with the firmware's own discrete loop:

1. DC gain, biased relay with hysteresis directly on the valve: over whole oscillation periods
   K = integral(GAP) / integral(U) (Shen, Wu & Yu 1996), independent of the period.
2. Gain near the natural frequency, relay in series with an integrator: the loop then oscillates
   where the valve's phase is about -90 deg, i.e. near its natural frequency; the first Fourier
   harmonics of GAP and U over whole periods give the complex gain G(jw) there (corrected for the
   sample-and-hold timing, see :func:`relay_identify`).

A second-order model K / (s^2/wn^2 + 2 zeta s/wn + 1) through these two points gives
Re(K/G) = 1 - (w/wn)^2 and Im(K/G) = 2 zeta w/wn, hence MV, CV and KV.

Tuning, on the identified model with the same discrete PID (ZOH valve, filtered backward-Euler
derivative, saturation), Nelder-Mead on log gains of a cost aimed at both specifications:

- the squared error to a desired second-order response (damping ``pid.zeta``, 2 % settling at
  75 % of ``pid.settling_time``), as in the paper;
- a hinge penalty on every sample after 75 % of the target settling time that lies outside a
  +-1.5 % band (the 2 % band with margin): this is what makes the *simulated* settling meet the
  target, the squared error alone leaves a slow tail;
- (zeta_min - pid.zeta)^2, zeta_min the least damping of the complex closed-loop poles of the
  *digital* loop (eigenvalues z of the 5-state sampled loop, s = ln(z)/dt).

The start is a continuous pole placement with pole-zero cancellation: with P and I on the error
the reference sees the zero -KI/KP, so the real closed-loop pole is put on it,
MV (s + p)(s^2 + 2 zeta w s + w^2) with p = wv^2 / (2 zeta w), which leaves the pure second
order w^2 / (s^2 + 2 zeta w s + w^2) (a third pole *faster* than the pair leaves the zero near
0.7 w and about 20 % overshoot). The derivative filter and the sample-and-hold move these poles
a lot at dt = 65.7 us (w dt ~ 0.26), hence the refinement on the digital loop. Deterministic,
about 0.1 s.

The paper's gains (KP 3.81e2, KI 2.18e9, KD 13.13e3) read in SI units are stable in continuous
time but do not meet its own specification: closed-loop poles about -6.58e4 and -42 +- 405j
(without the derivative filter), zeta about 0.10, 2 % settling about 90 ms; and the digital loop
is unstable at dt = 65.7 us (KD dt / MV ~ 4.3: the sampled derivative overcorrects). They are kept
as the ``paper`` gain set (``hil tune`` reports them side by side).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numba import njit

from firmware_sim.valve_loop import (
    GAP,
    INTEGRATOR,
    N_STATE,
    PidGains,
    ValveLoop,
    ValveParams,
    initial_state,
    pack_valve_loop,
    valve_pid_step,
)

if TYPE_CHECKING:
    import control

_STEP_FROM, _STEP_TO = 50e-6, 150e-6
_ZETA_WEIGHT = 10.0       # weight of (zeta_min - zeta)^2
_BAND_WEIGHT = 1e4        # weight of the samples outside the band after the target time
_BAND = 0.015             # the 2 % band with margin
_TARGET_FRACTION = 0.75   # desired response and band penalty aim at 75 % of the settling spec
_WN_TS_2PCT = 6.02        # 2 % settling of a zeta = 0.707 second order, in units of 1/wn


@dataclass(frozen=True)
class TuneSpec:
    """Auto-tune targets and relay-test settings."""

    settling_time: float = 0.002
    zeta: float = 0.707
    derivative_filter: float = 10.0
    relay_amplitude: float = 20.0     # [N]
    relay_cycles: int = 12

    @classmethod
    def from_config(cls, pid: Any) -> TuneSpec:
        """From the configuration's ``pid`` record (the bench's ``PidConfig``)."""
        return cls(float(pid.settling_time), float(pid.zeta), float(pid.derivative_filter))


@dataclass(frozen=True)
class StepMetrics:
    settling_time_s: float    # last exit from the +-2 % band of the step
    overshoot_pct: float
    rise_time_s: float        # 10 % to 90 %
    peak_force_n: float
    saturated: bool


@dataclass(frozen=True)
class ContinuousMetrics:
    """Step of GAP_ref -> GAP of the continuous loop (python-control ``step_info``)."""

    stable: bool
    settling_time_s: float    # 2 %, inf if unstable
    overshoot_pct: float
    zeta: float               # least damping of the complex closed-loop poles (1 if none)
    poles: tuple[complex, ...]


@dataclass(frozen=True)
class DigitalMetrics:
    """The firmware's sampled loop at one dt: linear stability, damping, simulated step."""

    dt: float
    stable: bool              # all eigenvalues of the sampled loop inside the unit circle
    max_abs_z: float
    zeta: float               # least damping of ln(z)/dt over the complex poles
    step: StepMetrics         # simulated with saturation and the hard stop


@dataclass(frozen=True)
class TuneResult:
    gains: PidGains
    dc_gain: float                 # identified static gain [m/N]
    ultimate_gain: float           # |G(jw_u)| at the integrator-relay oscillation [m/N]
    ultimate_frequency: float      # w_u [rad/s]
    identified: ValveParams
    closed_loop_zeta: float        # least damping of the digital closed-loop poles (identified)
    predicted: StepMetrics         # step on the identified model


@njit(cache=True)
def _relay_run(loop: ValveLoop, u0: float, n_settle: int, bias: float, amp: float,
               hyst: float, integrate: bool, dt: float, n: int
               ) -> tuple[np.ndarray, np.ndarray, float]:
    """Relay experiment on the open valve around the rest point of force ``u0``.

    The PID gains are zero, so the valve force is whatever is held in the integrator slot. The
    valve first settles under ``u0`` for ``n_settle`` samples; its GAP g0 is the relay's
    reference. Returns GAP and force deviations from (g0, u0) during the relay, and g0.
    """
    state = np.zeros(N_STATE)
    state[INTEGRATOR] = u0
    for _ in range(n_settle):
        valve_pid_step(state, loop, 0.0, 0.0)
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
        valve_pid_step(state, loop, 0.0, 0.0)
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
    loop = pack_valve_loop(valve, PidGains(0.0, 0.0, 0.0, spec.derivative_filter))
    dt = valve.dt
    u0 = 0.2 * valve.force_limit                    # rest point near mid GAP
    n_settle = int(round(0.1 / dt))
    n = int(round(spec.relay_cycles * 4 * 2 * math.pi / valve.wn / dt)) + 2000
    amp = spec.relay_amplitude
    g, u, g0 = _relay_run(loop, u0, n_settle, 0.0, 0.0, 0.0, False, dt, 1)
    hyst = 0.05 * amp * g0 / u0                     # 5 % of the expected static swing
    g, u, _ = _relay_run(loop, u0, n_settle, 0.3 * amp, amp, hyst, False, dt, n)
    w = _whole_periods(g, spec.relay_cycles)
    dc_gain = float(g[w].sum() / u[w].sum())
    # near resonance the valve amplifies ~1/(2 zeta): a 20x smaller force swing keeps the GAP
    # excursion of both tests alike (and away from the seat)
    g, u, _ = _relay_run(loop, u0, n_settle, 0.0, 0.05 * amp * valve.wn, 0.0, True, dt, n)
    w = _whole_periods(g, spec.relay_cycles)
    period = (w.stop - w.start) * dt / spec.relay_cycles
    omega = 2 * math.pi / period
    phasor = np.exp(-1j * omega * dt * np.arange(w.stop - w.start))
    # Timing, with t_k = k dt: u[k] is held over [t_k, t_k + dt], so the held force's fundamental
    # is the samples' one delayed by dt/2 with amplitude sinc(w dt/2); g[k] is read at t_k + dt,
    # so the samples' fundamental leads the continuous GAP's by w dt. G = Y e^{-jw dt} / (U hold).
    x = omega * dt / 2
    hold = np.exp(-1j * x) * math.sin(x) / x
    gain = complex(np.dot(g[w] - g[w].mean(), phasor) * np.exp(-1j * omega * dt)
                   / (np.dot(u[w] - u[w].mean(), phasor) * hold))
    return dc_gain, gain, omega


def identified_model(valve: ValveParams, dc: float, g_u: complex, w_u: float) -> ValveParams:
    """MV, CV, KV of the second order through the DC gain and G(jw_u)."""
    ratio = dc / g_u
    wn = w_u / math.sqrt(1 - ratio.real)
    zeta_v = ratio.imag * wn / (2 * w_u)
    return ValveParams(mv=1 / (dc * wn**2), kv=1 / dc, cv=2 * zeta_v / (dc * wn),
                       force_limit=valve.force_limit, dt=valve.dt)


def _trajectory(valve: ValveParams, gains: PidGains, gap0: float, gap1: float, n: int,
                f_valve: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    loop = pack_valve_loop(valve, gains)
    return _run_steps(initial_state(loop, gap0, f_valve), loop, gap1, f_valve, n)


@njit(cache=True)
def _run_steps(state: np.ndarray, loop: ValveLoop, gap_ref: float, f_valve: float,
               n: int) -> tuple[np.ndarray, np.ndarray]:
    gaps = np.empty(n + 1)
    forces = np.empty(n + 1)
    gaps[0] = state[GAP]
    forces[0] = state[5]
    for k in range(n):
        forces[k + 1] = valve_pid_step(state, loop, gap_ref, f_valve)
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
    outside = np.flatnonzero(~(np.abs(y - 1) <= 0.02))
    settling = 0.0 if len(outside) == 0 else (
        math.inf if outside[-1] == len(y) - 1 else float(t[outside[-1] + 1]))
    above10, above90 = np.flatnonzero(y >= 0.1), np.flatnonzero(y >= 0.9)
    rise = float(t[above90[0]] - t[above10[0]]) if len(above90) else math.inf
    return StepMetrics(settling, float(max(0.0, 100 * (np.nanmax(y) - 1))), rise,
                       float(np.abs(force).max()),
                       bool(np.any(np.abs(force) >= force_limit * (1 - 1e-12))))


def step_response(valve: ValveParams, gains: PidGains, gap0: float = _STEP_FROM,
                  gap1: float = _STEP_TO, duration: float = 0.01) -> StepMetrics:
    """Metrics of a GAP_ref step with the firmware's discrete loop (F_valve = 0)."""
    t, g, f = step_trajectory(valve, gains, gap0, gap1, duration)
    return metrics(t, g, f, gap0, gap1, valve.force_limit)


# ---------------------------------------------------------------- digital (sampled) loop

def digital_loop(valve: ValveParams, gains: PidGains) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Gamma) of the unsaturated firmware loop, x[k+1] = Phi x[k] + Gamma GAP_ref.

    State x = [GAP, RATE, INTEGRATOR, DERIVATIVE, PREV_GAP], exactly what
    :func:`~firmware_sim.valve_loop.valve_pid_step` computes while the force is not limited.
    """
    ad, bd = valve.zoh()
    tf = 1.0 / (gains.derivative_filter * valve.wn)
    a = tf / (tf + valve.dt)
    kdg = gains.kd / (tf + valve.dt)
    kidt = gains.ki * valve.dt
    u = np.array([-gains.kp - kdg, 0.0, 1.0, a, kdg])     # u = u . x + kp GAP_ref
    phi = np.zeros((5, 5))
    phi[:2] = np.outer(bd, u)
    phi[:2, :2] += ad
    phi[2] = [-kidt, 0.0, 1.0, 0.0, 0.0]
    phi[3] = [-kdg, 0.0, 0.0, a, kdg]
    phi[4] = [1.0, 0.0, 0.0, 0.0, 0.0]
    gamma = np.array([bd[0] * gains.kp, bd[1] * gains.kp, kidt, 0.0, 0.0])
    return phi, gamma


def _least_damping(poles: np.ndarray, nyquist: float = math.inf) -> float:
    """Smallest zeta of the complex poles (those on the Nyquist line are real z < 0: skipped)."""
    pair = poles[(np.abs(poles.imag) > 1e-9 * np.abs(poles)) & (np.abs(poles.imag) < 0.999 * nyquist)]
    return float(np.min(-pair.real / np.abs(pair))) if len(pair) else 1.0


def digital_poles(valve: ValveParams, gains: PidGains) -> np.ndarray:
    """Eigenvalues z of the sampled loop."""
    return np.linalg.eigvals(digital_loop(valve, gains)[0])


def digital_zeta(valve: ValveParams, gains: PidGains) -> float:
    """Least damping of the sampled loop's poles as s = ln(z)/dt; -1 if unstable."""
    z = digital_poles(valve, gains)
    if np.max(np.abs(z)) >= 1.0:
        return -1.0
    z = z[np.abs(z) > 1e-300]                              # a pole at z = 0 is infinitely fast
    return _least_damping(np.log(z.astype(complex)) / valve.dt, math.pi / valve.dt)


def digital_metrics(valve: ValveParams, gains: PidGains, duration: float = 0.2) -> DigitalMetrics:
    z = digital_poles(valve, gains)
    return DigitalMetrics(valve.dt, bool(np.max(np.abs(z)) < 1.0), float(np.max(np.abs(z))),
                          digital_zeta(valve, gains), step_response(valve, gains, duration=duration))


# ---------------------------------------------------------------- continuous loop

def continuous_loop(valve: ValveParams, gains: PidGains, filtered: bool = True) -> control.TransferFunction:
    """GAP_ref -> GAP of the continuous loop: P and I on the error, D (filtered) on -GAP."""
    import control  # python-control (and the matplotlib it loads) only for `hil tune`

    s = control.tf("s")
    plant = 1 / (valve.mv * s**2 + valve.cv * s + valve.kv)
    c_pi = gains.kp + gains.ki / s
    tf = 1.0 / (gains.derivative_filter * valve.wn)
    c_d = gains.kd * s / (tf * s + 1) if filtered else gains.kd * s
    return control.minreal(plant * c_pi / (1 + plant * (c_pi + c_d)), verbose=False)


def continuous_metrics(valve: ValveParams, gains: PidGains, filtered: bool = True) -> ContinuousMetrics:
    """2 % settling, overshoot and least pole damping of the continuous closed loop."""
    import control

    loop = continuous_loop(valve, gains, filtered)
    poles = np.asarray(control.poles(loop))
    stable = bool(np.all(poles.real < 0))
    if stable:
        info = control.step_info(loop, SettlingTimeThreshold=0.02)
        ts, os_ = float(info["SettlingTime"]), float(info["Overshoot"])
    else:
        ts, os_ = math.inf, math.inf
    return ContinuousMetrics(stable, ts, os_, _least_damping(poles),
                             tuple(complex(p) for p in sorted(poles, key=lambda p: (p.real, p.imag))))




# ---------------------------------------------------------------- tuning

def _desired(t: np.ndarray, zeta: float, omega: float) -> np.ndarray:
    wd = omega * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * omega * t) * (np.cos(wd * t) + zeta * omega / wd * np.sin(wd * t))


def cancellation_gains(valve: ValveParams, zeta: float, omega: float,
                       derivative_filter: float) -> PidGains:
    """Continuous pole placement MV (s + p)(s^2 + 2 zeta w s + w^2), p on the zero -KI/KP."""
    p = valve.kv / valve.mv / (2 * zeta * omega)
    return PidGains(valve.mv * (omega**2 + 2 * zeta * omega * p) - valve.kv,
                    valve.mv * p * omega**2,
                    max(valve.mv * (p + 2 * zeta * omega) - valve.cv, 1.0), derivative_filter)


def tune_gains(model: ValveParams, spec: TuneSpec) -> PidGains:
    """The gains meeting ``spec`` on ``model`` with the firmware's discrete loop."""
    from scipy.optimize import minimize

    target_ts = _TARGET_FRACTION * spec.settling_time
    omega = _WN_TS_2PCT / target_ts
    n = int(round(5 * spec.settling_time / model.dt))
    t = np.arange(n + 1) * model.dt
    target = _desired(t, spec.zeta, omega)
    late = t >= target_ts
    scale = model.dt / target_ts
    start = cancellation_gains(model, spec.zeta, omega, spec.derivative_filter)

    def gains_of(x: np.ndarray) -> PidGains:
        kp, ki, kd = np.exp(x)
        return PidGains(float(kp), float(ki), float(kd), spec.derivative_filter)

    def cost(x: np.ndarray) -> float:
        g = gains_of(x)
        zeta = digital_zeta(model, g)
        if zeta < 0:
            return 1e6
        gaps, _ = _trajectory(model, g, _STEP_FROM, _STEP_TO, n)
        y = (gaps - _STEP_FROM) / (_STEP_TO - _STEP_FROM)
        if not np.all(np.isfinite(y)):
            return 1e6
        outside = np.maximum(0.0, np.abs(y[late] - 1) - _BAND)
        return (float(np.sum((y - target) ** 2)) * scale
                + _BAND_WEIGHT * float(np.sum(outside**2)) * scale
                + _ZETA_WEIGHT * (zeta - spec.zeta) ** 2)

    best = minimize(cost, np.log([start.kp, start.ki, start.kd]), method="Nelder-Mead",
                    options={"xatol": 1e-4, "fatol": 1e-10, "maxfev": 800})
    return gains_of(best.x)


@functools.lru_cache(maxsize=8)
def autotune(valve: ValveParams, spec: TuneSpec) -> TuneResult:
    """Relay identification then gain search on the identified model (cached in-process)."""
    dc, g_u, w_u = relay_identify(valve, spec)
    ident = identified_model(valve, dc, g_u, w_u)
    gains = tune_gains(ident, spec)
    return TuneResult(gains, dc, abs(g_u), w_u, ident, digital_zeta(ident, gains),
                      step_response(ident, gains))


def _cache_file(valve: ValveParams, spec: TuneSpec) -> Path:
    """Where the gains tuned for (valve, spec) are kept, beside numba's cache of this package.

    The name hashes the inputs, this module's and the loop's source and the numpy/scipy versions,
    so an edit of any of them misses the cache (as numba's ``cache=True`` does)."""
    import scipy

    h = hashlib.sha256(repr((valve, spec, np.__version__, scipy.__version__)).encode())
    h.update(_sources())
    return Path(__file__).with_name("__pycache__") / f"autotune-{h.hexdigest()[:24]}.json"


@functools.cache
def _sources() -> bytes:
    """This module's and the loop's source, read once per process (every emulated ECU's start
    looks its gains up)."""
    import firmware_sim.valve_loop as loop

    return b"".join(Path(m).read_bytes() for m in (__file__, loop.__file__))


def tuned_gains(valve: ValveParams, spec: TuneSpec) -> PidGains:
    """:func:`autotune`'s gains, read from a file cache when this exact tuning ran before.

    Every bench process (ECU, runner's comparison) needs them at start-up, and the tuning takes
    0.5-2.5 s of CPU each time; the file holds the same floats (JSON round-trips them exactly).
    An unwritable cache (a read-only install) only means tuning every time."""
    path = _cache_file(valve, spec)
    try:
        return PidGains(**json.loads(path.read_text()))
    except (OSError, ValueError, TypeError):
        pass
    gains = autotune(valve, spec).gains
    try:
        path.parent.mkdir(exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(dataclasses.asdict(gains)))
        os.replace(tmp, path)
    except OSError:
        pass
    return gains


def resolve_gains(valve: ValveParams, pid: Any) -> PidGains:
    """PID gains per ``pid.gains`` of the configuration's ``pid`` record: autotune (default, on
    ``valve``), paper or manual."""
    if pid.gains == "autotune":
        return tuned_gains(valve, TuneSpec.from_config(pid))
    return PidGains.from_config(pid, pid.gains)
