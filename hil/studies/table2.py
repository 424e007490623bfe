"""Table 2 as bands: how far the reductions move over what the paper leaves open about the track.

Two things the text does not fix move the result: where the road's samples fall within one
step (a sub-step phase of the road, which decides on which samples Vx lands near its zero
crossings), and the length of the obstacles (Figure 6 is lost). :func:`table2_bands` runs the
default geometry with the road shifted by fractions of a step, and the same track with other bump
lengths (each length's height recalibrated so that passive body RMS is the paper's 1.23 mm),
and reports, per case, the band [min, max] of the reduction beside the chosen track's point.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from hil.config_types import Config
from hil.studies.simulate import (
    MODE_ACTIVE,
    PASSIVE_TARGET_M,
    calibrate_height,
    run_case,
    with_bumps,
)

DEFAULT_PHASES = (0.0, 0.2, 0.4, 0.6, 0.8)
DEFAULT_LENGTHS = (2.0, 2.25, 2.5, 2.75, 3.0)


@dataclass(frozen=True)
class Band:
    """One case: the chosen track's reduction [%] and its band over phase and over length."""

    case: str
    point_pct: float
    phase_pct: tuple[float, float]
    length_pct: tuple[float, float]
    rate_limit_binds_pct: float     # active steps inside the C bounds where |dC_opt| hit the limit

    def as_dict(self) -> dict:
        return {"point_pct": self.point_pct, "phase_band_pct": list(self.phase_pct),
                "length_band_pct": list(self.length_pct),
                "rate_limit_binds_pct": self.rate_limit_binds_pct}


def shifted(cfg: Config, phase: float) -> Config:
    """``cfg`` with every bump moved later by ``phase`` of one simulation step."""
    ds = phase * cfg.simulation.dt * cfg.road.speed_kmh / 3.6
    return with_bumps(cfg, tuple(dataclasses.replace(b, position=b.position + ds)
                                 for b in cfg.road.bumps))


def with_length(cfg: Config, length: float) -> Config:
    """``cfg`` with every bump ``length`` long, the same start, height recalibrated."""
    out = with_bumps(cfg, tuple(dataclasses.replace(b, length=length) for b in cfg.road.bumps))
    return calibrate_height(out, PASSIVE_TARGET_M)[0]


def reductions(cfg: Config, cases: list[str]) -> dict[str, float]:
    """Reduction [%] of each active case against the passive case of the same road."""
    passive = next(n for n, c in cfg.cases.items() if c.mode == "passive")
    ref = run_case(cfg, passive).metrics["rms_body_m"]
    return {n: 100.0 * (1.0 - run_case(cfg, n).metrics["rms_body_m"] / ref) for n in cases}


def rate_limit_share(cfg: Config, case: str) -> float:
    """Percent of active steps with C_opt strictly inside [C_min, C_max] (after the first step of
    each active span) where the command moved by the full rate limit: there the law is in effect
    a rate-limited sign law, and Q mostly sets where the sign switches."""
    sig = run_case(cfg, case).signals
    active = sig["mode"] == MODE_ACTIVE
    c = sig["c_opt"][1:]
    d = cfg.damper
    inside = active[1:] & active[:-1] & (c > d.c_min) & (c < d.c_max)
    step = np.abs(np.diff(sig["c_opt"]))[inside]
    dc = cfg.supervisor.rate_limit * cfg.simulation.dt
    return float(100.0 * np.mean(step >= dc * (1.0 - 1e-9))) if step.size else 0.0


def table2_bands(cfg: Config, phases: tuple[float, ...] = DEFAULT_PHASES,
                 lengths: tuple[float, ...] = DEFAULT_LENGTHS) -> list[Band]:
    """Bands of the paper-law cases of ``cfg`` (a ``bumps`` road) over phase and bump length."""
    cases = [n for n, c in cfg.cases.items() if c.mode == "active"]
    point = reductions(cfg, cases)
    by_phase = [reductions(shifted(cfg, ph), cases) for ph in phases]
    by_length = [reductions(with_length(cfg, ln), cases) for ln in lengths]

    def band(rows: list[dict[str, float]], name: str) -> tuple[float, float]:
        values = [r[name] for r in rows] + [point[name]]
        return min(values), max(values)

    return [Band(n, point[n], band(by_phase, n), band(by_length, n), rate_limit_share(cfg, n))
            for n in cases]
