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

import numpy as np
from numba import njit

from hil.config import Config
from hil.models.direct import direct_bellows_force


@dataclass(frozen=True)
class QuarterCar:
    ms: float
    mr: float
    ks: float
    kp: float
    cp: float

    @classmethod
    def from_config(cls, cfg: Config) -> QuarterCar:
        v = cfg["vehicle"]
        return cls(v["ms"], v["mr"], v["ks"], v["kp"], v["cp"])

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

    def packed(self) -> np.ndarray:
        return np.array([self.ms, self.mr, self.ks, self.kp, self.cp])


@njit(cache=True)
def damper_force(damper: tuple, gap: float, c_fixed: float, vx: float) -> float:
    """Bellows force: the direct model at ``gap``, or C_fixed * Vx when ``c_fixed`` > 0 (the
    passive case, valve not modelled)."""
    if c_fixed > 0.0:
        return c_fixed * vx
    return direct_bellows_force(damper, gap, vx)


@njit(cache=True)
def _derivative(car: np.ndarray, x: np.ndarray, f: float, yw: float, dyw: float,
                out: np.ndarray) -> None:
    ms, mr, ks, kp, cp = car[0], car[1], car[2], car[3], car[4]
    spring = ks * (x[0] - x[1])
    out[0] = x[2]
    out[1] = x[3]
    out[2] = (-spring - f) / ms
    out[3] = (spring + f - kp * (x[1] - yw) - cp * (x[3] - dyw)) / mr


@njit(cache=True)
def car_step(car: np.ndarray, x: np.ndarray, dt: float, damper: tuple, gap: float, c_fixed: float,
             road: np.ndarray, i: int, acc: np.ndarray) -> float:
    """One RK4 step of the car in place; the damper force (:func:`damper_force`) is re-evaluated
    at every stage with GAP held.

    ``road`` holds [yW, dyW] rows at half steps: row 2i is t, 2i+1 is t + dt/2, 2i+2 is t + dt.
    Returns the damper force at the start of the step; ``acc`` receives [ddyS, ddyR] there.
    """
    k1 = np.empty(4)
    k2 = np.empty(4)
    k3 = np.empty(4)
    k4 = np.empty(4)
    xs = np.empty(4)
    f0 = damper_force(damper, gap, c_fixed, x[2] - x[3])
    _derivative(car, x, f0, road[2 * i, 0], road[2 * i, 1], k1)
    acc[0] = k1[2]
    acc[1] = k1[3]
    for j in range(4):
        xs[j] = x[j] + 0.5 * dt * k1[j]
    f = damper_force(damper, gap, c_fixed, xs[2] - xs[3])
    _derivative(car, xs, f, road[2 * i + 1, 0], road[2 * i + 1, 1], k2)
    for j in range(4):
        xs[j] = x[j] + 0.5 * dt * k2[j]
    f = damper_force(damper, gap, c_fixed, xs[2] - xs[3])
    _derivative(car, xs, f, road[2 * i + 1, 0], road[2 * i + 1, 1], k3)
    for j in range(4):
        xs[j] = x[j] + dt * k3[j]
    f = damper_force(damper, gap, c_fixed, xs[2] - xs[3])
    _derivative(car, xs, f, road[2 * i + 2, 0], road[2 * i + 2, 1], k4)
    for j in range(4):
        x[j] += dt / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    return f0


@njit(cache=True)
def car_accel(car: np.ndarray, x: np.ndarray, damper: tuple, gap: float, c_fixed: float, yw: float,
              dyw: float, acc: np.ndarray) -> float:
    """[ddyS, ddyR] into ``acc`` at state ``x``; returns the damper force there."""
    d = np.empty(4)
    f = damper_force(damper, gap, c_fixed, x[2] - x[3])
    _derivative(car, x, f, yw, dyw, d)
    acc[0] = d[2]
    acc[1] = d[3]
    return f


@njit(cache=True)
def car_tick(car: np.ndarray, x: np.ndarray, h: float, n_sub: int, damper: tuple, gap: float,
             c_fixed: float, road: np.ndarray, i0: int, acc: np.ndarray) -> None:
    """``n_sub`` RK4 sub-steps of ``h`` from sub-step index ``i0``: one plant tick in one call."""
    for j in range(n_sub):
        car_step(car, x, h, damper, gap, c_fixed, road, i0 + j, acc)
