"""Direct neural-fuzzy model of the damper: bellows and valve-core forces over (GAP, Vx).

As in the paper, the simulation and the supervisor evaluate the forces with fast Takagi-Sugeno
models fitted to the hydrodynamic reference (:mod:`hil.plant.damper`), and the GAP command with
the analytical inverse. The transforms are chosen so that the fit is accurate where it matters:

- inputs: x1 = ln GAP (the coefficient goes as h^-3 .. h^-2, a straight line in ln h) and
  x2 = |Vx| (both forces are odd or even in Vx, so only |Vx| carries information);
- bellows: one output, ln C(GAP, |Vx|); F_bellows = C·Vx. A log-space fit spreads the error as
  a relative error of C, which is what the supervisor's C_actual = F/Vx and the 1 % round trip
  through the inverse need, over a coefficient that spans two decades on the domain;
- valve core: two outputs sharing the premises, from the odd and even parts of F_valve in Vx,
  O = (F(v) - F(-v))/2 and E = (F(v) + F(-v))/2, fitted as ln(O/|v|) and ln(E/v^2); then
  F_valve = Vx·exp(y_odd) + Vx^2·exp(y_even). Both parts are positive on the domain (checked).

GAP is clipped to [gap_min, gap_max] and |Vx| to vx_max inside the fuzzy inputs (the force still
scales with the true Vx). The fitted parameters ship as ``damper_fit.json`` with the geometry
they were fitted for; :func:`load_direct_model` refits in memory when the configuration differs.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from hil.config_types import DamperConfig
from hil.plant import damper, fuzzy
from hil.plant.fuzzy import TSArrays, TSModel, ts_eval, ts_eval_pair

FIT_FILE = "damper_fit.json"
_FIT_GRID = 16          # samples per input for fitting
_REFINE_EVALS = 12      # premise refinement budget (residual evaluations)
_CHECK_GRID = 101       # samples per axis of the error report


class DirectArrays(NamedTuple):
    """The direct model as the per-step kernels take it: its input domain and both TS models."""

    gap_min: float
    gap_max: float
    vx_max: float
    bellows: TSArrays      # one output: ln C
    valve: TSArrays        # two outputs: ln(odd part / |Vx|), ln(even part / Vx^2)


@dataclass(frozen=True)
class DirectModel:
    """Fitted direct model; ``packed`` feeds the njit kernels of this module."""

    params: DamperConfig
    bellows: TSModel
    valve: TSModel
    report: dict[str, Any]

    def _inputs(self, gap: np.ndarray | float, vx: np.ndarray | float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v = np.asarray(vx, dtype=float)
        h = np.clip(np.asarray(gap, dtype=float), self.params.gap_min, self.params.gap_max)
        return np.log(h), np.minimum(np.abs(v), self.params.vx_max), v

    def coefficient(self, gap: np.ndarray | float, vx: np.ndarray | float) -> np.ndarray:
        """Damping coefficient C(GAP, Vx) [Ns/m]."""
        x1, x2, _ = self._inputs(gap, vx)
        return np.exp(self.bellows.evaluate(x1, x2)[..., 0])

    def bellows_force(self, gap: np.ndarray | float, vx: np.ndarray | float) -> np.ndarray:
        """Bellows force C·Vx [N]."""
        return self.coefficient(gap, vx) * np.asarray(vx, dtype=float)

    def valve_force(self, gap: np.ndarray | float, vx: np.ndarray | float) -> np.ndarray:
        """Valve-core force F_valve [N] of eq. (5), positive closing."""
        x1, x2, v = self._inputs(gap, vx)
        y = np.exp(self.valve.evaluate(x1, x2))
        return v * y[..., 0] + v * v * y[..., 1]

    def fit_report(self) -> dict[str, Any]:
        return dict(self.report)

    @property
    def n_mfs(self) -> int:
        """Gaussian membership functions per input."""
        return self.params.fuzzy_mfs

    @property
    def packed(self) -> DirectArrays:
        p = self.params
        return DirectArrays(p.gap_min, p.gap_max, p.vx_max, self.bellows.packed, self.valve.packed)

    def to_dict(self) -> dict[str, Any]:
        return {"geometry": asdict(self.params), "bellows": self.bellows.to_dict(),
                "valve": self.valve.to_dict(), "report": self.report}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DirectModel:
        return cls(DamperConfig(**d["geometry"]), TSModel.from_dict(d["bellows"]),
                   TSModel.from_dict(d["valve"]), d["report"])


def _training_set(p: DamperConfig, n: int) -> tuple[np.ndarray, ...]:
    """Inputs and transformed targets: ln C on |Vx| in [0, vx_max], valve parts on |Vx| > 0."""
    lh = np.linspace(math.log(p.gap_min), math.log(p.gap_max), n)
    h, v = np.meshgrid(np.exp(lh), np.linspace(0.0, p.vx_max, n), indexing="ij")
    y_c = np.log(damper.coefficient(p, h, v))
    vv = np.maximum(v, p.vx_max * 1e-3)     # odd/even parts need Vx != 0
    f_pos, f_neg = damper.valve_force(p, h, vv), damper.valve_force(p, h, -vv)
    odd, even = (f_pos - f_neg) / (2 * vv), (f_pos + f_neg) / (2 * vv**2)
    if np.any(odd <= 0) or np.any(even <= 0):
        raise ValueError("valve force: odd/even parts not positive on the domain, "
                         "the log transform of the direct model does not apply")
    return np.log(h), v, y_c, vv, np.stack([np.log(odd), np.log(even)], axis=-1).reshape(-1, 2)


def fit_direct_model(p: DamperConfig) -> DirectModel:
    """Fit both TS models (``p.fuzzy_mfs`` membership functions per input) to the reference and
    measure the error report."""
    n_mfs = p.fuzzy_mfs
    t0 = time.perf_counter()
    lh, v, y_c, vv, y_v = _training_set(p, _FIT_GRID)
    ranges = (math.log(p.gap_min), math.log(p.gap_max), 0.0, p.vx_max)
    bellows = fuzzy.fit(lh, v, y_c.ravel(), (n_mfs, n_mfs), ranges, refine=_REFINE_EVALS)
    valve = fuzzy.fit(lh, vv, y_v, (n_mfs, n_mfs), ranges, refine=_REFINE_EVALS)
    model = DirectModel(p, bellows, valve, {})
    report = error_report(model)
    report["fit_seconds"] = time.perf_counter() - t0
    return DirectModel(p, bellows, valve, report)


def _error(model_value: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    span = float(ref.max() - ref.min())
    err = model_value - ref
    return {"rms_pct_of_range": float(100 * np.sqrt(np.mean(err**2)) / span),
            "max_pct_of_range": float(100 * np.abs(err).max() / span),
            "max_abs": float(np.abs(err).max()), "range": span}


def error_report(model: DirectModel) -> dict[str, Any]:
    """Errors of ``model`` against the reference on a grid over the working domain.

    Forces: RMS and max error in % of the reference range over GAP in [gap_min, gap_max] (log
    spaced) and Vx in [-vx_max, vx_max]. Coefficient: max relative error, everywhere and where
    C is in [c_min, c_max]. Round trip: for C in [c_min, c_max], GAP = inverse(C, Vx) where it is
    not clipped, the max relative error of the model's C at that GAP.
    """
    p = model.params
    n = _CHECK_GRID
    h, v = np.meshgrid(np.geomspace(p.gap_min, p.gap_max, n),
                       np.linspace(-p.vx_max, p.vx_max, n), indexing="ij")
    c_ref = damper.coefficient(p, h, v)
    c_rel = np.abs(model.coefficient(h, v) / c_ref - 1)
    in_range = (c_ref >= p.c_min) & (c_ref <= p.c_max)
    c_t, v_t = np.meshgrid(np.linspace(p.c_min, p.c_max, n), np.linspace(-p.vx_max, p.vx_max, n))
    gap = damper.gap_for_coefficient(p, c_t, v_t)
    free = (gap > p.gap_min) & (gap < p.gap_max)
    trip = np.abs(model.coefficient(gap[free], v_t[free]) / c_t[free] - 1)
    return {"bellows_force": _error(model.bellows_force(h, v), damper.bellows_force(p, h, v)),
            "valve_force": _error(model.valve_force(h, v), damper.valve_force(p, h, v)),
            "coefficient_max_rel_pct": float(100 * c_rel.max()),
            "coefficient_max_rel_pct_in_c_range": float(100 * c_rel[in_range].max()),
            "inverse_round_trip_max_rel_pct": float(100 * trip.max()),
            "a": damper.hydraulics(p).a, "b": damper.hydraulics(p).b, "rules_per_model": model.n_mfs**2,
            "grid": f"{n} x {n}"}


def _packaged_path() -> Path:
    return Path(str(resources.files("hil.plant").joinpath(FIT_FILE)))


def save(model: DirectModel, path: str | Path | None = None) -> Path:
    out = Path(path) if path is not None else _packaged_path()
    out.write_text(json.dumps(model.to_dict(), indent=1) + "\n")
    return out


_CACHE: dict[str, DirectModel] = {}


def load_direct_model(d: DamperConfig) -> DirectModel:
    """The packaged fit if it matches the damper ``d``; otherwise a fresh in-memory fit."""
    key = json.dumps(asdict(d), sort_keys=True)
    if key not in _CACHE:
        stored = DirectModel.from_dict(json.loads(_packaged_path().read_text()))
        if stored.params == d:
            _CACHE[key] = stored
        else:
            print("hil: damper geometry differs from damper_fit.json, refitting the direct "
                  "model in memory", file=sys.stderr)
            _CACHE[key] = fit_direct_model(d)
    return _CACHE[key]


@njit(cache=True, inline="always")
def _clip_inputs(gap_min: float, gap_max: float, vx_max: float, gap: float,
                 vx: float) -> tuple[float, float]:
    """The fuzzy inputs (ln GAP, |Vx|), clipped to the domain (scalars: see ts_eval_pair)."""
    return math.log(min(max(gap, gap_min), gap_max)), min(abs(vx), vx_max)


@njit(cache=True, inline="always")
def direct_coefficient(m: DirectArrays, gap: float, vx: float) -> float:
    """C(GAP, Vx) [Ns/m] from ``DirectModel.packed`` (per-step kernel)."""
    x1, x2 = _clip_inputs(m.gap_min, m.gap_max, m.vx_max, gap, vx)
    return math.exp(ts_eval(m.bellows, x1, x2, 0))


@njit(cache=True, inline="always")
def direct_bellows_force(m: DirectArrays, gap: float, vx: float) -> float:
    """Bellows force [N] from ``DirectModel.packed`` (per-step kernel)."""
    return direct_coefficient(m, gap, vx) * vx


@njit(cache=True, inline="always")
def direct_valve_force(m: DirectArrays, gap: float, vx: float) -> float:
    """Valve-core force F_valve [N], positive closing, from ``DirectModel.packed``."""
    x1, x2 = _clip_inputs(m.gap_min, m.gap_max, m.vx_max, gap, vx)
    odd, even = ts_eval_pair(m.valve, x1, x2, 0, 1)
    return vx * math.exp(odd) + vx * vx * math.exp(even)
