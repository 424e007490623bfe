"""Supervisor kernel: the index gate, the rate limit, the clip, both readings; the Kalman filter."""

from __future__ import annotations

import numpy as np
import pytest

from hil.config import load
from hil.plant.damper import DamperParams, pack_inverse
from hil.plant.direct import load_direct_model
from hil.plant.road import hanning_bumps
from hil.plant.vehicle import QuarterCar, car_step
from hil.supervision.lqr import kalman_from_config
from hil.supervision.supervisor import MODE_ACTIVE, MODE_OPEN, SupervisorParams, kalman_step, supervisor_step

PERIOD = 1e-3


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load()


@pytest.fixture(scope="module")
def model(cfg):
    return load_direct_model(cfg)


@pytest.fixture(scope="module")
def inv(cfg) -> np.ndarray:
    return pack_inverse(DamperParams.from_config(cfg))


def _params(cfg, index=1e-2, **sets) -> np.ndarray:
    c = load(None, [f"supervisor.{k}={v}" for k, v in sets.items()])
    return SupervisorParams.from_config(c, index, PERIOD).packed()


def test_gate_opens_the_valve(cfg, model, inv) -> None:
    p = _params(cfg, 1e-2)
    k = np.array([0.0, 0.0, -1e4, 0.0])
    for vx in (0.0, 0.01, -0.0099):
        mode, c, gap = supervisor_step(p, k, np.array([0, 0, 1.0, 1.0 - vx]), vx, 1e-4, 1500.0,
                                       model.packed, inv)
        assert mode == MODE_OPEN and c == cfg["damper"]["c_min"] and gap == cfg["damper"]["gap_max"]
    p = _params(cfg, 1e-2, open_mode="rate_limited")
    mode, c, _ = supervisor_step(p, k, np.zeros(4), 0.0, 1e-4, 1500.0, model.packed, inv)
    assert mode == MODE_OPEN and c == pytest.approx(1500.0 - 30400.0 * PERIOD)


@pytest.mark.parametrize("c_update", ["accumulate", "offset"])
def test_rate_limit_on_the_command(cfg, model, inv, c_update) -> None:
    p = _params(cfg, 1e-4, c_update=c_update, rate_on="command")
    dc = 30400.0 * PERIOD
    rng = np.random.default_rng(0)
    c_prev = 1000.0
    for _ in range(300):
        k = rng.normal(0, 1e4, 4)
        x = rng.normal(0, 0.05, 4)
        vx = x[2] - x[3]
        gap = rng.uniform(3e-5, 3e-4)
        mode, c, g = supervisor_step(p, k, x, vx, gap, c_prev, model.packed, inv)
        if mode == MODE_ACTIVE:
            assert abs(c - c_prev) <= dc + 1e-9
            assert cfg["damper"]["c_min"] <= c <= cfg["damper"]["c_max"]
            assert cfg["damper"]["gap_min"] <= g <= cfg["damper"]["gap_max"]
        c_prev = c


def test_command_moves_at_the_full_rate_and_clips(cfg, model, inv) -> None:
    p = _params(cfg, 1e-4)
    k = np.array([0.0, 0.0, -1e6, 0.0])          # huge force demand: u/Vx > 0
    x = np.array([0.0, 0.0, 0.1, 0.0])
    c = cfg["damper"]["c_min"]
    cs = []
    for _ in range(80):
        _, c, gap = supervisor_step(p, k, x, 0.1, 2e-4, c, model.packed, inv)
        cs.append(c)
    steps = np.diff(cs)
    assert steps[:40] == pytest.approx(30400.0 * PERIOD)
    assert cs[-1] == cfg["damper"]["c_max"]
    assert model.coefficient(gap, 0.1) == pytest.approx(cfg["damper"]["c_max"], rel=0.02)
    # and a negative demand drives it down to c_min
    for _ in range(80):
        _, c, gap = supervisor_step(p, -k, x, 0.1, 2e-4, c, model.packed, inv)
    assert c == cfg["damper"]["c_min"]


def test_literal_reading_limits_only_the_increment_over_actual(cfg, model, inv) -> None:
    p = _params(cfg, 1e-4, rate_on="actual")
    k = np.array([0.0, 0.0, -1e6, 0.0])
    x = np.array([0.0, 0.0, 0.1, 0.0])
    gap = 1.2e-4
    c_actual = float(model.coefficient(gap, 0.1))
    _, c, _ = supervisor_step(p, k, x, 0.1, gap, 450.0, model.packed, inv)
    assert c == pytest.approx(c_actual + 30400.0 * PERIOD)   # not c_prev + dC


def test_offset_reading_is_cmin_plus_u_over_vx(cfg, model, inv) -> None:
    p = _params(cfg, 1e-4, c_update="offset")
    k = np.array([0.0, 0.0, -200.0, 0.0])         # u = 200 * dyS = 20 N, Vx = 0.1: dC = 200
    x = np.array([0.0, 0.0, 0.1, 0.0])
    _, c, _ = supervisor_step(p, k, x, 0.1, 3e-4, 640.0, model.packed, inv)
    assert c == pytest.approx(650.0)


def test_kalman_estimator_converges(cfg) -> None:
    car = QuarterCar.from_config(cfg)
    kf = kalman_from_config(cfg, PERIOD)
    model = load_direct_model(cfg)
    dt, sub = 1e-4, 10
    n = 3000
    road = hanning_bumps([{"position": 4.0, "height": 0.03, "length": 2.0}], 80 / 3.6)
    rows = road.half_steps(dt, n * sub)
    rng = np.random.default_rng(2)
    x = np.array([0.02, 0.0, 0.0, 0.0])           # the estimate starts at 0: wrong by 2 cm
    xa = np.zeros(5)
    acc = np.zeros(2)
    f_prev = 0.0
    err = []
    for j in range(n):
        for s in range(sub):
            car_step(car.packed(), x, dt, model.packed, 0.0, 1000.0, rows, j * sub + s, acc)
        f = 1000.0 * (x[2] - x[3])
        a_s = (-car.ks * (x[0] - x[1]) - f) / car.ms
        yw = rows[2 * (j + 1) * sub, 0]
        a_r = (car.ks * (x[0] - x[1]) + f - car.kp * (x[1] - yw)
               - car.cp * (x[3] - rows[2 * (j + 1) * sub, 1])) / car.mr
        y = np.array([x[0] - x[1], a_s, a_r]) + rng.standard_normal(3) * kf.noise_std
        kalman_step(xa, kf.ad, kf.bd, kf.c, kf.d, kf.m, y, f_prev, f)
        f_prev = f
        e = xa[:4] - x
        err.append([e[0] - e[1], e[2], e[3], e[1] - (xa[4] - yw)])
    err = np.abs(np.array(err))
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    assert err[0, 0] > 1e-2                         # it did start wrong (deflection by 2 cm)
    late = err[1000:]                               # after 1 s, through the bump
    # What the sensors observe converges: deflection, both velocities, tyre deflection.
    # (Absolute heights are not observable from deflection + accelerations: a common shift of
    # yS, yR, yW is invisible to them; the filter's random-walk road keeps it.)
    assert rms(late[:, 0]) < 2e-4
    assert rms(late[:, 1]) < 5e-3 and rms(late[:, 2]) < 5e-2
    assert rms(late[:, 3]) < 1e-3
    assert rms(late[:, 0]) < 0.05 * err[0, 0]
