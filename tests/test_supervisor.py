"""Supervisor kernel: the index gate (band and sign crossing), the rate limit from C_actual on
re-activation, the clip, both readings, the other strategies; the Kalman filter."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hil.config import load
from hil.config_types import BumpConfig
from hil.plant.damper import gap_for_coefficient, pack_inverse
from hil.plant.direct import load_direct_model
from hil.plant.road import hanning_bumps
from hil.plant.vehicle import QuarterCar, car_step
from hil.supervision.lqr import kalman_from_config, lqr_from_config
from hil.supervision.supervisor import (
    MODE_ACTIVE,
    MODE_OPEN,
    Demand,
    kalman_step,
    law_from_config,
    law_step,
)

PERIOD = 1e-3
DC = 30400.0 * PERIOD


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load()


@pytest.fixture(scope="module")
def model(cfg):
    return load_direct_model(cfg.damper)


@pytest.fixture(scope="module")
def inv(cfg):
    return pack_inverse(cfg.damper)


@functools.lru_cache
def _law_config(index: float, mode: str, sets: tuple[tuple[str, str], ...]):
    """The configuration of a law (frozen: one load per distinct set of overrides)."""
    return load(None, [f"supervisor.{n}={v}" for n, v in sets]
                + [f"cases.x.mode={mode}", f"cases.x.index={index}"])


def _law(index=1e-2, k=(0.0, 0.0, -1e4, 0.0), mode="active", **sets):
    c = _law_config(index, mode, tuple(sorted(sets.items())))
    return law_from_config(c.cases["x"], c.supervisor, c.damper, c.strategies, PERIOD,
                           np.array(k, dtype=float))


def _step(law, model, inv, x, vx, gap, c_prev, active=True, vx_prev=None):
    last = Demand(MODE_ACTIVE if active else MODE_OPEN, c_prev, 0.0,
                  vx if vx_prev is None else vx_prev)
    return law_step(law, np.asarray(x, dtype=float), vx, gap, last, model.packed, inv)


def test_gate_opens_the_valve(cfg, model, inv) -> None:
    law = _law(1e-2)
    for vx in (0.0, 0.01, -0.0099):
        d = _step(law, model, inv, [0, 0, 1.0, 1.0 - vx], vx, 1e-4, 1500.0)
        assert d.mode == MODE_OPEN and d.c_opt == cfg.damper.c_min
        assert d.gap_ref == cfg.damper.gap_max
    d = _step(_law(1e-2, open_mode="rate_limited"), model, inv, np.zeros(4), 0.0, 1e-4, 1500.0)
    assert d.mode == MODE_OPEN and d.c_opt == pytest.approx(1500.0 - DC)


def test_a_sign_change_of_vx_crosses_the_band(model, inv) -> None:
    """Between two samples on either side of the band, Vx passed through it: the valve opens,
    unless the gate is the per-sample test."""
    x = [0.0, 0.0, 0.1, 0.1 + 0.015]
    crossing = _step(_law(1e-4), model, inv, x, -0.015, 1e-4, 1500.0, vx_prev=0.02)
    assert crossing.mode == MODE_OPEN
    same_side = _step(_law(1e-4), model, inv, x, -0.015, 1e-4, 1500.0, vx_prev=-0.02)
    assert same_side.mode == MODE_ACTIVE
    sampled = _step(_law(1e-4, gate="sample"), model, inv, x, -0.015, 1e-4, 1500.0, vx_prev=0.02)
    assert sampled.mode == MODE_ACTIVE
    assert crossing.vx == -0.015       # the demand carries the Vx it read, for the next test


def test_reactivation_starts_the_rate_limit_from_c_actual(model, inv) -> None:
    law = _law(1e-4, k=(0.0, 0.0, -1e6, 0.0))
    gap = 6e-5
    c_actual = float(model.coefficient(gap, 0.1))
    assert c_actual > 450.0 + 10 * DC          # the valve has not opened yet
    d = _step(law, model, inv, [0, 0, 0.1, 0], 0.1, gap, 450.0, active=False)
    assert d.mode == MODE_ACTIVE and d.c_opt == pytest.approx(c_actual + DC)
    # while active, the limit is on the last command
    d = _step(law, model, inv, [0, 0, 0.1, 0], 0.1, gap, 450.0, active=True)
    assert d.c_opt == pytest.approx(450.0 + DC)


@pytest.mark.parametrize("c_update", ["accumulate", "offset"])
def test_rate_limit_on_the_command(cfg, model, inv, c_update) -> None:
    rng = np.random.default_rng(0)
    c_prev = 1000.0
    for _ in range(300):
        law = _law(1e-4, k=rng.normal(0, 1e4, 4), c_update=c_update, rate_on="command")
        x = rng.normal(0, 0.05, 4)
        vx = x[2] - x[3]
        gap = rng.uniform(3e-5, 3e-4)
        d = _step(law, model, inv, x, vx, gap, c_prev)
        if d.mode == MODE_ACTIVE:
            assert abs(d.c_opt - c_prev) <= DC + 1e-9
            assert cfg.damper.c_min <= d.c_opt <= cfg.damper.c_max
            assert cfg.damper.gap_min <= d.gap_ref <= cfg.damper.gap_max
        c_prev = d.c_opt


def test_command_moves_at_the_full_rate_and_clips(cfg, model, inv) -> None:
    up, down = _law(1e-4, k=(0.0, 0.0, -1e6, 0.0)), _law(1e-4, k=(0.0, 0.0, 1e6, 0.0))
    x = [0.0, 0.0, 0.1, 0.0]
    c, cs = cfg.damper.c_min, []
    for _ in range(80):
        d = _step(up, model, inv, x, 0.1, 2e-4, c)
        c = d.c_opt
        cs.append(c)
    assert np.diff(cs)[:40] == pytest.approx(DC)
    assert cs[-1] == cfg.damper.c_max
    assert model.coefficient(d.gap_ref, 0.1) == pytest.approx(cfg.damper.c_max, rel=0.02)
    for _ in range(80):
        c = _step(down, model, inv, x, 0.1, 2e-4, c).c_opt
    assert c == cfg.damper.c_min


def test_literal_reading_limits_only_the_increment_over_actual(model, inv) -> None:
    law = _law(1e-4, k=(0.0, 0.0, -1e6, 0.0), rate_on="actual")
    gap = 1.2e-4
    c_actual = float(model.coefficient(gap, 0.1))
    d = _step(law, model, inv, [0, 0, 0.1, 0], 0.1, gap, 450.0)
    assert d.c_opt == pytest.approx(c_actual + DC)   # not c_prev + dC


def test_offset_reading_is_cmin_plus_u_over_vx(model, inv) -> None:
    law = _law(1e-4, k=(0.0, 0.0, -200.0, 0.0), c_update="offset")  # u = 20 N at Vx 0.1: dC 200
    d = _step(law, model, inv, [0.0, 0.0, 0.1, 0.0], 0.1, 3e-4, 640.0)
    assert d.c_opt == pytest.approx(650.0)


def test_the_other_strategies(cfg, model, inv) -> None:
    """Each law's C from its textbook formula, clipped to the damper's range, C_min when the
    wanted force opposes Vx; GAP_ref is the inverse of the demanded C."""
    c_min, c_max = cfg.damper.c_min, cfg.damper.c_max
    g = cfg.strategies
    k = lqr_from_config(cfg.vehicle, cfg.damper, cfg.lqr).k
    rng = np.random.default_rng(3)
    laws = {m: _law(k=k, mode=m) for m in ("soft", "hard", "skyhook_onoff", "skyhook",
                                          "groundhook", "hybrid_sum", "lqr_clipped")}
    blend = g.hybrid.blend
    params = cfg.damper
    clip = lambda f, vx: float(np.clip(f / vx, c_min, c_max)) if f * vx > 0 else c_min  # noqa: E731
    for _ in range(200):
        x = rng.normal(0, [0.01, 0.01, 0.2, 0.3])
        vx = x[2] - x[3]
        want = {"soft": c_min, "hard": c_max,
                "skyhook_onoff": c_max if x[2] * vx > 0 else c_min,
                "skyhook": clip(g.skyhook.c_sky * x[2], vx),
                "groundhook": clip(-g.groundhook.c_ground * x[3], vx),
                "hybrid_sum": clip(blend * g.hybrid.c_sky * x[2]
                                   - (1 - blend) * g.hybrid.c_ground * x[3], vx),
                "lqr_clipped": clip(c_min * vx - k @ x, vx)}
        for name, law in laws.items():
            d = _step(law, model, inv, x, vx, 1e-4, 1000.0)
            assert d.c_opt == pytest.approx(want[name], rel=1e-12), name
            assert (d.mode == MODE_ACTIVE) == (d.c_opt > c_min), name
            assert d.gap_ref == pytest.approx(float(gap_for_coefficient(params, d.c_opt, vx)),
                                              rel=1e-9)
    hard = _step(laws["hard"], model, inv, np.zeros(4), 0.2, 1e-4, 450.0)
    assert model.coefficient(hard.gap_ref, 0.2) == pytest.approx(c_max, rel=0.01)


def hybrid_reference(v_body: float, v_wheel: float, alpha: float, g_sky: float, g_ground: float,
                     c_min: float, c_max: float) -> float:
    """The hybrid skyhook-groundhook law as Ahmadian states it, written from the definition:
    with v12 = v1 - v2 the damper's relative velocity,
        sigma_sky = v1 v12:   F_sky = g_sky v1 if sigma_sky >= 0 else 0
        sigma_gnd = -v2 v12:  F_gnd = -g_ground v2 if sigma_gnd >= 0 else 0
        F = alpha F_sky + (1 - alpha) F_gnd
    and the damper gives it as C = F / v12 within its range (C_min when F is no damper's)."""
    v12 = v_body - v_wheel
    f_sky = g_sky * v_body if v_body * v12 >= 0 else 0.0
    f_gnd = -g_ground * v_wheel if -v_wheel * v12 >= 0 else 0.0
    f = alpha * f_sky + (1 - alpha) * f_gnd
    if f * v12 <= 0:
        return c_min
    return min(max(f / v12, c_min), c_max)


def test_hybrid_is_the_textbook_law(cfg, model, inv) -> None:
    """``hybrid`` against the definition over random states, each sign quadrant included; it
    differs from ``hybrid_sum`` exactly where one term's gate is shut."""
    c_min, c_max = cfg.damper.c_min, cfg.damper.c_max
    h = cfg.strategies.hybrid
    law, summed = _law(mode="hybrid"), _law(mode="hybrid_sum")
    rng = np.random.default_rng(11)
    differ = 0
    for _ in range(400):
        x = np.array([0.0, 0.0, *rng.normal(0, [0.2, 0.3])])
        vx = x[2] - x[3]
        want = hybrid_reference(x[2], x[3], h.blend, h.c_sky, h.c_ground, c_min, c_max)
        d = _step(law, model, inv, x, vx, 1e-4, 1000.0)
        assert d.c_opt == pytest.approx(want, rel=1e-12)
        assert (d.mode == MODE_ACTIVE) == (d.c_opt > c_min)
        one_gate_shut = (x[2] * vx > 0) != (-x[3] * vx > 0)
        other = _step(summed, model, inv, x, vx, 1e-4, 1000.0).c_opt
        differ += other != pytest.approx(d.c_opt, rel=1e-12)
        if not one_gate_shut:
            assert other == pytest.approx(d.c_opt, rel=1e-12)
    assert differ > 50                        # the two laws are not the same law
    # By hand: the body moves up with the damper extending (sky on), the wheel moves up too (its
    # gate shut): the hybrid keeps the skyhook term alone, the sum loses part of it.
    x = np.array([0.0, 0.0, 0.3, 0.1])
    vx = 0.2
    assert _step(law, model, inv, x, vx, 1e-4, 1000.0).c_opt == pytest.approx(
        min(max(h.blend * h.c_sky * 0.3 / vx, c_min), c_max))
    assert _step(summed, model, inv, x, vx, 1e-4, 1000.0).c_opt == pytest.approx(
        min(max((h.blend * h.c_sky * 0.3 - (1 - h.blend) * h.c_ground * 0.1) / vx, c_min), c_max))


def test_kalman_estimator_converges(cfg) -> None:
    car = QuarterCar.from_config(cfg.vehicle)
    kf = kalman_from_config(cfg.vehicle, cfg.supervisor.kalman, PERIOD)
    model = load_direct_model(cfg.damper)
    dt, sub = 1e-4, 10
    n = 3000
    road = hanning_bumps((BumpConfig(4.0, 0.03, 2.0),), 80 / 3.6)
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
        kalman_step(xa, kf, y, f_prev, f)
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
