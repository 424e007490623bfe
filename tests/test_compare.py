"""Ride metrics (W_k against ISO 2631-1's table, tyre load, travel) and hil compare."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import signal

from hil.cli import main
from hil.config import ConfigError, load
from hil.studies.compare import pareto_front, road_overrides, strategy_cases
from hil.studies.metrics import wk_analog, wk_filter

# ISO 2631-1:1997 Table 3, W_k (x 1000) at the one-third octave centres
WK_TABLE = {1.0: 482, 2.0: 531, 4.0: 967, 5.0: 1039, 8.0: 1036, 10.0: 988, 16.0: 768,
            31.5: 405, 63.0: 186}


def test_wk_matches_the_standards_table() -> None:
    z, p, k = wk_analog()
    f = np.array(list(WK_TABLE))
    _, h = signal.freqs_zpk(z, p, k, 2 * np.pi * f)
    assert np.abs(h) * 1000 == pytest.approx(list(WK_TABLE.values()), rel=0.02)


def test_wk_filter_weights_a_sine_by_its_gain() -> None:
    dt = 6.57e-5
    t = np.arange(0.0, 10.0, dt)
    y = wk_filter(np.sin(2 * np.pi * 1.0 * t), dt)
    assert np.sqrt(2 * np.mean(y[t > 5] ** 2)) == pytest.approx(0.482, rel=0.02)


def test_pareto_front() -> None:
    pts = [(1.0, 5.0), (2.0, 2.0), (3.0, 3.0), (5.0, 1.0), (2.0, 2.0)]
    assert pareto_front(pts) == [0, 1, 3, 4]


def test_road_specs() -> None:
    cfg = load()
    o = road_overrides(cfg, "iso:C@100")
    assert o["road.iso8608.road_class"] == "C" and o["road.speed_kmh"] == 100.0
    assert o["simulation.duration"] == pytest.approx(cfg.road.iso8608.length / (100 / 3.6))
    assert road_overrides(cfg, "bumps") == {"road.profile": "bumps"}
    for bad in ("iso:Z@100", "iso:C", "mud@3", "csv:@80"):
        with pytest.raises(ConfigError):
            road_overrides(cfg, bad)
    assert {"skyhook", "lqr_clipped", "active1"} <= set(strategy_cases(cfg).cases)


def test_compare_cli(tmp_path, capsys) -> None:
    out = tmp_path / "cmp"
    argv = ["compare", "--json", "--road", "iso:B@60", "--road", "bumps", "--strategy", "passive",
            "--strategy", "hard", "--strategy", "skyhook", "--strategy", "active2", "--out",
            str(out), "--set", "road.iso8608.length=15.0", "--set", "simulation.duration=1.0"]
    assert main(argv) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 8
    by = {(r["road"], r["strategy"]): r for r in rows}
    for road in ("iso:B@60", "bumps"):
        # the valve held at C_max is the passive car at C = 2000 within the valve's small lag
        assert by[(road, "hard")]["wk_acc_rms_ms2"] == pytest.approx(
            by[(road, "passive")]["wk_acc_rms_ms2"], rel=0.02)
        # skyhook trades road holding for comfort against the hard damper
        assert by[(road, "skyhook")]["wk_acc_rms_ms2"] < by[(road, "hard")]["wk_acc_rms_ms2"]
        assert by[(road, "passive")]["valve_active_pct"] == 0.0
    assert (out / "compare.png").stat().st_size > 1000
    assert (out / "compare.csv").read_text().count("\n") == 9
    assert main(["compare", "--road", "iso:Q@1"]) == 2
    assert main(["compare", "--strategy", "nope"]) == 2


@pytest.mark.parametrize("mode", ["skyhook", "lqr_clipped"])
def test_a_strategy_runs_in_the_controller_node_as_in_the_simulation(mode) -> None:
    from hil.studies.mil import run_bench_case
    from hil.studies.simulate import run_case
    # the bench runs the DBC's SCENARIO labels: the law goes into one of those cases
    cfg = load(None, [f"cases.active1.mode={mode}", "simulation.duration=0.6"])
    sim = run_case(cfg, "active1").metrics
    bench = run_bench_case(cfg, "active1").metrics
    assert bench["rms_body_m"] == pytest.approx(sim["rms_body_m"], rel=0.03)
    assert bench["valve_active_s"] > 0 and sim["valve_active_s"] > 0
