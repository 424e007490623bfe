"""STEP 1 of the paper, off-line: the LQR gain on A(C_min), and the Kalman estimator of the LQG.

Two weightings are offered (``lqr.q_set``):

* ``text`` (default): a diagonal Q on [yS, yR, dyS, dyR] that weights the body velocity most, as
  the paper's text requires ("the car body velocity must be reduced by the control action").
* ``paper``: the diagonal Q, on the state [yS - yR, dyR, yR, dyS - dyR], that reproduces the
  magnitudes of the paper's garbled gain vector (61.91, 72.95, 8355.97, 8075.16); for a
  single-input LQR a gain maps to one diagonal Q, and this is the only sign assignment with all
  weights >= 0. It does not weight body velocity most.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hil.config_types import DamperConfig, KalmanConfig, LqrConfig, VehicleConfig
from hil.plant.vehicle import QuarterCar

# z = T x with z = [yS - yR, dyR, yR, dyS - dyR]: the ordering the paper's gains refer to.
PAPER_ORDER = np.array([
    [1.0, -1.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, -1.0],
])


@dataclass(frozen=True)
class LqrDesign:
    """u = -K x on x = [yS, yR, dyS, dyR]; u is an extra damper force [N]."""

    k: np.ndarray            # (4,)
    q: np.ndarray            # (4, 4), on x
    r: float
    poles: np.ndarray        # closed-loop eigenvalues of A(C_min) - B K
    c_design: float
    q_set: str

    @property
    def k_paper_order(self) -> np.ndarray:
        """K expressed on [yS - yR, dyR, yR, dyS - dyR], to compare with the paper."""
        return self.k @ np.linalg.inv(PAPER_ORDER)

    def report(self) -> dict:
        return {"q_set": self.q_set, "r": self.r, "c_design": self.c_design,
                "K": self.k.tolist(), "K_paper_order": self.k_paper_order.tolist(),
                "Q_diag": np.diag(self.q).tolist(),
                "poles": [[p.real, p.imag] for p in self.poles]}


def design_lqr(car: QuarterCar, c_design: float, q: np.ndarray, r: float, q_set: str) -> LqrDesign:
    """Solve the LQR on A(c_design): K = R^-1 B^T P, P from the continuous algebraic Riccati
    equation; raises ValueError if (A, B) is not controllable.

    scipy's Riccati solver, not python-control's ``lqr`` (tests/test_lqr.py checks the two agree):
    the controller node designs this at every start, and importing python-control (scipy.signal,
    matplotlib) was half of that start's CPU."""
    from scipy.linalg import solve_continuous_are

    a, b = car.a(c_design), car.b()
    n = a.shape[0]
    rank = np.linalg.matrix_rank(np.hstack([np.linalg.matrix_power(a, i) @ b for i in range(n)]))
    if rank < n:
        raise ValueError(f"(A, B) is not controllable: rank {rank} < {n}")
    p = solve_continuous_are(a, b, q, np.array([[r]]))
    k = (b.T @ p / r).ravel()
    return LqrDesign(k, q, r, np.linalg.eigvals(a - np.outer(b, k)), c_design, q_set)


def lqr_from_config(vehicle: VehicleConfig, damper: DamperConfig, lq: LqrConfig) -> LqrDesign:
    if lq.q_set == "text":
        q = np.diag(lq.q_text)
    else:
        q = PAPER_ORDER.T @ np.diag(lq.q_paper) @ PAPER_ORDER
    return design_lqr(QuarterCar.from_config(vehicle), damper.c_min, q, lq.r, lq.q_set)


class KalmanDesign(NamedTuple):
    """Current-estimate Kalman filter on xa = [yS, yR, dyS, dyR, yW] at period ``period``.

    The road height is a first-order Gauss-Markov process, dyW = -yW / tau + w (w white, of
    intensity ``road_velocity_psd``): the road returns to its mean. A random walk (tau -> inf)
    would leave a common shift of yS, yR and yW unobservable from these relative sensors, and
    the LQR gain on yR (12 258 N/m for the text Q) would act on an estimate that drifts. The
    damper force F is a known input (from the reported GAP and the measured Vx); the sensors
    y = [yS - yR, ddyS, ddyR] have white noise of the configured standard deviations.
    """

    ad: np.ndarray      # (5, 5)
    bd: np.ndarray      # (5,)   input F
    c: np.ndarray       # (3, 5)
    d: np.ndarray       # (3,)   feed-through of F
    m: np.ndarray       # (5, 3) measurement-update gain
    noise_std: np.ndarray  # (3,)
    period: float


def design_kalman(car: QuarterCar, period: float, noise_std: np.ndarray,
                  road_velocity_psd: float, road_correlation_time: float) -> KalmanDesign:
    import control

    ms, mr, kp, cp = car.ms, car.mr, car.kp, car.cp
    aa = np.zeros((5, 5))
    aa[:4, :4] = car.a(0.0)
    aa[3, 4] = kp / mr
    aa[4, 4] = -1.0 / road_correlation_time
    ba = np.array([0.0, 0.0, -1.0 / ms, 1.0 / mr, 0.0])
    g = np.array([[0.0], [0.0], [0.0], [cp / mr], [1.0]])
    c = np.vstack([[1.0, -1.0, 0.0, 0.0, 0.0], aa[2], aa[3]])
    d = np.array([0.0, ba[2], ba[3]])
    sys_d = control.c2d(control.ss(aa, np.column_stack([ba, g]), c, np.column_stack([d, [0, 0, 0]])),
                        period, method="zoh")
    ad, bd_all = np.asarray(sys_d.A), np.asarray(sys_d.B)
    qn = np.array([[road_velocity_psd / period]])
    rn = np.diag(noise_std ** 2)
    _, p_prior, _ = control.dlqe(ad, bd_all[:, 1:2], c, qn, rn)
    m = p_prior @ c.T @ np.linalg.inv(c @ p_prior @ c.T + rn)
    return KalmanDesign(ad, bd_all[:, 0].copy(), c, d, m, noise_std, period)


def kalman_from_config(vehicle: VehicleConfig, k: KalmanConfig, period: float) -> KalmanDesign:
    std = np.array([k.deflection_noise, k.acc_body_noise, k.acc_wheel_noise])
    return design_kalman(QuarterCar.from_config(vehicle), period, std, k.road_velocity_psd,
                         k.road_correlation_time)
