"""The single-process simulation: python-control agreement, Table 2 of the defaults, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hil.benchmarks.sim import passive_python_control
from hil.cli import main
from hil.config import load
from hil.studies.simulate import (
    PASSIVE_TARGET_M,
    active_per_obstacle,
    calibrate_height,
    run_all,
    run_case,
    track,
)


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load()


@pytest.fixture(scope="module")
def results(cfg) -> dict:
    return run_all(cfg)


def test_passive_agrees_with_python_control(cfg, results) -> None:
    ref, _ = passive_python_control(cfg, cfg.cases["passive"].c)
    m = results["passive"].metrics
    assert m["rms_body_m"] == pytest.approx(ref["rms_body_m"], rel=5e-3)
    assert m["rms_wheel_m"] == pytest.approx(ref["rms_wheel_m"], rel=5e-3)


def test_default_track_is_calibrated_to_the_papers_passive_rms(results) -> None:
    assert results["passive"].metrics["rms_body_m"] == pytest.approx(PASSIVE_TARGET_M, rel=0.05)


def test_calibration_scales_the_height_linearly(cfg) -> None:
    short = load(None, ["simulation.duration=1.0"])
    geo = track(short, 2.0, 0.4, 0.375, height=0.004)
    scaled, factor = calibrate_height(geo, target=1e-3)
    assert run_case(scaled, "passive").metrics["rms_body_m"] == pytest.approx(1e-3, rel=1e-6)
    assert scaled.road.bumps[0].height == pytest.approx(0.004 * factor)


def test_table2_ordering_and_the_papers_findings(results) -> None:
    """What the defaults give (see README): system 2 better than system 1 better than passive,
    the wheel moving more than passive, system 1 active only around the obstacles."""
    p, a1, a2 = (results[n].metrics for n in ("passive", "active1", "active2"))
    assert p["reduction_pct"] is None
    assert a2["rms_body_m"] < a1["rms_body_m"] < p["rms_body_m"]
    assert abs(a1["reduction_pct"] - 38.0) <= 5.0 and abs(a2["reduction_pct"] - 61.0) <= 5.0
    for a in (a1, a2):
        assert a["rms_wheel_m"] > p["rms_wheel_m"]
    per1 = a1["valve_active_per_obstacle_s"]
    assert len(per1) == 2 and all(0.1 < t < 0.5 for t in per1)
    assert all(t2 > 3 * t1 for t1, t2 in zip(per1, a2["valve_active_per_obstacle_s"], strict=True))


def test_active_per_obstacle_windows(cfg) -> None:
    t = np.linspace(0.0, 3.0, 3001)
    mode = ((t > 0.3) & (t < 0.5)) | ((t > 2.0) & (t < 2.1))
    per = active_per_obstacle(cfg, {"t": t, "mode": mode.astype(float)})
    assert per == pytest.approx([0.2, 0.1], abs=2e-3)


def test_simulate_json_keys(capsys) -> None:
    assert main(["simulate", "--json", "--set", "simulation.duration=1.0"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert list(doc) == ["passive", "active1", "active2"]
    for name, m in doc.items():
        for key in ("rms_body_m", "rms_wheel_m", "reduction_pct", "valve_active_s"):
            assert key in m
        assert (m["reduction_pct"] is None) == (name == "passive")
        assert m["rms_body_m"] > 0
    assert doc["passive"]["valve_active_s"] == 0.0 and doc["active2"]["valve_active_s"] > 0


def test_simulate_unknown_case_exits_2(capsys) -> None:
    assert main(["simulate", "--case", "nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_simulate_out_writes_csv_and_png(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["simulate", "--out", str(out), "--set", "simulation.duration=0.5"]) == 0
    for name in ("passive", "active1", "active2"):
        lines = (out / f"{name}.csv").read_text().splitlines()
        assert lines[0].split(",")[:3] == ["t", "ys", "yr"] and len(lines) > 100
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert "fig06_track.png" in pngs and len(pngs) >= 7
    assert all((out / p).stat().st_size > 1000 for p in pngs)
    assert json.loads((out / "metrics.json").read_text())["active1"]["rms_body_m"] > 0
    capsys.readouterr()
