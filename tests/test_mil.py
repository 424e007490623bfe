"""The single-process bench (the bench's nodes and scheduler in virtual time): deterministic,
and the DBC's resolution does not matter."""

from __future__ import annotations

import pytest

from hil.config import load
from hil.studies.mil import run_bench_sim


@pytest.mark.parametrize("case", ["passive", "active1", "active2"])
def test_dbc_quantization_changes_body_rms_by_less_than_half_a_percent(case):
    quantized = run_bench_sim(load(), case, 1.5).metrics()["rms_body_m"]
    exact = run_bench_sim(load(sets=["bench.quantize=false"]), case, 1.5).metrics()["rms_body_m"]
    assert quantized > 0 and exact > 0
    assert quantized != exact            # the exact path really bypasses the DBC's resolution
    assert abs(quantized / exact - 1.0) < 0.005


def test_single_process_bench_is_deterministic_and_complete():
    a = run_bench_sim(load(), "active2", 1.0)
    b = run_bench_sim(load(), "active2", 1.0)
    ma, mb = a.metrics(), b.metrics()
    assert ma["rms_body_m"] == mb["rms_body_m"]
    assert ma["ticks_recorded"] == 1000
    assert ma["commands_missing"] == 0 and ma["status_missing"] == 0


def test_pipeline_delay_is_part_of_the_model():
    one = run_bench_sim(load(), "active2", 1.0).metrics()["rms_body_m"]
    two = run_bench_sim(load(sets=["bench.answer_ticks=2"]), "active2", 1.0).metrics()["rms_body_m"]
    assert one != two
    assert two == pytest.approx(one, rel=0.2)


def test_simulate_bench_prints_table2_of_the_bench(capsys):
    from hil.cli import main

    assert main(["simulate", "--bench", "--json", "--set", "simulation.duration=1.5"]) == 0
    import json

    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"passive", "active1", "active2"}
    assert doc["passive"]["reduction_pct"] is None
    assert doc["active2"]["ticks_recorded"] == 1500
    assert doc["active1"]["reduction_pct"] > 0 and doc["active2"]["reduction_pct"] > 0
