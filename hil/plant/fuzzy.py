"""First-order Takagi-Sugeno (ANFIS-style) model over two inputs, in plain numpy.

Written here rather than taken from a fuzzy library: scikit-fuzzy has only Mamdani systems,
simpful/pyfuzzy evaluate but do not fit, and the ANFIS packages train with torch/tensorflow. What
the bench needs is small: a grid of Gaussian membership functions (MFs) on each input, one rule per
grid cell with a linear consequent, fitted the ANFIS "hybrid learning" way - the consequents by
linear least squares for given MFs, the MF centres and widths optionally refined by a nonlinear
least-squares pass over the premises with the consequents re-solved at every evaluation (variable
projection) - and an ``@njit`` scalar evaluation on packed arrays for the simulation loop.

The model may have several outputs sharing the premises (a MIMO TS model = several MISO ones with
the same rules). Inputs are normalised to [0, 1] with the ranges given at fit time; consequents
are linear in the normalised inputs.

Packed form (:class:`TSArrays`, a named record numba kernels take as it is): the MF counts,
the normalisation, the centres and gains (sqrt(1/2) / sigma) of both inputs, and ``theta``, the
consequents flattened as [output][p0, p1, p2][rule = i1 * n2 + i2].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numba import njit

_SIGMA_MIN = 1e-3


def _memberships(u: np.ndarray, centres: np.ndarray, sigmas: np.ndarray) -> np.ndarray:
    """Gaussian MF values, shape (n, n_mfs), for normalised inputs ``u`` of shape (n,)."""
    return np.exp(-0.5 * ((u[:, None] - centres[None, :]) / sigmas[None, :]) ** 2)


def _regressors(u1: np.ndarray, u2: np.ndarray, c1: np.ndarray, s1: np.ndarray,
                c2: np.ndarray, s2: np.ndarray) -> np.ndarray:
    """Design matrix (n, 3 R): normalised firing strength times [1, u1, u2] for every rule."""
    w = (_memberships(u1, c1, s1)[:, :, None] * _memberships(u2, c2, s2)[:, None, :]).reshape(
        len(u1), -1)
    w /= w.sum(axis=1, keepdims=True)
    return (w[:, :, None] * np.stack([np.ones_like(u1), u1, u2], axis=1)[:, None, :]).reshape(
        len(u1), -1)


def _solve(phi: np.ndarray, y: np.ndarray, ridge: float) -> np.ndarray:
    """Consequents (m, 3 R) by ridge-regularised least squares (the ridge only fixes rank loss)."""
    gram = phi.T @ phi
    gram[np.diag_indices_from(gram)] += ridge * max(1.0, float(np.trace(gram)) / len(gram))
    return np.linalg.solve(gram, phi.T @ y).T


# No normalised input is ever this: the scratch's "last input" slots start at it (finite, as
# the kernels are compiled with fastmath).
_NO_INPUT = -1e300


class TSArrays(NamedTuple):
    """A fitted TS model as contiguous float64 arrays, for the per-step kernels.

    The inputs are normalised as u = (x - lo) * scale. ``mfs`` holds [centres1, gains1,
    centres2, gains2], the gains being sqrt(1/2) / sigma so that a membership is
    exp(-(g (u - c))^2) (no division per evaluation). ``theta`` is laid out
    [output][p0, p1, p2][rule], so that an output is three dot products with the rules' firing
    strengths. ``work`` is the kernels' scratch (:func:`scratch`), as firmware keeps a static
    buffer: no allocation per evaluation; a record is used by one thread at a time.
    """

    n1: int
    n2: int
    lo1: float
    scale1: float
    lo2: float
    scale2: float
    mfs: np.ndarray
    theta: np.ndarray
    work: np.ndarray


def scratch(n1: int, n2: int) -> np.ndarray:
    """The kernels' scratch: [mu1 (n1), mu2 (n2), w (n1 n2), sum w, last u1, last u2], where w
    are the rules' firing strengths and the last inputs those the memberships are for."""
    work = np.zeros(n1 + n2 + n1 * n2 + 3)
    work[-2:] = _NO_INPUT
    return work


@dataclass(frozen=True)
class TSModel:
    """A fitted two-input first-order TS model with ``theta.shape[0]`` outputs."""

    ranges: np.ndarray      # [lo1, hi1, lo2, hi2]
    centres1: np.ndarray
    sigmas1: np.ndarray
    centres2: np.ndarray
    sigmas2: np.ndarray
    theta: np.ndarray       # (m, R, 3)

    def _normalise(self, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo1, hi1, lo2, hi2 = self.ranges
        return (np.asarray(x1, dtype=float) - lo1) / (hi1 - lo1), \
            (np.asarray(x2, dtype=float) - lo2) / (hi2 - lo2)

    def evaluate(self, x1: np.ndarray | float, x2: np.ndarray | float) -> np.ndarray:
        """Outputs for broadcastable inputs: shape ``broadcast(x1, x2).shape + (m,)``."""
        b1, b2 = np.broadcast_arrays(np.asarray(x1, dtype=float), np.asarray(x2, dtype=float))
        u1, u2 = self._normalise(b1.ravel(), b2.ravel())
        phi = _regressors(u1, u2, self.centres1, self.sigmas1, self.centres2, self.sigmas2)
        out = phi @ self.theta.reshape(self.theta.shape[0], -1).T
        return out.reshape(b1.shape + (self.theta.shape[0],))

    @property
    def packed(self) -> TSArrays:
        lo1, hi1, lo2, hi2 = (float(r) for r in self.ranges)
        n1, n2 = len(self.centres1), len(self.centres2)
        mfs = np.concatenate([self.centres1, math.sqrt(0.5) / self.sigmas1,
                              self.centres2, math.sqrt(0.5) / self.sigmas2])
        theta = np.transpose(self.theta, (0, 2, 1))       # [output][p][rule]
        return TSArrays(n1, n2, lo1, 1.0 / (hi1 - lo1), lo2, 1.0 / (hi2 - lo2),
                        np.ascontiguousarray(mfs, dtype=np.float64),
                        np.ascontiguousarray(theta.ravel(), dtype=np.float64), scratch(n1, n2))

    def to_dict(self) -> dict[str, Any]:
        return {"ranges": self.ranges.tolist(),
                "centres1": self.centres1.tolist(), "sigmas1": self.sigmas1.tolist(),
                "centres2": self.centres2.tolist(), "sigmas2": self.sigmas2.tolist(),
                "theta": self.theta.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TSModel:
        return cls(**{k: np.asarray(d[k], dtype=np.float64) for k in cls.__dataclass_fields__})


def fit(x1: np.ndarray, x2: np.ndarray, y: np.ndarray, n_mfs: tuple[int, int] = (6, 6),
        ranges: tuple[float, float, float, float] | None = None, refine: int = 0,
        ridge: float = 1e-10) -> TSModel:
    """Fit a TS model to samples ``y`` (shape (n,) or (n, m)) at inputs ``x1``, ``x2``.

    MFs start evenly spaced over ``ranges`` (default: the data's) with neighbouring Gaussians
    crossing at 0.5; ``refine`` > 0 allows that many residual evaluations of the premise
    refinement (0: consequents only).
    """
    x1 = np.asarray(x1, dtype=float).ravel()
    x2 = np.asarray(x2, dtype=float).ravel()
    y2 = np.asarray(y, dtype=float).reshape(len(x1), -1)
    if ranges is None:
        ranges = (x1.min(), x1.max(), x2.min(), x2.max())
    rng = np.asarray(ranges, dtype=float)
    u1 = (x1 - rng[0]) / (rng[1] - rng[0])
    u2 = (x2 - rng[2]) / (rng[3] - rng[2])
    n1, n2 = n_mfs
    # Gaussians one spacing apart cross at 0.5 when sigma = spacing / (2 sqrt(2 ln 2)).
    start = np.concatenate([np.linspace(0, 1, n1), np.full(n1, 1 / ((n1 - 1) * 2.3548)),
                            np.linspace(0, 1, n2), np.full(n2, 1 / ((n2 - 1) * 2.3548))])

    def split(p: np.ndarray) -> tuple[np.ndarray, ...]:
        return (p[:n1], np.maximum(p[n1:2 * n1], _SIGMA_MIN), p[2 * n1:2 * n1 + n2],
                np.maximum(p[2 * n1 + n2:], _SIGMA_MIN))

    def residuals(p: np.ndarray) -> np.ndarray:
        phi = _regressors(u1, u2, *split(p))
        return (phi @ _solve(phi, y2, ridge).T - y2).ravel()

    params = start
    if refine > 0:
        from scipy.optimize import least_squares  # fitting only: the bench evaluates, never fits

        params = least_squares(residuals, start, method="trf", max_nfev=refine,
                               x_scale=np.abs(start) + 0.1).x
    c1, s1, c2, s2 = split(params)
    theta = _solve(_regressors(u1, u2, c1, s1, c2, s2), y2, ridge)
    return TSModel(rng, c1, s1, c2, s2, theta.reshape(y2.shape[1], n1 * n2, 3))


@njit(cache=True, fastmath=True, inline="always")
def ts_eval_pair(m: TSArrays, x1: float, x2: float, k0: int, k1: int) -> tuple[float, float]:
    """Outputs ``k0`` and ``k1`` of a packed TS model at (x1, x2) (per-step kernel).

    The memberships mu = exp(-(g (u - c))^2) of an input equal to the last one the record saw
    are kept (exact reuse: on a step the supervisor and the car evaluate C at the same Vx, and
    the car's new GAP is the supervisor's next reported GAP; over a plant tick GAP is held).
    The rules' firing strengths are w_ij = mu1_i mu2_j (so their sum is the product of the two
    membership sums), and an output is sum w (p0 + p1 u1 + p2 u2) / sum w: three dot products
    with w. One body on purpose: numba counts references to the arrays at every call boundary.
    """
    n1, n2, mfs, work, theta = m.n1, m.n2, m.mfs, m.work, m.theta
    n = n1 * n2
    last = n1 + n2 + n + 1
    u1 = (x1 - m.lo1) * m.scale1
    u2 = (x2 - m.lo2) * m.scale2
    new1 = u1 != work[last]
    new2 = u2 != work[last + 1]
    if new1:
        for i in range(n1):
            d = mfs[n1 + i] * (u1 - mfs[i])
            work[i] = math.exp(-d * d)
        work[last] = u1
    if new2:
        c2 = 2 * n1
        for j in range(n2):
            d = mfs[c2 + n2 + j] * (u2 - mfs[c2 + j])
            work[n1 + j] = math.exp(-d * d)
        work[last + 1] = u2
    w = n1 + n2
    if new1 or new2:
        total = 0.0
        for i in range(n1):
            for j in range(n2):
                work[w + i * n2 + j] = work[i] * work[n1 + j]
                total += work[w + i * n2 + j]
        work[w + n] = total
    p = 3 * n * k0
    q = 3 * n * k1
    a0 = a1 = a2 = b0 = b1 = b2 = 0.0
    for r in range(n):
        wr = work[w + r]
        a0 += wr * theta[p + r]
        a1 += wr * theta[p + n + r]
        a2 += wr * theta[p + 2 * n + r]
        b0 += wr * theta[q + r]
        b1 += wr * theta[q + n + r]
        b2 += wr * theta[q + 2 * n + r]
    den = work[w + n]
    return (a0 + a1 * u1 + a2 * u2) / den, (b0 + b1 * u1 + b2 * u2) / den


@njit(cache=True, fastmath=True, inline="always")
def ts_eval(m: TSArrays, x1: float, x2: float, k: int) -> float:
    """Output ``k`` of the packed TS model ``m`` at (x1, x2) (per-step kernel)."""
    return ts_eval_pair(m, x1, x2, k, k)[0]
