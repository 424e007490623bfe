"""Seeded ECU defects reach the emulated ECU through `hil run --ecu-defect` and `hil ecu --defect`."""

from __future__ import annotations

import json

import pytest
from bench_helpers import hil_json

from firmware_sim.defects import BABBLE_FRAMES
from hil.cli import main


@pytest.mark.slow
def test_hil_run_passes_a_defect_to_the_ecu(tmp_path):
    code, m, err = hil_json("run", "--clock", "lockstep", "--duration", "0.2", "--no-figures",
                            "--no-compare", "--no-mf4", "--ecu-defect", "babble", "--out", str(tmp_path))
    assert code == 0, err[-2000:]
    assert json.loads((tmp_path / "ecu.json").read_text())["defects"] == ["babble"]
    assert m["node_options"] == ["--ecu-defect", "babble"]
    assert m["frames_logged"] >= BABBLE_FRAMES * m["ticks"]


@pytest.mark.parametrize("argv", [["ecu", "--defect", "nope", "--bus", "vcan0"],
                                  ["run", "--ecu-defect", "nope"],
                                  ["run", "--ecu", "external", "--ecu-defect", "babble", "--bus", "vcan0"]])
def test_unknown_defect_or_defect_on_an_external_ecu_is_a_usage_error(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(argv))
    assert exc.value.code == 2
    assert capsys.readouterr().err.strip()


def test_wrong_data_id_changes_only_the_ecu_status_data_id():
    import argparse

    from hil.commands.nodes import build_codec

    clean = build_codec(argparse.Namespace(node="ecu", defect=[], ecu_defect=[]))
    bad = build_codec(argparse.Namespace(node="ecu", defect=["wrong_data_id"], ecu_defect=[]))
    assert bad.data_id("ECU_STATUS") != clean.data_id("ECU_STATUS")
    assert all(bad.data_id(n) == clean.data_id(n) for n in clean.names if n != "ECU_STATUS")
