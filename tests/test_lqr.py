"""LQR (STEP 1) against python-control's, stability, controllability; the Kalman design."""

from __future__ import annotations

import control
import numpy as np
import pytest

from hil.config import load
from hil.plant.vehicle import QuarterCar
from hil.supervision.lqr import PAPER_ORDER, design_lqr, lqr_from_config

PAPER_K = np.array([61.91, 72.95, 8355.97, 8075.16])


@pytest.mark.parametrize("q_set", ["text", "paper"])
def test_gain_equals_python_controls_lqr(q_set: str) -> None:
    cfg = load(None, [f"lqr.q_set={q_set}"])
    d = lqr_from_config(cfg.vehicle, cfg.damper, cfg.lqr)
    car = QuarterCar.from_config(cfg.vehicle)
    a, b = car.a(cfg.damper.c_min), car.b()
    k, _, poles = control.lqr(a, b, d.q, np.array([[d.r]]))
    np.testing.assert_allclose(d.k, np.asarray(k).ravel(), rtol=1e-6)
    cl = np.linalg.eigvals(a - b @ d.k[None, :])
    assert np.all(cl.real < 0)
    np.testing.assert_allclose(np.sort_complex(d.poles), np.sort_complex(cl), rtol=1e-6)
    np.testing.assert_allclose(np.sort_complex(d.poles), np.sort_complex(np.asarray(poles)), rtol=1e-6)
    assert np.linalg.matrix_rank(control.ctrb(a, b)) == a.shape[0]


def test_paper_q_reproduces_the_papers_gain_magnitudes() -> None:
    cfg = load(None, ["lqr.q_set=paper"])
    d = lqr_from_config(cfg.vehicle, cfg.damper, cfg.lqr)
    np.testing.assert_allclose(np.abs(d.k_paper_order), PAPER_K, rtol=2e-3)
    assert np.count_nonzero(d.k_paper_order < 0) == 2


def test_text_q_weights_body_velocity_most_and_acts_as_skyhook() -> None:
    cfg = load(None, ["lqr.q_set=text"])
    q = np.array(cfg.lqr.q_text)
    assert np.argmax(q) == 2
    d = lqr_from_config(cfg.vehicle, cfg.damper, cfg.lqr)
    # u = -K x is an extra force in the F = C Vx sense (it pushes the body down for u > 0):
    # a body moving up (dyS > 0) must be answered by u > 0.
    assert -d.k[2] > 1000.0


def test_paper_order_transform() -> None:
    x = np.array([0.3, 0.1, 2.0, 0.5])
    np.testing.assert_allclose(PAPER_ORDER @ x, [0.2, 0.5, 0.1, 1.5])


def test_uncontrollable_pair_is_refused() -> None:
    car = QuarterCar(300.0, 25.0, 18000.0, 160000.0, 40.0)

    class NoInput(QuarterCar):
        def b(self) -> np.ndarray:
            return np.array([[0.0], [0.0], [1.0 / self.ms], [0.0]]) * 0.0

    bad = NoInput(car.ms, car.mr, car.ks, car.kp, car.cp)
    with pytest.raises(ValueError, match="not controllable"):
        design_lqr(bad, 450.0, np.eye(4), 1e-2, "text")


def test_closed_loop_body_mode_is_slower_but_better_damped_than_open_loop() -> None:
    cfg = load()
    car = QuarterCar.from_config(cfg.vehicle)
    d = lqr_from_config(cfg.vehicle, cfg.damper, cfg.lqr)
    open_poles = np.linalg.eigvals(car.a(cfg.damper.c_min))
    body_open = min(open_poles, key=abs)
    body_closed = min(d.poles, key=abs)
    # the slowest closed-loop pole is slower (overdamped body) but better damped than open loop
    zeta = lambda p: -p.real / abs(p)  # noqa: E731
    assert abs(body_closed) < abs(body_open)
    assert zeta(body_open) < 0.2
    assert zeta(body_closed) > 0.9
