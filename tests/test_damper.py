"""Hydrodynamic reference, analytical inverse and the direct (neural-fuzzy) model."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from hil.config import load
from hil.config_types import Config, DamperConfig
from hil.plant import damper, direct


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load()


@pytest.fixture(scope="module")
def params(cfg: Config) -> DamperConfig:
    return cfg.damper


@pytest.fixture(scope="module")
def model(cfg: Config) -> direct.DirectModel:
    return direct.load_direct_model(cfg.damper)


def _coefficient_from_pressure_drops(d: DamperConfig, h: float, vx: float) -> float:
    """C from the raw flow laws (parallel-plate land + sharp orifice), not from a and b."""
    area = math.pi * d.bellows_diameter ** 2 / 4
    q = area * abs(vx)
    width = math.pi * d.seat_diameter
    dp_land = 12 * d.viscosity * d.land_length * q / (width * h**3)
    dp_orifice = d.density / 2 * (q / (d.discharge_coefficient * width * h)) ** 2
    return d.c0 + area * (dp_land + dp_orifice) / abs(vx)


def test_coefficients_scale_from_the_first_sizing(params: DamperConfig) -> None:
    # A 20 mm seat gives a = 2.76e-10, b = 2.66e-5 (the same flow laws); the land term goes as
    # 1/D (flow width pi D), the orifice term as 1/D^2 (orifice area pi D h).
    ratio = 0.020 / params.seat_diameter
    k = damper.hydraulics(params)
    assert k.a == pytest.approx(2.76e-10 * ratio, rel=2e-3)
    assert k.b == pytest.approx(2.66e-5 * ratio**2, rel=2e-3)


WORKING_VX = 0.45   # largest |Vx| of the default track's runs is ~0.42 m/s (docs/results.md)


def test_fully_open_is_tables_c_min_over_the_working_vx(params: DamperConfig) -> None:
    """The sizing decision: the open valve gives Table 1's 450 Ns/m within a few % (was +48 %)."""
    v = np.linspace(-WORKING_VX, WORKING_VX, 91)
    c_open = damper.coefficient(params, params.gap_max, v)
    assert np.all(c_open >= params.c_min)
    assert np.all(c_open <= 1.05 * params.c_min)


def test_sizing_still_spans_c_max_and_respects_the_valve_force_limit(
        cfg: Config, params: DamperConfig) -> None:
    v = np.linspace(-params.vx_max, params.vx_max, 81)
    assert np.all(damper.coefficient(params, params.gap_min, v) > params.c_max)
    h = np.geomspace(params.gap_min, params.gap_max, 60)[:, None]
    assert np.abs(damper.valve_force(params, h, v[None, :])).max() < cfg.valve.force_limit


@pytest.mark.parametrize("h, vx", [(60e-6, 0.02), (300e-6, 0.02), (40e-6, -0.7), (150e-6, 1.0)])
def test_reference_against_flow_laws(cfg: Config, params: DamperConfig, h: float,
                                     vx: float) -> None:
    expected = _coefficient_from_pressure_drops(cfg.damper, h, vx)
    assert float(damper.coefficient(params, h, vx)) == pytest.approx(expected, rel=1e-12)
    assert float(damper.bellows_force(params, h, vx)) == pytest.approx(expected * vx, rel=1e-12)


def test_valve_force_stem_and_flow(params: DamperConfig) -> None:
    # At C = 2000 and 0.5 m/s the valve drop is ~16 bar, ~20 N on a 4 mm stem.
    h = float(damper.gap_for_coefficient(params, 2000.0, 0.5))
    dp = (2000.0 - params.c0) * 0.5 / damper.hydraulics(params).bellows_area
    assert dp == pytest.approx(16e5, rel=0.02)
    f_pos = float(damper.valve_force(params, h, 0.5))
    f_neg = float(damper.valve_force(params, h, -0.5))
    assert (f_pos - f_neg) / 2 == pytest.approx(dp * math.pi * 0.004**2 / 4, rel=1e-9)
    flow = (f_pos + f_neg) / 2     # jet reaction: closes in both directions, well below 20 N
    assert 0 < flow < 20
    assert float(damper.valve_force(params, h, 0.0)) == 0.0


def test_inverse_round_trip_exact(params: DamperConfig) -> None:
    h, v = np.meshgrid(np.geomspace(params.gap_min, params.gap_max, 60),
                       np.linspace(-params.vx_max, params.vx_max, 61))
    c = damper.coefficient(params, h, v)
    assert np.allclose(damper.gap_for_coefficient(params, c, v), h, rtol=1e-11, atol=0)
    # the cubic's residual is zero at the root, not only at the clip bounds
    g = damper.gap_for_coefficient(params, 1200.0, 0.3)
    assert params.gap_min < g < params.gap_max
    k = damper.hydraulics(params)
    assert (1200.0 - params.c0) * g**3 - k.b * 0.3 * g - k.a == pytest.approx(0, abs=1e-22)


def test_inverse_clipping(params: DamperConfig) -> None:
    assert damper.gap_for_coefficient(params, params.c0, 0.1) == params.gap_max
    assert damper.gap_for_coefficient(params, params.c0 - 10, 0.1) == params.gap_max
    assert damper.gap_for_coefficient(params, 1e7, 0.1) == params.gap_min


def test_inverse_kernel_equals_vectorized(params: DamperConfig) -> None:
    inv = damper.pack_inverse(params)
    rng = np.random.default_rng(3)
    cs = rng.uniform(300, 2500, 200)
    vs = rng.uniform(-1.5, 1.5, 200)
    vs[:5] = 0.0
    vec = damper.gap_for_coefficient(params, cs, vs)
    ker = np.array([damper.inverse_gap(inv, c, v) for c, v in zip(cs, vs, strict=True)])
    assert np.array_equal(vec, ker)


def test_direct_fit_error_bounds(model: direct.DirectModel, params: DamperConfig) -> None:
    rng = np.random.default_rng(7)
    h = np.exp(rng.uniform(math.log(params.gap_min), math.log(params.gap_max), 3000))
    v = rng.uniform(-params.vx_max, params.vx_max, 3000)
    rel = np.abs(model.coefficient(h, v) / damper.coefficient(params, h, v) - 1)
    assert rel.max() < 2e-3
    fv_ref = damper.valve_force(params, h, v)
    fv_err = np.abs(model.valve_force(h, v) - fv_ref)
    assert fv_err.max() < 1e-3 * np.ptp(fv_ref)
    assert np.all(fv_err <= 0.01 * np.abs(fv_ref) + 1e-3)     # 1 % pointwise as well
    report = model.fit_report()
    assert report["bellows_force"]["max_pct_of_range"] < 0.1
    assert report["valve_force"]["max_pct_of_range"] < 0.1


def test_inverse_then_direct_within_one_percent(model: direct.DirectModel,
                                                params: DamperConfig) -> None:
    rng = np.random.default_rng(11)
    c = rng.uniform(params.c_min, params.c_max, 4000)
    v = rng.uniform(-params.vx_max, params.vx_max, 4000)
    gap = damper.gap_for_coefficient(params, c, v)
    free = (gap > params.gap_min) & (gap < params.gap_max)
    assert free.sum() > 2000
    c_back = model.bellows_force(gap[free], v[free]) / v[free]
    assert np.abs(c_back / c[free] - 1).max() < 0.01


def test_direct_kernels_equal_vectorized(model: direct.DirectModel) -> None:
    pk = model.packed
    rng = np.random.default_rng(5)
    gaps = rng.uniform(0.0, 4e-4, 300)      # includes GAP outside the domain (clipped)
    vs = rng.uniform(-1.2, 1.2, 300)
    fb = np.array([direct.direct_bellows_force(pk, g, v) for g, v in zip(gaps, vs, strict=True)])
    fv = np.array([direct.direct_valve_force(pk, g, v) for g, v in zip(gaps, vs, strict=True)])
    assert np.allclose(fb, model.bellows_force(gaps, vs), rtol=1e-12, atol=1e-9)
    assert np.allclose(fv, model.valve_force(gaps, vs), rtol=1e-12, atol=1e-9)


def test_direct_kernels_equal_vectorized_in_the_simulations_order(
        model: direct.DirectModel) -> None:
    # A simulation step evaluates C at (GAP, Vx), F_valve at (GAP, Vx), C at (GAP', Vx); the
    # next step's GAP is GAP'. The kernels reuse memberships of repeated inputs: the values must
    # equal the vectorized reference within 1e-9 relative all the same.
    pk = model.packed
    rng = np.random.default_rng(6)
    gaps = rng.uniform(2e-5, 3.2e-4, 401)
    vs = rng.uniform(-1.1, 1.1, 400)
    got, want = [], []
    for i, v in enumerate(vs):
        g, g_new = gaps[i], gaps[i + 1]
        got += [direct.direct_coefficient(pk, g, v), direct.direct_valve_force(pk, g, v),
                direct.direct_coefficient(pk, g_new, v)]
        want += [model.coefficient(g, v), model.valve_force(g, v), model.coefficient(g_new, v)]
    assert np.allclose(got, np.array(want, dtype=float), rtol=1e-9, atol=0.0)


def test_gap_outside_domain_is_clipped(model: direct.DirectModel,
                                       params: DamperConfig) -> None:
    assert model.coefficient(1e-6, 0.3) == model.coefficient(params.gap_min, 0.3)
    assert model.coefficient(1e-2, 0.3) == model.coefficient(params.gap_max, 0.3)


def test_json_round_trip(model: direct.DirectModel, tmp_path) -> None:
    path = direct.save(model, tmp_path / "fit.json")
    again = direct.DirectModel.from_dict(json.loads(path.read_text()))
    assert again.params == model.params
    assert np.array_equal(again.bellows.theta, model.bellows.theta)


def test_other_geometry_refits_with_warning(cfg: Config, capsys: pytest.CaptureFixture) -> None:
    other = dataclasses.replace(cfg, damper=dataclasses.replace(cfg.damper, land_length=3e-4))
    m = direct.load_direct_model(other.damper)
    err = capsys.readouterr().err
    assert "refitting" in err and len(err.strip().splitlines()) == 1
    p = other.damper
    assert m.params == p
    assert float(m.coefficient(80e-6, 0.2)) == pytest.approx(
        float(damper.coefficient(p, 80e-6, 0.2)), rel=5e-3)
