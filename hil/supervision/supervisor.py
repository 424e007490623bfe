"""STEPS 2-3 of the paper: from the vehicle state to the valve's reference GAP.

Each supervisor tick:

* if |Vx| <= performance index, the valve is commanded fully open (C = C_min);
* else u = -K x, dC = u / Vx and C_opt = clip(C_base + dC, C_min, C_max) where C_base is the
  coefficient the valve really gives now, C_actual = F_direct(GAP_reported, Vx) / Vx
  (``accumulate``, the paper's literal text), or C_min (``offset``, where u is read as the force
  above the fully open damper, the LQR having been designed on A(C_min));
* the damping rate |dC/dt| <= rate_limit, with dt the supervisor period, bounds either the
  commanded coefficient, |C_opt(k) - C_opt(k-1)| <= rate_limit * period (``rate_on: command``,
  the default), or only the increment over C_actual, |C_opt - C_actual| <= rate_limit * period
  (``rate_on: actual``). The second is the most literal reading of STEP 3 but is not a rate
  limit: C_actual lags the command by the valve's response (~2 ms, 30 paper steps), so the
  command can move only rate_limit * period ahead of where the valve already is, and the rate
  actually reached depends on the supervisor period and on the valve, not on 30 400 (Ns/m)/s
  (see ``hil sweep``: at the paper's step it is several times slower);
* GAP_ref = inverse(C_opt, Vx), the analytical inverse of the damper model.

The per-tick law is one njit kernel, :func:`supervisor_step`, called by the single-process
simulation and by the controller node alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from hil.config import Config, ConfigError
from hil.contract.enums import Mode
from hil.plant.damper import inverse_gap
from hil.plant.direct import direct_coefficient

# GAP_CMD.MODE, by its DBC labels (ints: numba kernels freeze them as constants).
MODE_OPEN, MODE_ACTIVE, MODE_HOLD = int(Mode.OPEN), int(Mode.ACTIVE), int(Mode.HOLD)

# Layout of the packed parameters of supervisor_step.
P_INDEX, P_DC_MAX, P_C_MIN, P_C_MAX, P_ACCUMULATE, P_OPEN_INSTANT, P_RATE_ON_COMMAND = range(7)


@dataclass(frozen=True)
class SupervisorParams:
    index: float           # performance index [m/s]
    period: float          # supervisor period [s]
    rate_limit: float      # |dC/dt| [(Ns/m)/s]
    c_min: float
    c_max: float
    accumulate: bool
    open_instant: bool
    rate_on_command: bool = True

    @classmethod
    def from_config(cls, cfg: Config, index: float, period: float) -> SupervisorParams:
        s, d = cfg["supervisor"], cfg["damper"]
        if s["rate_on"] not in ("command", "actual"):
            raise ConfigError(f"supervisor.rate_on: {s['rate_on']!r} is not one of command, actual")
        return cls(index, period, s["rate_limit"], d["c_min"], d["c_max"],
                   s["c_update"] == "accumulate", s["open_mode"] == "instant",
                   s["rate_on"] == "command")

    def packed(self) -> np.ndarray:
        return np.array([self.index, self.rate_limit * self.period, self.c_min, self.c_max,
                         float(self.accumulate), float(self.open_instant),
                         float(self.rate_on_command)])


@njit(cache=True)
def supervisor_step(p: np.ndarray, k: np.ndarray, x: np.ndarray, vx: float, gap_reported: float,
                    c_prev: float, damper: tuple, inv: np.ndarray) -> tuple:
    """One tick of the supervisor; returns (mode, C_opt, GAP_ref)."""
    dc_max = p[P_DC_MAX]
    c_min, c_max = p[P_C_MIN], p[P_C_MAX]
    if abs(vx) <= p[P_INDEX]:
        mode = MODE_OPEN
        c_opt = c_min if p[P_OPEN_INSTANT] > 0.5 else max(c_min, c_prev - dc_max)
    else:
        mode = MODE_ACTIVE
        u = 0.0
        for j in range(4):
            u -= k[j] * x[j]
        if p[P_ACCUMULATE] > 0.5:
            c_base = direct_coefficient(damper, gap_reported, vx)
        else:
            c_base = c_min
        dc = u / vx
        if p[P_RATE_ON_COMMAND] > 0.5:
            c_opt = min(max(c_base + dc, c_prev - dc_max), c_prev + dc_max)
        else:
            c_opt = c_base + min(max(dc, -dc_max), dc_max)
        c_opt = min(max(c_opt, c_min), c_max)
    return mode, c_opt, inverse_gap(inv, c_opt, vx)


@njit(cache=True)
def kalman_step(xa: np.ndarray, ad: np.ndarray, bd: np.ndarray, c: np.ndarray, d: np.ndarray,
                m: np.ndarray, y: np.ndarray, f_prev: float, f_now: float) -> None:
    """Predict with the force held over the last period, then correct with the sensors ``y``.

    ``xa`` (estimate of [yS, yR, dyS, dyR, yW]) is updated in place.
    """
    xp = ad @ xa + bd * f_prev
    innov = y - c @ xp - d * f_now
    xa[:] = xp + m @ innov
