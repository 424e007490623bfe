"""Physical hydrodynamic reference of the bellows damper, and its analytical inverse.

The bellows (effective area A_b) pumps Q = A_b·Vx through a fixed laminar restrictor (C0) in
series with the piezo valve. The valve is an annular land of radial length L on a seat of diameter
D, opened by GAP = h. Its pressure drop has a laminar part (flow between parallel plates of width
pi·D over the land) and a turbulent part (sharp orifice of area pi·D·h, discharge coefficient Cd)::

    dp_land    = 12 mu L Q / (pi D h^3)
    dp_orifice = rho Q^2 / (2 Cd^2 (pi D h)^2)

With F = A_b·dp_total and C = F/Vx the damping coefficient is

    C(h, Vx) = C0 + a/h^3 + b|Vx|/h^2,   a = 12 mu L A_b^2 / (pi D),
                                          b = rho A_b^3 / (2 Cd^2 pi^2 D^2)

For the default sizing (oil 870 kg/m^3, 0.03 Pa s, bellows 25 mm, seat 60 mm, land 0.2 mm, Cd 0.7)
this gives a = 9.204e-11 N s m^2 and b = 2.955e-6 N s^2; fully open (GAP 300 µm) C is
453.4-468.2 Ns/m for |Vx| <= 0.45 m/s.

Valve-core force, sign convention: ``valve_force`` is F_valve of eq. (5),
``MV g'' + CV g' + KV g = U_PZT - F_valve``, with g = GAP (positive opening), so a positive F_valve
pushes the core towards the seat. The core is pressure balanced except for a stem of diameter d_s
whose area faces the bellows chamber, so the valve pressure drop dp_v = (C - C0)·Vx / A_b acts on
A_s = pi d_s^2/4 and closes the valve in compression (Vx > 0), opens it in rebound. The flow
(jet-reaction) force of the orifice jet, leaving at the jet angle theta to the axis with velocity
Q/(Cd pi D h), closes the valve in both flow directions::

    F_valve = A_s dp_v + rho Q^2 cos(theta) / (Cd pi D h)
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numba import njit, vectorize

from hil.config_types import DamperConfig


class Hydraulics(NamedTuple):
    """The coefficients the damper's sizing gives (module doc): SI units."""

    bellows_area: float      # A_b [m^2]
    stem_area: float         # A_s [m^2]
    a: float                 # laminar land: C_land = a / h^3 [N s m^2]
    b: float                 # turbulent orifice: C_orifice = b |Vx| / h^2 [N s^2]
    flow_force: float        # jet reaction: k Vx^2 / h, k [N s^2 / m]


@lru_cache(maxsize=16)
def hydraulics(d: DamperConfig) -> Hydraulics:
    """The coefficients of the sizing ``d`` (the ``damper`` section of the configuration)."""
    area = math.pi * d.bellows_diameter**2 / 4.0
    return Hydraulics(
        bellows_area=area,
        stem_area=math.pi * d.stem_diameter**2 / 4.0,
        a=12.0 * d.viscosity * d.land_length * area**2 / (math.pi * d.seat_diameter),
        b=d.density * area**3 / (2.0 * d.discharge_coefficient**2 * math.pi**2
                                 * d.seat_diameter**2),
        flow_force=d.density * area**2 * math.cos(d.jet_angle) / (
            d.discharge_coefficient * math.pi * d.seat_diameter))


def coefficient(d: DamperConfig, gap: np.ndarray | float, vx: np.ndarray | float) -> np.ndarray:
    """Reference damping coefficient C(GAP, Vx) [Ns/m] (vectorized)."""
    h, k = np.asarray(gap, dtype=float), hydraulics(d)
    return d.c0 + k.a / h**3 + k.b * np.abs(vx) / h**2


def bellows_force(d: DamperConfig, gap: np.ndarray | float, vx: np.ndarray | float
                  ) -> np.ndarray:
    """Reference bellows force F = C·Vx [N]; positive in compression (Vx > 0)."""
    return coefficient(d, gap, vx) * np.asarray(vx, dtype=float)


def valve_force(d: DamperConfig, gap: np.ndarray | float, vx: np.ndarray | float) -> np.ndarray:
    """Reference valve-core force F_valve [N] of eq. (5), positive closing (see module doc)."""
    v = np.asarray(vx, dtype=float)
    h = np.asarray(gap, dtype=float)
    k = hydraulics(d)
    dp_valve = (coefficient(d, h, v) - d.c0) * v / k.bellows_area
    return k.stem_area * dp_valve + k.flow_force * v**2 / h


@njit(cache=True)
def _gap_root(c0: float, a: float, b: float, gap_min: float, gap_max: float,
              c: float, vx: float) -> float:
    """Positive root of (C - C0) h^3 - b|Vx| h - a = 0, clipped to [gap_min, gap_max].

    With p = -b|Vx|/(C - C0) <= 0 and q = -a/(C - C0) < 0 the depressed cubic h^3 + p h + q has
    exactly one positive root (one sign change). It is the hyperbolic (one real root) or the
    largest trigonometric (three real roots) form of the same expression, which avoids the
    cancellation of Cardano's formula.
    """
    dc = c - c0
    if dc <= 0.0:
        return gap_max
    pa = b * abs(vx) / dc
    qa = a / dc
    if pa == 0.0:
        h = qa ** (1.0 / 3.0)
    else:
        r = 2.0 * math.sqrt(pa / 3.0)
        z = 1.5 * qa / pa * math.sqrt(3.0 / pa)
        if z >= 1.0:
            h = r * math.cosh(math.acosh(z) / 3.0)
        else:
            h = r * math.cos(math.acos(z) / 3.0)
    return min(max(h, gap_min), gap_max)


_gap_root_ufunc = vectorize(cache=True)(_gap_root.py_func)


class InverseParams(NamedTuple):
    """What the analytical inverse needs, as a record the per-step kernels take."""

    c0: float
    a: float
    b: float
    gap_min: float
    gap_max: float


def pack_inverse(d: DamperConfig) -> InverseParams:
    """The record used by :func:`inverse_gap`."""
    k = hydraulics(d)
    return InverseParams(d.c0, k.a, k.b, d.gap_min, d.gap_max)


@njit(cache=True)
def inverse_gap(inv: InverseParams, c: float, vx: float) -> float:
    """GAP [m] that gives coefficient ``c`` at ``vx`` (per-step kernel, ``inv`` from pack_inverse)."""
    return _gap_root(inv.c0, inv.a, inv.b, inv.gap_min, inv.gap_max, c, vx)


def gap_for_coefficient(d: DamperConfig, c: np.ndarray | float,
                        vx: np.ndarray | float) -> np.ndarray:
    """Vectorized analytical inverse GAP(C, Vx) [m], clipped to [gap_min, gap_max]."""
    inv = pack_inverse(d)
    return _gap_root_ufunc(inv.c0, inv.a, inv.b, inv.gap_min, inv.gap_max,
                           np.asarray(c, dtype=float), np.asarray(vx, dtype=float))
