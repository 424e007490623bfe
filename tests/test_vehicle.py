"""Quarter car: matrices, the RK4 kernel against scipy, equilibrium and passive energy decay."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hil.config import load
from hil.config_types import BumpConfig
from hil.plant.direct import load_direct_model
from hil.plant.road import hanning_bumps
from hil.plant.vehicle import QuarterCar, car_accel, car_step, car_tick

DT = 6.57e-5


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load()


@pytest.fixture(scope="module")
def car(cfg) -> QuarterCar:
    return QuarterCar.from_config(cfg.vehicle)


@pytest.fixture(scope="module")
def damper(cfg) -> tuple:
    return load_direct_model(cfg.damper).packed


def _run(car, damper, x0, road, n, c=2000.0, gap=0.0, dt=DT):
    x = np.array(x0, dtype=float)
    acc = np.zeros(2)
    xs = np.empty((n, 4))
    for i in range(n):
        car_step(car.packed(), x, dt, damper, gap, c, road, i, acc)
        xs[i] = x
    return xs


def test_matrices_follow_the_equations(car) -> None:
    a, b, e = car.a(1000.0), car.b().ravel(), car.e()
    x = np.array([0.01, -0.002, 0.1, -0.3])
    w = np.array([0.004, 0.2])
    u = 50.0
    vx = x[2] - x[3]
    f = 1000.0 * vx + u
    dds = (-car.ks * (x[0] - x[1]) - f) / car.ms
    ddr = (car.ks * (x[0] - x[1]) + f - car.kp * (x[1] - w[0]) - car.cp * (x[3] - w[1])) / car.mr
    np.testing.assert_allclose(a @ x + b * u + e @ w, [x[2], x[3], dds, ddr], rtol=1e-12)


def test_equilibrium_stays_at_rest(car, damper) -> None:
    road = np.zeros((2 * 2000 + 1, 2))
    for c, gap in ((2000.0, 0.0), (0.0, 1e-4)):     # linear, and the direct model
        xs = _run(car, damper, np.zeros(4), road, 2000, c=c, gap=gap)
        assert np.all(xs == 0.0)


def test_passive_energy_decays_monotonically(car, damper) -> None:
    n = int(2.0 / DT)
    road = np.zeros((2 * n + 1, 2))
    xs = _run(car, damper, [0.01, 0.0, 0.0, 0.0], road, n)
    energy = (0.5 * car.ms * xs[:, 2] ** 2 + 0.5 * car.mr * xs[:, 3] ** 2
              + 0.5 * car.ks * (xs[:, 0] - xs[:, 1]) ** 2 + 0.5 * car.kp * xs[:, 1] ** 2)
    e0 = 0.5 * car.ks * 0.01 ** 2
    assert np.all(np.diff(energy) <= 1e-12 * e0)
    assert energy[-1] < 0.01 * e0          # C = 2000 is well damped: < 1 % left after 2 s


def test_rk4_matches_solve_ivp_on_a_bump(car, damper) -> None:
    road = hanning_bumps((BumpConfig(2.0, 0.02, 1.5),), 80 / 3.6)
    n = int(0.6 / DT)
    xs = _run(car, damper, np.zeros(4), road.half_steps(DT, n), n)
    a, e = car.a(2000.0), car.e()

    def rhs(t, x):
        yw, dyw = road.at(t)
        return a @ x + e @ np.array([yw, dyw])

    t = DT * np.arange(1, n + 1)
    ref = solve_ivp(rhs, (0.0, t[-1]), np.zeros(4), t_eval=t, method="DOP853", rtol=1e-10,
                    atol=1e-13, max_step=5e-4)
    scale = np.max(np.abs(ref.y), axis=1)
    assert scale[0] > 1e-3                     # the bump really moved the car
    err = np.max(np.abs(xs.T - ref.y), axis=1) / scale
    assert np.all(err < 1e-4), err


def test_tick_equals_steps_and_accel_matches(car, damper) -> None:
    road = hanning_bumps((BumpConfig(0.5, 0.01, 1.0),), 80 / 3.6)
    n = 400
    rows = road.half_steps(DT, n)
    xs = _run(car, damper, np.zeros(4), rows, n, c=0.0, gap=8e-5)
    x = np.zeros(4)
    acc = np.zeros(2)
    for k in range(n // 20):
        car_tick(car.packed(), x, DT, 20, damper, 8e-5, 0.0, rows, 20 * k, acc)
    np.testing.assert_array_equal(x, xs[-1])
    f = car_accel(car.packed(), x, damper, 8e-5, 0.0, rows[2 * n, 0], rows[2 * n, 1], acc)
    c = load_direct_model(load().damper).coefficient(8e-5, x[2] - x[3])
    assert f == pytest.approx(c * (x[2] - x[3]), rel=1e-9)
    ddr = (car.ks * (x[0] - x[1]) + f - car.kp * (x[1] - rows[2 * n, 0])
           - car.cp * (x[3] - rows[2 * n, 1])) / car.mr
    assert acc[1] == pytest.approx(ddr, rel=1e-9)


def test_direct_damper_step_converges_with_dt(car, damper) -> None:
    """Holding C over a step (one direct-model evaluation per step) is first order in the C
    variation but at the paper's step it is far below the model's fit error."""
    road = hanning_bumps((BumpConfig(1.0, 0.02, 1.0),), 80 / 3.6)
    t_end = 0.3
    res = {}
    for dt in (DT, DT / 8):
        n = int(round(t_end / dt))
        res[dt] = _run(car, damper, np.zeros(4), road.half_steps(dt, n), n, c=0.0, gap=6e-5,
                       dt=dt)[-1]
    scale = np.max(np.abs(res[DT / 8]))
    assert np.max(np.abs(res[DT] - res[DT / 8])) < 2e-3 * scale
