"""Strategies x roads: the ride metrics of every control law on every road, and the Pareto
front of comfort (ISO 2631-1 W_k acceleration RMS) against road holding (dynamic tyre load).

A road is named by a spec: ``bumps`` (the configured bump track), ``iso:C@100`` (ISO 8608
class C at 100 km/h, seeded by ``road.iso8608.seed``, the run as long as the road) or
``csv:PATH@80``. A strategy is a case of the configuration; :func:`strategy_cases` adds one case
per semi-active law to the configured ones (the passive car and the paper's systems 1 and 2).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hil.config import Config, ConfigError, override
from hil.studies.cells import run_cell

OTHER_LAWS = ("soft", "hard", "skyhook_onoff", "skyhook", "groundhook", "hybrid", "hybrid_sum",
              "lqr_clipped")
DEFAULT_ROADS = ("iso:B@60", "iso:B@100", "iso:C@60", "iso:C@100", "bumps")


def strategy_cases(cfg: Config) -> Config:
    """``cfg`` with a case for every law that has none yet (named after the law)."""
    have = {c.mode for c in cfg.cases.values()}
    return override(cfg, {f"cases.{m}.mode": m for m in OTHER_LAWS if m not in have})


def road_overrides(cfg: Config, spec: str) -> dict[str, Any]:
    """The configuration keys a road spec sets; raises ConfigError for a bad spec."""
    if spec == "bumps":
        return {"road.profile": "bumps"}
    kind, _, rest = spec.partition(":")
    where, _, speed = rest.rpartition("@")
    try:
        kmh = float(speed)
    except ValueError:
        raise ConfigError(f"road {spec!r}: expected iso:CLASS@KMH, csv:PATH@KMH or bumps") from None
    if kind == "iso" and where in "ABCDEFGH" and len(where) == 1:
        length = cfg.road.iso8608.length
        return {"road.profile": "iso8608", "road.iso8608.road_class": where,
                "road.speed_kmh": kmh, "simulation.duration": length / (kmh / 3.6)}
    if kind == "csv" and where:
        return {"road.profile": "csv", "road.csv.path": where, "road.speed_kmh": kmh}
    raise ConfigError(f"road {spec!r}: expected iso:CLASS@KMH (class A-H), csv:PATH@KMH or bumps")


@dataclass(frozen=True)
class Row:
    road: str
    case: str
    mode: str
    metrics: dict[str, float]


def compare(cfg: Config, roads: list[str], cases: list[str], progress=None) -> list[Row]:
    """Every case on every road (one :func:`run_cell` each)."""
    rows = []
    for road in roads:
        over = road_overrides(cfg, road)
        for case in cases:
            rows.append(Row(road, case, cfg.cases[case].mode, run_cell(cfg, over, case)))
            if progress is not None:
                progress(rows[-1])
    return rows


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats in both coordinates (lower is better)."""
    front = []
    for i, (x, y) in enumerate(points):
        dominated = any((a <= x and b <= y) and (a < x or b < y) for a, b in points)
        if not dominated:
            front.append(i)
    return front
