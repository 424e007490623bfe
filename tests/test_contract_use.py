"""The contract is used by name: enums from the DBC's value tables, firmware on runtime + contract."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from hil.contract.enums import Scenario, case_of, label, scenario_of
from hil.nodes.plant import scenario_case

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [p for d in ("hil", "firmware_sim", "tests") for p in sorted((ROOT / d).rglob("*.py"))]
ENUM_SIGNALS = "|".join(("COMMAND", "SCENARIO", "CLOCK", "MODE", "STATE", "FAULT"))


def test_firmware_depends_only_on_the_runtime_and_the_contract():
    allowed = ("hil.runtime", "hil.contract", "firmware_sim")
    for path in sorted((ROOT / "firmware_sim").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for name in names:
                if name.split(".")[0] in ("hil", "firmware_sim"):
                    assert name.startswith(allowed), f"{path.name} imports {name}"


def test_no_enum_value_is_retyped():
    """No literal number given to or compared with an enum signal, in the code and the tests."""
    given = re.compile(rf'"({ENUM_SIGNALS})": *\d')
    compared = re.compile(rf'\[\s*"({ENUM_SIGNALS}|mode|state)"\s*\]\s*[=!]=\s*\d')
    for path in SOURCES:
        text = path.read_text(encoding="utf-8")
        for pattern in (given, compared):
            hit = pattern.search(text)
            assert hit is None, f"{path.relative_to(ROOT)}: {hit.group(0)}"


def test_scenario_by_label_and_unknown_is_an_error():
    from hil.config import load

    cfg = load()
    for case in cfg.cases:
        assert case_of(scenario_of(case)) == case == scenario_case(cfg.cases, scenario_of(case))
    unknown = max(Scenario) + 1
    with pytest.raises(ValueError, match="no label"):
        scenario_case(cfg.cases, unknown)
    with pytest.raises(ValueError, match="no BENCH_CONTROL.SCENARIO label"):
        scenario_of("bumpy")
    assert label(Scenario(0)) in cfg.cases


def test_node_refuses_an_unknown_scenario():
    from hil.config import load
    from hil.contract.enums import Clock, Command
    from hil.nodes.plant import PlantNode, PlantParts
    from hil.runtime.node import FAULT, READY

    plant = PlantNode(PlantParts.of(load()), 0.01)
    plant.state = READY
    plant.bench_control({"COMMAND": Command.START, "SCENARIO": max(Scenario) + 1, "CLOCK": Clock.LOCKSTEP})
    assert plant.state == FAULT and plant.finished()
