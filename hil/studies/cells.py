"""One cell of a study: a pure function of (configuration, overrides, case) -> metrics.

Nothing else goes in (no global state, no clock, no file): the road's random phases come from
``road.iso8608.seed``, the LQG's sensor noise from ``supervisor.kalman.seed``, so a cell gives
the same numbers in any process on any machine (`hil compare`, `hil sweep`, a Dask worker).
"""

from __future__ import annotations

from typing import Any

from hil.config import Config, override
from hil.studies.metrics import ride_metrics
from hil.studies.simulate import run_case


def run_cell(cfg: Config, overrides: dict[str, Any], case: str) -> dict[str, float]:
    """The ride metrics of ``case`` on ``cfg`` with dotted ``overrides`` applied."""
    c = override(cfg, overrides)
    if case not in c.cases:
        raise ValueError(f"unknown case {case!r}")
    return ride_metrics(run_case(c, case).signals, c).as_dict()


def warm_up(cfg: Config) -> None:
    """Compile (or load from numba's cache) the kernels once in this process."""
    short = override(cfg, {"simulation.duration": 10 * cfg.simulation.dt})
    for name in short.cases:
        run_case(short, name)
