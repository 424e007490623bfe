"""STEPS 2-3 of the paper, and the other semi-active laws, behind one per-step kernel.

Every strategy turns (state x, Vx, reported GAP, last demand) into a demand (MODE, C_opt,
GAP_ref): :func:`law_step`, called by the single-process simulation and by the controller node
alike, with a :class:`Law` record built once from the configuration (:func:`law_from_config`).

The paper's law (``mode: active``, systems 1 and 2 differ by the performance index):

* if |Vx| <= performance index, or Vx changed sign since the last tick (``supervisor.gate:
  crossing``, default: a crossing passes through the band even when no sample lands in it), the
  valve is commanded fully open (C = C_min);
* else u = -K x, dC = u / Vx and C_opt = clip(C_base + dC, C_min, C_max) where C_base is the
  coefficient the valve really gives now, C_actual = F_direct(GAP_reported, Vx) / Vx
  (``accumulate``, the paper's literal text), or C_min (``offset``, where u is read as the force
  above the fully open damper, the LQR having been designed on A(C_min));
* the damping rate |dC/dt| <= rate_limit, with dt the supervisor period, bounds either the
  commanded coefficient, |C_opt(k) - C_opt(k-1)| <= rate_limit * period (``rate_on: command``,
  the default), or only the increment over C_actual (``rate_on: actual``, which never lets the
  command lead the valve). On re-activation the rate-limited command starts from C_actual, not
  from the C_min of the open valve (which the valve has not reached yet);
* GAP_ref = inverse(C_opt, Vx), the analytical inverse of the damper model.

Inside the C bounds the rate limit binds on most active steps (about 95 % on the default track),
so the law is in effect a rate-limited sign law: Q mostly sets the switching surface.

The other strategies (``mode`` of a case; gains in ``strategies``), all with F = C Vx, C in
[C_min, C_max], and C_min where the wanted force has the wrong sign for a damper:

* ``soft`` / ``hard``: the valve held at C_min / C_max (the passive car with the valve);
* ``skyhook_onoff``: C_max when dyS Vx > 0, else C_min;
* ``skyhook``, ``groundhook``: the wanted force c_sky dyS (skyhook) or -c_ground dyR
  (groundhook), C = F / Vx;
* ``hybrid``: the hybrid skyhook-groundhook law of Ahmadian: each term gated by its own sign
  condition first — the skyhook term c_sky dyS only while dyS Vx > 0, the groundhook term
  -c_ground dyR only while -dyR Vx > 0 (else each is 0) — then blended, F = blend * skyhook +
  (1 - blend) * groundhook, C = F / Vx (C_min when both gates are shut);
* ``hybrid_sum``: the two ungated terms blended and the sum clipped, F = blend c_sky dyS -
  (1 - blend) c_ground dyR (a term of the wrong sign then lowers the other's force);
* ``lqr_clipped``: clipped-optimal LQR, the wanted force C_min Vx + u with u = -K x, no gate
  and no rate limit.

With ``supervisor.estimator: kalman`` every law reads the estimate, Vx included.
"""

from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple

import numpy as np
from numba import njit

from hil.config_types import CaseConfig, DamperConfig, StrategiesConfig, SupervisorConfig
from hil.contract.enums import Mode
from hil.plant.damper import InverseParams, inverse_gap
from hil.plant.direct import DirectArrays, direct_coefficient
from hil.supervision.lqr import KalmanDesign

# GAP_CMD.MODE, by its DBC labels (ints: numba kernels freeze them as constants).
MODE_OPEN, MODE_ACTIVE, MODE_HOLD = int(Mode.OPEN), int(Mode.ACTIVE), int(Mode.HOLD)


class Strategy(IntEnum):
    """The control laws (config ``cases.*.mode``); ``passive`` is the car without the valve."""

    PAPER = 0           # "active"
    FIXED = 1           # "soft", "hard"
    SKYHOOK_ONOFF = 2
    FORCE = 3           # "skyhook", "groundhook", "hybrid_sum"
    LQR_CLIPPED = 4
    HYBRID = 5          # "hybrid": each term gated by its own sign, then blended


_PAPER, _FIXED, _SKYHOOK_ONOFF, _FORCE, _HYBRID = (
    int(Strategy.PAPER), int(Strategy.FIXED), int(Strategy.SKYHOOK_ONOFF), int(Strategy.FORCE),
    int(Strategy.HYBRID))

STRATEGY_OF_MODE = {"active": Strategy.PAPER, "soft": Strategy.FIXED, "hard": Strategy.FIXED,
                    "skyhook_onoff": Strategy.SKYHOOK_ONOFF, "skyhook": Strategy.FORCE,
                    "groundhook": Strategy.FORCE, "hybrid": Strategy.HYBRID,
                    "hybrid_sum": Strategy.FORCE, "lqr_clipped": Strategy.LQR_CLIPPED}


class Law(NamedTuple):
    """One strategy's parameters, as the per-step kernel takes them."""

    strategy: int
    index: float             # performance index [m/s] (paper's law)
    dc_max: float            # rate_limit * period [Ns/m per tick] (paper's law)
    c_min: float
    c_max: float
    accumulate: bool         # C_opt = C_actual + dC (else C_min + dC)
    open_instant: bool       # below the index: C_min at once (else rate-limited)
    rate_on_command: bool    # the rate limit bounds C_opt(k) - C_opt(k-1) (else C_opt - C_actual)
    sign_crossing: bool      # a sign change of Vx counts as passing through the band
    c_fixed: float           # soft / hard
    c_sky: float             # wanted force c_sky dyS - c_ground dyR
    c_ground: float
    k: np.ndarray            # LQR gain on [yS, yR, dyS, dyR], u = -K x


class Demand(NamedTuple):
    """What a law asks of the valve this tick, and the Vx it read (the next tick's sign test)."""

    mode: int
    c_opt: float
    gap_ref: float
    vx: float


def law_from_config(case: CaseConfig, s: SupervisorConfig, d: DamperConfig, g: StrategiesConfig,
                    period: float, k: np.ndarray) -> Law:
    """The law of ``case`` (not ``passive``) at supervisor period ``period``, LQR gain ``k``."""
    mode = case.mode
    blended = (g.hybrid.blend * g.hybrid.c_sky, (1.0 - g.hybrid.blend) * g.hybrid.c_ground)
    c_sky, c_ground = {"skyhook": (g.skyhook.c_sky, 0.0),
                       "groundhook": (0.0, g.groundhook.c_ground),
                       "hybrid": blended, "hybrid_sum": blended,
                       }.get(mode, (0.0, 0.0))
    c_fixed = {"soft": d.c_min, "hard": d.c_max}.get(mode, 0.0)
    return Law(int(STRATEGY_OF_MODE[mode]), float(case.index or 0.0),
               s.rate_limit * period, d.c_min, d.c_max,
               s.c_update == "accumulate", s.open_mode == "instant",
               s.rate_on == "command", s.gate == "crossing",
               c_fixed, c_sky, c_ground, np.ascontiguousarray(k, dtype=np.float64))


@njit(cache=True)
def initial_demand(law: Law, gap_open: float) -> Demand:
    """The demand before the first tick: the valve open, at rest."""
    return Demand(MODE_OPEN, law.c_min, gap_open, 0.0)


@njit(cache=True, inline="always")
def _paper_law(p: Law, x: np.ndarray, vx: float, gap_reported: float, last: Demand,
               damper: DirectArrays) -> tuple[int, float]:
    crossed = p.sign_crossing and vx * last.vx < 0.0
    if abs(vx) <= p.index or crossed:
        if p.open_instant:
            return MODE_OPEN, p.c_min
        return MODE_OPEN, max(p.c_min, last.c_opt - p.dc_max)
    u = 0.0
    for j in range(4):
        u -= p.k[j] * x[j]
    c_actual = direct_coefficient(damper, gap_reported, vx)
    c_base = c_actual if p.accumulate else p.c_min
    c_prev = last.c_opt if last.mode == MODE_ACTIVE else c_actual
    dc = u / vx
    if p.rate_on_command:
        c_opt = min(max(c_base + dc, c_prev - p.dc_max), c_prev + p.dc_max)
    else:
        c_opt = c_base + min(max(dc, -p.dc_max), p.dc_max)
    return MODE_ACTIVE, min(max(c_opt, p.c_min), p.c_max)


@njit(cache=True, inline="always")
def _force_law(p: Law, f_wanted: float, vx: float) -> tuple[int, float]:
    """C for a wanted damper force: F / Vx in [C_min, C_max], C_min if F opposes Vx."""
    c = min(max(f_wanted / vx, p.c_min), p.c_max) if f_wanted * vx > 0.0 else p.c_min
    return (MODE_ACTIVE if c > p.c_min else MODE_OPEN), c


@njit(cache=True, inline="always")
def law_step(p: Law, x: np.ndarray, vx: float, gap_reported: float, last: Demand,
             damper: DirectArrays, inv: InverseParams) -> Demand:
    """One supervisor tick of any strategy: the new demand."""
    if p.strategy == _PAPER:
        mode, c_opt = _paper_law(p, x, vx, gap_reported, last, damper)
    elif p.strategy == _FIXED:
        mode, c_opt = (MODE_ACTIVE if p.c_fixed > p.c_min else MODE_OPEN), p.c_fixed
    elif p.strategy == _SKYHOOK_ONOFF:
        mode, c_opt = (MODE_ACTIVE, p.c_max) if x[2] * vx > 0.0 else (MODE_OPEN, p.c_min)
    elif p.strategy == _FORCE:
        mode, c_opt = _force_law(p, p.c_sky * x[2] - p.c_ground * x[3], vx)
    elif p.strategy == _HYBRID:
        sky = p.c_sky * x[2] if x[2] * vx > 0.0 else 0.0          # skyhook's own condition
        ground = -p.c_ground * x[3] if -x[3] * vx > 0.0 else 0.0   # groundhook's own condition
        mode, c_opt = _force_law(p, sky + ground, vx)
    else:                      # Strategy.LQR_CLIPPED
        u = 0.0
        for j in range(4):
            u -= p.k[j] * x[j]
        mode, c_opt = _force_law(p, p.c_min * vx + u, vx)
    return Demand(mode, c_opt, inverse_gap(inv, c_opt, vx), vx)


@njit(cache=True)
def kalman_step(xa: np.ndarray, kf: KalmanDesign, y: np.ndarray, f_prev: float,
                f_now: float) -> None:
    """Predict with the force held over the last period, then correct with the sensors ``y``.

    ``xa`` (estimate of [yS, yR, dyS, dyR, yW]) is updated in place.
    """
    xp = kf.ad @ xa + kf.bd * f_prev
    innov = y - kf.c @ xp - kf.d * f_now
    xa[:] = xp + kf.m @ innov
