"""Valve position loop of the piezo-driver ECU: valve 1-DOF (eq. 5) and PID (eq. 6).

The firmware's side of the position loop: the PID law, and the valve's linear model that the
auto-tune identifies and tunes on. The valve hardware the ECU drives on the bench (this model with
the true parameters and the hydraulic force on the core) is :mod:`hil.plant.valve`.

Written like firmware: all coefficients are computed once (:func:`pack_valve_loop`) into a named
record (:class:`ValveLoop`), the loop state is a small float64 vector updated in place (indexed
by name: ``x[GAP]``), and the per-sample work is a handful of multiply-adds in an ``@njit`` kernel.

Valve, eq. (5): ``MV g'' + CV g' + KV g = U_PZT - F_valve`` with g = GAP [m], F_valve positive
closing (see :mod:`hil.plant.damper`). It is linear, so it is discretised exactly for a
zero-order-held input (matrix exponential): the closed loop has a pole near -6.6e4 rad/s, beyond
the stability limit of explicit RK4 at dt = 6.57e-5 s, while the ZOH update is exact at any dt.
GAP cannot go below 0: the core then sits on its seat, so a step that would cross 0 ends at 0
with the rate zeroed (a fully inelastic hard stop).

PID, eq. (6), on e = GAP_ref - GAP, one sample per dt, in this order:

- proportional kp·e;
- derivative kd·d/dt acting on the measurement (-GAP), not on e, so that a GAP_ref step (a new
  command every 1 ms bus tick) gives no derivative kick; filtered by a first-order low pass of
  time constant Tf = 1 / (N·wn), N = ``pid.derivative_filter``, wn = sqrt(KV/MV), discretised
  by backward Euler (stable for any Tf/dt);
- integral ki·sum(e)·dt (forward Euler: the sample's error enters the next output);
- output clamped to +-``valve.force_limit``; anti-windup by clamping (conditional integration):
  the integrator is frozen while the output is saturated and the error pushes further into the
  saturation, and it never leaves +-force_limit itself.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numba import njit
from scipy.linalg import expm

# The loop's state vector x, updated in place by the kernel.
GAP, RATE, INTEGRATOR, DERIVATIVE, PREV_GAP, FORCE = range(6)
N_STATE = 6


class ValveLoop(NamedTuple):
    """What :func:`valve_pid_step` computes with, once per valve and gains
    (:func:`pack_valve_loop`): the exact ZOH step of eq. (5) and the PID of eq. (6) at ``dt``."""

    a00: float           # Ad, the valve's state transition over dt ([g, g'])
    a01: float
    a10: float
    a11: float
    b0: float            # Bd, the held force's effect over dt
    b1: float
    kp: float            # N/m
    ki_dt: float         # ki * dt [N/m per sample]
    kd_g: float          # kd / (Tf + dt): the filtered derivative's gain on a GAP change
    d_pole: float        # Tf / (Tf + dt): the derivative filter's pole (backward Euler)
    force_limit: float   # PZT force limit [N]
    kv: float            # valve stiffness [N/m] (the force that holds a GAP)


@dataclass(frozen=True)
class ValveParams:
    """Valve core + actuator, eq. (5), and the PID sample time (``valve`` config section)."""

    mv: float
    kv: float
    cv: float
    force_limit: float
    dt: float

    @classmethod
    def from_config(cls, valve: Any) -> ValveParams:
        """From the configuration's ``valve`` record (the bench's ``ValveConfig``)."""
        return cls(**{name: float(getattr(valve, name)) for name in cls.__dataclass_fields__})

    @property
    def wn(self) -> float:
        """Natural frequency [rad/s]."""
        return math.sqrt(self.kv / self.mv)

    @property
    def zeta(self) -> float:
        return self.cv / (2.0 * math.sqrt(self.kv * self.mv))

    def zoh(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact discretisation (Ad, Bd) of x = [g, g'] for a held force input over dt."""
        a = np.array([[0.0, 1.0], [-self.kv / self.mv, -self.cv / self.mv]])
        m = np.zeros((3, 3))
        m[:2, :2] = a
        m[1, 2] = 1.0 / self.mv
        e = expm(m * self.dt)
        return e[:2, :2], e[:2, 2]


@dataclass(frozen=True)
class PidGains:
    """PID gains of eq. (6) in SI units (N/m, N/(m s), N s/m) and the derivative filter N."""

    kp: float
    ki: float
    kd: float
    derivative_filter: float = 10.0

    @classmethod
    def from_config(cls, pid: Any, gain_set: str) -> PidGains:
        """The fixed set ``pid.<gain_set>`` (``paper`` or ``manual``) of the configuration's
        ``pid`` record (the bench's ``PidConfig``)."""
        g = getattr(pid, gain_set)
        return cls(float(g.kp), float(g.ki), float(g.kd), float(pid.derivative_filter))


@functools.lru_cache(maxsize=16)
def pack_valve_loop(valve: ValveParams, gains: PidGains) -> ValveLoop:
    """The coefficients of :func:`valve_pid_step` (an immutable tuple of the frozen inputs: made
    once per process for each, the matrix exponential of :meth:`ValveParams.zoh` was most of the
    time an emulated ECU took to build)."""
    ad, bd = valve.zoh()
    tf = 1.0 / (gains.derivative_filter * valve.wn)
    (a00, a01), (a10, a11) = ad
    return ValveLoop(float(a00), float(a01), float(a10), float(a11), float(bd[0]), float(bd[1]),
                     kp=float(gains.kp), ki_dt=gains.ki * valve.dt,
                     kd_g=gains.kd / (tf + valve.dt), d_pole=tf / (tf + valve.dt),
                     force_limit=valve.force_limit, kv=valve.kv)


def initial_state(c: ValveLoop, gap0: float, f_valve: float = 0.0) -> np.ndarray:
    """The valve at rest at ``gap0``, the integrator holding it there (KV·gap0 + F_valve)."""
    hold = min(max(c.kv * gap0 + f_valve, -c.force_limit), c.force_limit)
    s = np.zeros(N_STATE)
    s[GAP] = gap0
    s[PREV_GAP] = gap0
    s[INTEGRATOR] = hold
    s[FORCE] = hold
    return s


@njit(cache=True)
def valve_pid_step(state: np.ndarray, c: ValveLoop, gap_ref: float, f_valve: float) -> float:
    """One PID sample and one exact valve step of dt; returns the PZT force [N]."""
    g = state[GAP]
    e = gap_ref - g
    d = c.d_pole * state[DERIVATIVE] - c.kd_g * (g - state[PREV_GAP])
    state[DERIVATIVE] = d
    state[PREV_GAP] = g
    fmax = c.force_limit
    v = c.kp * e + state[INTEGRATOR] + d
    u = min(max(v, -fmax), fmax)
    if not ((v > fmax and e > 0.0) or (v < -fmax and e < 0.0)):
        state[INTEGRATOR] = min(max(state[INTEGRATOR] + c.ki_dt * e, -fmax), fmax)
    f = u - f_valve
    r = state[RATE]
    g1 = c.a00 * g + c.a01 * r + c.b0 * f
    r1 = c.a10 * g + c.a11 * r + c.b1 * f
    if g1 < 0.0:
        g1 = 0.0
        r1 = 0.0
    state[GAP] = g1
    state[RATE] = r1
    state[FORCE] = u
    return u
