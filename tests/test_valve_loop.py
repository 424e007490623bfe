"""Valve 1-DOF (exact ZOH) and the firmware PID of firmware_sim.valve_loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from firmware_sim.valve_loop import (
    DERIVATIVE,
    FORCE,
    GAP,
    INTEGRATOR,
    PREV_GAP,
    RATE,
    PidGains,
    initial_state,
    pack_valve_loop,
    valve_pid_step,
)
from hil.design.autotune import TuneSpec, autotune, digital_zeta, step_response, step_trajectory

DTS = (6.57e-5, 6.25e-5)        # single-process simulation, ECU (1 ms tick / 16)


@pytest.fixture(scope="module")
def tuned(cfg, valve):
    return autotune(valve, TuneSpec.from_config(cfg.pid)).gains


def test_zoh_step_equals_continuous_solution(valve):
    """PID off, constant PZT and valve forces: the ZOH update is the exact solution of eq. (5)."""
    coeffs = pack_valve_loop(valve, PidGains(0.0, 0.0, 0.0))
    u, f_valve = 150.0, 30.0
    state = initial_state(coeffs, 40e-6)
    state[INTEGRATOR] = u                           # zero gains: the force is the integrator
    n = 300
    gaps = np.empty(n)
    for k in range(n):
        assert valve_pid_step(state, coeffs, 0.0, f_valve) == u
        gaps[k] = state[GAP]
    t = valve.dt * np.arange(1, n + 1)

    def rhs(_t, x):
        return [x[1], (u - f_valve - valve.kv * x[0] - valve.cv * x[1]) / valve.mv]

    ref = solve_ivp(rhs, (0, t[-1]), [40e-6, 0.0], t_eval=t, method="DOP853", rtol=1e-12, atol=1e-18)
    swing = np.ptp(ref.y[0])
    assert swing > 1e-5                             # the valve really rings
    np.testing.assert_allclose(gaps, ref.y[0], rtol=0, atol=1e-8 * swing)
    np.testing.assert_allclose(state[RATE], ref.y[1][-1], rtol=1e-6)


def test_hard_stop_at_zero_gap(valve):
    coeffs = pack_valve_loop(valve, PidGains(0.0, 0.0, 0.0))
    state = initial_state(coeffs, 50e-6)
    state[INTEGRATOR] = -800.0                      # pulls the core onto its seat
    gaps = []
    for _ in range(200):
        valve_pid_step(state, coeffs, 0.0, 0.0)
        gaps.append(state[GAP])
        assert state[GAP] >= 0.0
    assert min(gaps) == 0.0 and gaps[-1] == 0.0 and state[RATE] == 0.0
    state[INTEGRATOR] = 200.0                       # and it lifts off again
    for _ in range(20):
        valve_pid_step(state, coeffs, 0.0, 0.0)
    assert state[GAP] > 0.0


@pytest.mark.parametrize("dt", DTS)
def test_autotuned_step_meets_spec(valve, tuned, dt):
    v = dataclasses.replace(valve, dt=dt)
    m = step_response(v, tuned)
    assert m.settling_time_s < 1.5e-3               # spec 2 ms, tuned for 1.5
    assert m.overshoot_pct < 3.0
    assert not m.saturated
    assert 0.68 <= digital_zeta(v, tuned) <= 0.76   # zeta = 0.707 on the poles of the sampled loop
    # the full GAP range up and down, within the force limit and the same spec
    for g0, g1 in ((25e-6, 300e-6), (300e-6, 25e-6)):
        big = step_response(v, tuned, g0, g1)
        assert big.settling_time_s < 1.5e-3 and big.overshoot_pct < 3.0 and not big.saturated


def _naive_pid_run(valve, gains, state, gap_ref, n):
    """The same loop with the output clamped but the integrator never frozen (no anti-windup)."""
    c = pack_valve_loop(valve, gains)
    ad, bd = valve.zoh()
    kp, ki_dt, kd_g, pole, fmax = c.kp, c.ki_dt, c.kd_g, c.d_pole, c.force_limit
    g, r, i, d, pg = state[GAP], state[RATE], state[INTEGRATOR], state[DERIVATIVE], state[PREV_GAP]
    gaps = np.empty(n)
    for k in range(n):
        e = gap_ref - g
        d = pole * d - kd_g * (g - pg)
        pg = g
        u = min(max(kp * e + i + d, -fmax), fmax)
        i += ki_dt * e
        g, r = ad @ [g, r] + bd * u
        g, r = (0.0, 0.0) if g < 0 else (g, r)
        gaps[k] = g
    return gaps


@pytest.mark.parametrize("dt", DTS)
def test_saturating_step(valve, tuned, dt):
    """25 -> 850 um needs 969 N to hold: the first samples saturate, the step barely overshoots."""
    v = dataclasses.replace(valve, dt=dt)
    t, gap, force = step_trajectory(v, tuned, 25e-6, 850e-6, duration=10e-3)
    assert np.all(np.abs(force) <= v.force_limit) and np.max(force) == v.force_limit
    m = step_response(v, tuned, 25e-6, 850e-6)
    assert m.saturated and m.overshoot_pct < 2.0 and m.settling_time_s < 2e-3


@pytest.mark.parametrize("dt", DTS)
def test_anti_windup_and_force_limit(valve, tuned, dt):
    v = dataclasses.replace(valve, dt=dt)
    coeffs = pack_valve_loop(v, tuned)
    state = initial_state(coeffs, 100e-6)
    n = int(round(5e-3 / dt))
    # unreachable: KV * 5 mm >> force limit; saturated, the loop is open and the valve rings with
    # its own zeta 0.05 (time constant 8 ms): 60 ms to come to rest at force_limit / KV
    for _ in range(12 * n):
        u = valve_pid_step(state, coeffs, 5e-3, 0.0)
        assert abs(u) <= v.force_limit
        assert abs(state[INTEGRATOR]) <= v.force_limit
    assert state[FORCE] == v.force_limit
    g_sat = state[GAP]
    assert g_sat == pytest.approx(v.force_limit / v.kv, rel=1e-2)
    naive = _naive_pid_run(v, tuned, state.copy(), 150e-6, n)
    gaps = np.empty(n)
    for k in range(n):                              # back to 150 um
        u = valve_pid_step(state, coeffs, 150e-6, 0.0)
        assert abs(u) <= v.force_limit
        assert abs(state[INTEGRATOR]) <= v.force_limit
        gaps[k] = state[GAP]
    t = dt * np.arange(1, n + 1)
    y = (gaps - g_sat) / (150e-6 - g_sat)
    y_naive = (naive - g_sat) / (150e-6 - g_sat)
    # the frozen integrator still holds the pre-saturation force (114 N, not the 1000 N at
    # 877 um): ~21 % undershoot of the 727 um step, where an integrator left to wind up for 60 ms
    # sits at +-force_limit or beyond and recovers far worse
    assert y.max() < 1.25
    assert np.abs(y_naive - 1).max() > 2 * np.abs(y - 1)[t > 0.5e-3].max()
    late = t > 4e-3
    assert np.all(np.abs(y[late] - 1) < 0.02)


def test_force_limit_with_the_hydrodynamic_force(valve, tuned):
    t, gap, force = step_trajectory(valve, tuned, 25e-6, 300e-6, duration=5e-3, f_valve=800.0)
    assert np.all(np.abs(force) <= valve.force_limit)
    assert np.max(np.abs(force)) == valve.force_limit   # it does saturate here


@pytest.mark.parametrize("dt", DTS)
@pytest.mark.parametrize("f_valve", [0.0, 60.0, -40.0])
def test_initial_state_holds_the_valve(valve, tuned, dt, f_valve):
    v = dataclasses.replace(valve, dt=dt)
    coeffs = pack_valve_loop(v, tuned)
    state = initial_state(coeffs, 120e-6, f_valve)
    assert state[FORCE] == pytest.approx(v.kv * 120e-6 + f_valve)
    for _ in range(int(round(10e-3 / dt))):
        valve_pid_step(state, coeffs, 120e-6, f_valve)
    assert abs(state[GAP] - 120e-6) < 1e-15
    assert abs(state[RATE]) < 1e-10
