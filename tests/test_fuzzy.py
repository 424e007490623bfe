"""Takagi-Sugeno model: least-squares consequents, refinement, packing, njit evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from hil.plant import fuzzy


def _grid(n: int = 15) -> tuple[np.ndarray, np.ndarray]:
    x1, x2 = np.meshgrid(np.linspace(-2.0, 3.0, n), np.linspace(0.0, 1.0, n), indexing="ij")
    return x1.ravel(), x2.ravel()


def test_linear_target_is_exact() -> None:
    # With normalised firing strengths summing to one, a first-order TS model holds any plane.
    x1, x2 = _grid()
    m = fuzzy.fit(x1, x2, 0.5 + 2.0 * x1 - 3.0 * x2, (4, 5))
    t1, t2 = np.random.default_rng(0).uniform([-2, 0], [3, 1], (100, 2)).T
    assert np.allclose(m.evaluate(t1, t2)[:, 0], 0.5 + 2.0 * t1 - 3.0 * t2, atol=1e-7)


def test_refinement_reduces_error() -> None:
    x1, x2 = _grid(18)
    y = np.sin(1.3 * x1) * np.exp(-x2) + x2**2

    def rms(model: fuzzy.TSModel) -> float:
        return float(np.sqrt(np.mean((model.evaluate(x1, x2)[:, 0] - y) ** 2)))

    plain = fuzzy.fit(x1, x2, y, (5, 5))
    refined = fuzzy.fit(x1, x2, y, (5, 5), refine=30)
    assert rms(refined) < 0.7 * rms(plain)
    assert rms(plain) < 0.05 * np.ptp(y)


def test_dict_round_trip_and_kernel() -> None:
    x1, x2 = _grid()
    y = np.stack([np.cos(x1) + x2, x1 * x2], axis=1)
    m = fuzzy.fit(x1, x2, y, (5, 4), refine=10)
    again = fuzzy.TSModel.from_dict(m.to_dict())
    t1, t2 = np.random.default_rng(1).uniform([-2.5, -0.1], [3.5, 1.1], (50, 2)).T
    vec = again.evaluate(t1, t2)
    assert vec.shape == (50, 2)
    assert np.array_equal(vec, m.evaluate(t1, t2))
    pk = again.packed
    for k in range(2):
        ker = np.array([fuzzy.ts_eval(pk, a, b, k) for a, b in zip(t1, t2, strict=True)])
        assert np.allclose(ker, vec[:, k], rtol=1e-12, atol=1e-12)


def test_evaluate_broadcasts() -> None:
    x1, x2 = _grid()
    m = fuzzy.fit(x1, x2, x1 + x2, (3, 3))
    assert m.evaluate(np.zeros((2, 3)), 0.5).shape == (2, 3, 1)
    assert m.evaluate(1.0, 0.5)[0] == pytest.approx(1.5, abs=1e-7)


def test_kernel_equals_reference_along_a_simulation_like_sequence() -> None:
    # The per-step kernel keeps an input's memberships while that input repeats (the simulation
    # evaluates at (GAP, Vx), then (GAP', Vx), then (GAP', Vx'), ...): every output, in any
    # order of calls, must equal the numpy reference within 1e-9 relative.
    x1, x2 = _grid()
    y = np.stack([np.cos(x1) + x2 + 3.0, x1 * x2 - 5.0], axis=1)
    m = fuzzy.fit(x1, x2, y, (6, 5), refine=10)
    pk = m.packed
    rng = np.random.default_rng(2)
    a, b = rng.uniform(-2.0, 3.0, 200), rng.uniform(0.0, 1.0, 200)
    points = []
    for i in range(199):
        points += [(a[i], b[i]), (a[i + 1], b[i]), (a[i + 1], b[i]), (a[i + 1], b[i + 1])]
    t1, t2 = np.array(points).T
    ref = m.evaluate(t1, t2)
    pair = np.array([fuzzy.ts_eval_pair(pk, p, q, 0, 1) for p, q in points])
    single = np.array([fuzzy.ts_eval(pk, p, q, k % 2) for k, (p, q) in enumerate(points)])
    assert np.allclose(pair, ref, rtol=1e-9, atol=0.0)
    assert np.allclose(single, ref[np.arange(len(points)), np.arange(len(points)) % 2],
                       rtol=1e-9, atol=0.0)
