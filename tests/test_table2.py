"""Table 2 as bands: over a sub-step shift of the road and over bump length."""

from __future__ import annotations

import json

import pytest

from hil.cli import main
from hil.config import load
from hil.report.paper import PAPER_TABLE2
from hil.studies.table2 import reductions, shifted, table2_bands, with_length


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load()


@pytest.fixture(scope="module")
def bands(cfg) -> dict:
    return {b.case: b for b in table2_bands(cfg, phases=(0.25, 0.5, 0.75), lengths=(2.0, 3.0))}


def test_shift_moves_the_bumps_by_a_fraction_of_a_step(cfg) -> None:
    out = shifted(cfg, 0.5)
    ds = 0.5 * cfg.simulation.dt * cfg.road.speed_kmh / 3.6
    for a, b in zip(cfg.road.bumps, out.road.bumps, strict=True):
        assert b.position - a.position == pytest.approx(ds)
    assert cfg.road.bumps[0].position == 5.0          # not mutated


def test_the_chosen_track_lies_inside_its_bands(bands) -> None:
    for b in bands.values():
        assert b.phase_pct[0] <= b.point_pct <= b.phase_pct[1]
        assert b.length_pct[0] <= b.point_pct <= b.length_pct[1]


def test_the_road_phase_no_longer_moves_system_2_by_points(bands) -> None:
    """With the crossing gate and the restart from C_actual, less than a step of road shift
    moves each reduction by well under one point (it was +-1.2 points for system 2)."""
    for b in bands.values():
        assert b.phase_pct[1] - b.phase_pct[0] < 1.0


def test_ordering_holds_at_every_length(cfg) -> None:
    for length in (2.0, 2.5, 3.0):
        r = reductions(with_length(cfg, length), ["active1", "active2"])
        assert r["active2"] > r["active1"] > 0.0


def test_points_within_five_of_the_paper_and_the_rate_limit_binds(bands) -> None:
    for name, b in bands.items():
        assert abs(b.point_pct - PAPER_TABLE2[name][2]) <= 5.0
        assert b.rate_limit_binds_pct > 90.0     # a rate-limited sign law inside the C bounds


def test_simulate_bands_json_and_usage(capsys) -> None:
    assert main(["simulate", "--json", "--bands", "--case", "passive", "--case", "active1",
                 "--set", "cases.active2.index=1e-4"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["bands"]) == {"active1", "active2"}
    assert set(doc["bands"]["active1"]) == {"point_pct", "phase_band_pct", "length_band_pct",
                                            "rate_limit_binds_pct"}
    assert main(["simulate", "--bands", "--bench"]) == 2
    assert "--bands" in capsys.readouterr().err
