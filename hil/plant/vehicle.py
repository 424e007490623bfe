"""Quarter car of the paper (Figure 4, Table 1).

Heights from static equilibrium, up positive; state x = [yS, yR, dyS, dyR]; road input
w = [yW, dyW]; relative velocity Vx = dyS - dyR; damper force F acts -F on the body, +F on the
wheel, and is F = C * Vx for a linear damper.

    MS ddyS = -KS (yS - yR) - F
    MR ddyR =  KS (yS - yR) + F - KP (yR - yW) - CP (dyR - dyW)

The control input u of the LQR is an additional damper force in the same sense as F, so that
dC = u / Vx (paper, STEP 3): xdot = A(C) x + B u + E w with B = [0, 0, -1/MS, 1/MR].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from hil.config_types import VehicleConfig
from hil.plant.direct import DirectArrays, direct_bellows_force, direct_coefficient


class CarParams(NamedTuple):
    """Table 1's quarter car as the per-step kernels take it."""

    ms: float
    mr: float
    ks: float
    kp: float
    cp: float


@dataclass(frozen=True)
class QuarterCar:
    ms: float
    mr: float
    ks: float
    kp: float
    cp: float

    @classmethod
    def from_config(cls, v: VehicleConfig) -> QuarterCar:
        return cls(v.ms, v.mr, v.ks, v.kp, v.cp)

    def a(self, c: float) -> np.ndarray:
        """Dynamic matrix A(C) with a linear damper of coefficient ``c`` [Ns/m]."""
        ms, mr, ks, kp, cp = self.ms, self.mr, self.ks, self.kp, self.cp
        return np.array([
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [-ks / ms, ks / ms, -c / ms, c / ms],
            [ks / mr, -(ks + kp) / mr, c / mr, -(c + cp) / mr],
        ])

    def b(self) -> np.ndarray:
        """Input matrix of an extra damper force u (column)."""
        return np.array([[0.0], [0.0], [-1.0 / self.ms], [1.0 / self.mr]])

    def e(self) -> np.ndarray:
        """Road input matrix for w = [yW, dyW]."""
        return np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [self.kp / self.mr, self.cp / self.mr]])

    def packed(self) -> CarParams:
        return CarParams(self.ms, self.mr, self.ks, self.kp, self.cp)


@njit(cache=True, inline="always")
def damper_force(damper: DirectArrays, gap: float, c_fixed: float, vx: float) -> float:
    """Bellows force: the direct model at ``gap``, or C_fixed * Vx when ``c_fixed`` > 0 (the
    passive case, valve not modelled)."""
    if c_fixed > 0.0:
        return c_fixed * vx
    return direct_bellows_force(damper, gap, vx)


@njit(cache=True, inline="always")
def _accel(car: CarParams, ys: float, yr: float, dys: float, dyr: float, f: float, yw: float,
           dyw: float) -> tuple:
    """(ddyS, ddyR) of the equations of motion with damper force ``f``."""
    spring = car.ks * (ys - yr)
    return ((-spring - f) / car.ms,
            (spring + f - car.kp * (yr - yw) - car.cp * (dyr - dyw)) / car.mr)



@njit(cache=True, inline="always")
def _rk4_linear(car: CarParams, x: np.ndarray, dt: float, c: float, road: np.ndarray, i: int,
                acc: np.ndarray) -> float:
    """One RK4 step with a linear damper F = c * Vx (all on scalars, no temporaries)."""
    y0, y1, v0, v1 = x[0], x[1], x[2], x[3]
    h2 = 0.5 * dt
    f0 = c * (v0 - v1)
    a0, b0 = _accel(car, y0, y1, v0, v1, f0, road[2 * i, 0], road[2 * i, 1])
    acc[0] = a0
    acc[1] = b0
    p0, p1, q0, q1 = y0 + h2 * v0, y1 + h2 * v1, v0 + h2 * a0, v1 + h2 * b0
    a1, b1 = _accel(car, p0, p1, q0, q1, c * (q0 - q1), road[2 * i + 1, 0], road[2 * i + 1, 1])
    r0, r1, s0, s1 = y0 + h2 * q0, y1 + h2 * q1, v0 + h2 * a1, v1 + h2 * b1
    a2, b2 = _accel(car, r0, r1, s0, s1, c * (s0 - s1), road[2 * i + 1, 0], road[2 * i + 1, 1])
    m0, m1, n0, n1 = y0 + dt * s0, y1 + dt * s1, v0 + dt * a2, v1 + dt * b2
    a3, b3 = _accel(car, m0, m1, n0, n1, c * (n0 - n1), road[2 * i + 2, 0], road[2 * i + 2, 1])
    w = dt / 6.0
    x[0] = y0 + w * (v0 + 2.0 * q0 + 2.0 * s0 + n0)
    x[1] = y1 + w * (v1 + 2.0 * q1 + 2.0 * s1 + n1)
    x[2] = v0 + w * (a0 + 2.0 * a1 + 2.0 * a2 + a3)
    x[3] = v1 + w * (b0 + 2.0 * b1 + 2.0 * b2 + b3)
    return f0


@njit(cache=True, inline="always")
def car_step(car: CarParams, x: np.ndarray, dt: float, damper: DirectArrays, gap: float, c_fixed: float,
             road: np.ndarray, i: int, acc: np.ndarray) -> float:
    """One RK4 step of the car in place.

    With ``c_fixed`` > 0 the damper is linear, F = c_fixed * Vx (passive case). Otherwise the
    direct model is evaluated once, at the start of the step, and its coefficient
    C = F_direct(GAP, Vx0) / Vx0 is held over the step with GAP (F = C * Vx at every stage): the
    fuzzy model costs ~0.15 us an evaluation, and over one paper step (65.7 us) C moves by < 0.3 %
    (the turbulent term b|Vx|/GAP^2 with |dVx| < 5 mm/s), far below the fit error of the model.

    ``road`` holds [yW, dyW] rows at half steps: row 2i is t, 2i+1 is t + dt/2, 2i+2 is t + dt.
    Returns the damper force at the start of the step; ``acc`` receives [ddyS, ddyR] there.
    """
    if c_fixed > 0.0:
        return _rk4_linear(car, x, dt, c_fixed, road, i, acc)
    vx = x[2] - x[3]
    c = direct_coefficient(damper, gap, vx)
    return _rk4_linear(car, x, dt, c, road, i, acc)


@njit(cache=True)
def car_accel(car: CarParams, x: np.ndarray, damper: DirectArrays, gap: float, c_fixed: float, yw: float,
              dyw: float, acc: np.ndarray) -> float:
    """[ddyS, ddyR] into ``acc`` at state ``x``; returns the damper force there."""
    f = damper_force(damper, gap, c_fixed, x[2] - x[3])
    acc[0], acc[1] = _accel(car, x[0], x[1], x[2], x[3], f, yw, dyw)
    return f


@njit(cache=True)
def car_tick(car: CarParams, x: np.ndarray, h: float, n_sub: int, damper: DirectArrays, gap: float,
             c_fixed: float, road: np.ndarray, i0: int, acc: np.ndarray) -> None:
    """``n_sub`` RK4 sub-steps of ``h`` from sub-step index ``i0``: one plant tick in one call."""
    for j in range(n_sub):
        car_step(car, x, h, damper, gap, c_fixed, road, i0 + j, acc)
