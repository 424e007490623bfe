"""Relay identification, auto-tune, continuous/digital metrics, gain sets and ``hil tune``."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

import hil.design.autotune as autotune_module
from firmware_sim.valve_loop import PidGains, ValveParams, initial_state, pack_valve_loop
from hil.cli import main
from hil.config import load
from hil.config_types import Config
from hil.design.autotune import (
    TuneSpec,
    autotune,
    cancellation_gains,
    continuous_metrics,
    digital_loop,
    digital_metrics,
    digital_zeta,
    identified_model,
    relay_identify,
    resolve_gains,
    step_trajectory,
    tuned_gains,
)

DTS = (6.57e-5, 6.25e-5)


@pytest.mark.parametrize("dt", DTS)
def test_relay_identification(valve, dt):
    v = dataclasses.replace(valve, dt=dt)
    dc, g_u, w_u = relay_identify(v, TuneSpec())
    assert dc * v.kv == pytest.approx(1.0, rel=2e-3)
    assert w_u == pytest.approx(v.wn, rel=5e-3)             # integrator relay: near -90 deg
    ident = identified_model(v, dc, g_u, w_u)
    assert ident.wn == pytest.approx(v.wn, rel=2e-3)
    assert ident.mv == pytest.approx(v.mv, rel=5e-3)
    assert ident.zeta == pytest.approx(v.zeta, rel=2e-2)
    g_true = 1 / (v.kv - v.mv * w_u**2 + 1j * v.cv * w_u)
    assert abs(g_u / g_true - 1) < 5e-3                      # magnitude and phase


def test_autotune_deterministic_and_bounded(cfg, valve, monkeypatch):
    """Same gains every time, from a bounded search: the work is counted (closed-loop step
    simulations of the gain search), not timed — its speed is ``hil bench``'s business."""
    import hil.design.autotune as at

    spec = TuneSpec.from_config(cfg.pid)
    first = autotune(valve, spec)
    runs = []
    trajectory = at._trajectory
    monkeypatch.setattr(at, "_trajectory", lambda *a, **k: runs.append(1) or trajectory(*a, **k))
    counts = []
    for _ in range(2):
        autotune.cache_clear()
        runs.clear()
        assert autotune(valve, spec).gains == first.gains
        counts.append(len(runs))
    assert counts[0] == counts[1]              # the same work each time
    assert 10 < counts[0] <= 800 + 1           # Nelder-Mead's maxfev, plus the step response
    assert 0.68 <= first.closed_loop_zeta <= 0.74
    assert first.predicted.settling_time_s < 0.75 * 1.05 * spec.settling_time + 2 * valve.dt


@pytest.mark.parametrize("dt", DTS)
def test_autotuned_gains_on_the_true_valve(cfg, valve, dt):
    gains = autotune(valve, TuneSpec.from_config(cfg.pid)).gains
    d = digital_metrics(dataclasses.replace(valve, dt=dt), gains)
    assert d.stable and d.max_abs_z < 0.9
    assert d.step.settling_time_s < 1.5e-3 and d.step.overshoot_pct < 3.0
    assert abs(d.zeta - 0.707) < 0.03
    c = continuous_metrics(valve, gains)
    assert c.stable and c.settling_time_s < 2e-3


def test_digital_loop_matrix_equals_the_firmware_step(valve):
    gains = PidGains(1.5e6, 2.5e9, 900.0, 10.0)
    phi, gamma = digital_loop(valve, gains)
    coeffs = pack_valve_loop(valve, gains)
    s = initial_state(coeffs, 60e-6)
    x = np.array([s[0], s[1], s[2], s[3], s[4]])
    t, gap, _ = step_trajectory(valve, gains, 60e-6, 140e-6, duration=3e-3)
    for k in range(1, len(t)):
        x = phi @ x + gamma * 140e-6
        assert x[0] == pytest.approx(gap[k], rel=1e-9, abs=1e-18)


def test_continuous_metrics_of_the_cancellation_design(valve):
    """Without the filter the pole-zero cancellation leaves w^2 / (s^2 + 2 zeta w s + w^2)."""
    omega = 3000.0
    g = cancellation_gains(valve, 0.707, omega, 10.0)
    c = continuous_metrics(valve, g, filtered=False)
    assert c.stable
    assert c.zeta == pytest.approx(0.707, abs=1e-3)
    assert c.settling_time_s == pytest.approx(6.02 / omega, rel=2e-2)
    assert c.overshoot_pct == pytest.approx(4.3, abs=0.2)
    assert len(c.poles) == 2                                  # the real pole cancelled (minreal)
    assert abs(c.poles[0]) == pytest.approx(omega, rel=1e-6)


def test_paper_gains(cfg, valve):
    g = PidGains.from_config(cfg.pid, "paper")
    for filtered in (False, True):
        c = continuous_metrics(valve, g, filtered)
        assert c.stable and c.zeta < 0.2 and c.settling_time_s > 20e-3
    poles = continuous_metrics(valve, g, filtered=False).poles
    assert any(abs(p - complex(-42.1, 404.8)) < 1.0 for p in poles)
    assert any(abs(p + 6.58e4) < 1e2 for p in poles)
    assert g.kd * valve.dt / valve.mv == pytest.approx(4.31, abs=0.01)
    for dt in DTS:
        v = dataclasses.replace(valve, dt=dt)
        assert digital_zeta(v, g) == -1.0
        d = digital_metrics(v, g)
        assert not d.stable and d.max_abs_z > 1.2 and math.isinf(d.step.settling_time_s)


def _gains(cfg: Config) -> PidGains:
    return resolve_gains(ValveParams.from_config(cfg.valve), cfg.pid)


def test_resolve_gains_honours_the_gain_set():
    paper = _gains(load(sets=["pid.gains=paper"]))
    assert (paper.kp, paper.ki, paper.kd) == (381.0, 2.18e9, 13130.0)
    manual = _gains(load(sets=["pid.gains=manual", "pid.manual.kp=2.0e6"]))
    assert (manual.kp, manual.ki, manual.kd) == (2.0e6, 5.4e9, 1400.0)
    cfg = load(sets=["pid.gains=autotune"])
    auto = _gains(cfg)
    assert auto == autotune(ValveParams.from_config(cfg.valve), TuneSpec.from_config(cfg.pid)).gains
    assert auto not in (paper, manual)
    slower = _gains(load(sets=["pid.settling_time=0.004"]))
    assert slower.kp < auto.kp


def test_hil_tune_json_and_plot(tmp_path, capsys):
    assert main(["tune", "--json", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    doc = json.loads(out)
    assert set(doc["gain_sets"]) == {"paper", "manual", "autotune"}
    auto = doc["gain_sets"]["autotune"]
    assert [d["dt_s"] for d in auto["digital"]] == [6.57e-5, pytest.approx(6.25e-5)]
    assert all(d["stable"] and d["settling_time_s"] < 2e-3 for d in auto["digital"])
    assert not any(d["stable"] for d in doc["gain_sets"]["paper"]["digital"])
    assert doc["identification"]["wn_rad_s"] == pytest.approx(doc["identification"]["true"]["wn_rad_s"],
                                                             rel=2e-3)
    png = tmp_path / "step_responses.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_hil_tune_text(capsys):
    assert main(["tune"]) == 0
    out = capsys.readouterr().out
    assert "DC gain" in out and "ultimate gain" in out and "identified" in out
    assert "UNSTABLE" in out.splitlines()[[i for i, line in enumerate(out.splitlines())
                                           if line.strip().startswith("paper")][0]]


def test_tuned_gains_cache_holds_the_exact_autotune_result(valve, monkeypatch):
    """The start-up cache of every bench process: the same floats as tuning, a tuning only when
    the file is missing or unreadable (a spec that differs is another file)."""
    spec = dataclasses.replace(TuneSpec(), zeta=0.69)
    path = autotune_module._cache_file(valve, spec)
    path.unlink(missing_ok=True)
    expected = autotune(valve, spec).gains
    assert tuned_gains(valve, spec) == expected and path.exists()
    assert path != autotune_module._cache_file(valve, TuneSpec())

    def no_tuning(*_):
        raise AssertionError("tuned again although the cache holds the gains")

    monkeypatch.setattr(autotune_module, "autotune", no_tuning)
    assert tuned_gains(valve, spec) == expected
    path.write_text("{not json")
    monkeypatch.undo()
    assert tuned_gains(valve, spec) == expected
    assert PidGains(**json.loads(path.read_text())) == expected
    path.unlink()
