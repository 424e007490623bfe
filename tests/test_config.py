"""Configuration: defaults, --config files, --set overrides and the errors that stop a command."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
import typing

import pytest
import yaml

from hil.cli import main
from hil.config import ConfigError, defaults, dump, load, override
from hil.config_types import CaseConfig, Cases, Config, SimulationConfig, as_dict


def _hil(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil", *argv], capture_output=True, text=True,
                          timeout=120)


def test_defaults_are_the_papers_table1() -> None:
    cfg = load()
    v = cfg.vehicle
    assert (v.ms, v.mr, v.ks, v.kp, v.cp) == (300.0, 25.0, 18000.0, 160000.0, 40.0)
    assert (cfg.damper.c_min, cfg.damper.c_max) == (450.0, 2000.0)
    assert cfg.lqr.r == pytest.approx(1e-2)
    assert cfg.supervisor.rate_limit == 30400.0
    assert cfg.simulation.dt == pytest.approx(6.57e-5)
    assert [c.index for c in cfg.cases.values()] == [None, 1e-2, 1e-4]


def _leaf_keys(node, prefix: str = "", open_map: bool = False) -> set[str]:
    """Dotted leaf keys of YAML data; list items and the entries of ``cases`` as ``*``."""
    if isinstance(node, dict):
        out: set[str] = set()
        for key, value in node.items():
            name = "*" if open_map else key
            out |= _leaf_keys(value, f"{prefix}{name}.", key == "cases" and not prefix)
        return out
    if isinstance(node, list) and node and isinstance(node[0], dict):
        return set().union(*(_leaf_keys(item, f"{prefix}*.") for item in node))
    return {prefix.rstrip(".")}


def _field_paths(tp: typing.Any, prefix: str = "") -> set[str]:
    """Every dotted leaf key a record type holds (``cases.*.mode``, ``road.bumps.*.height``)."""
    if dataclasses.is_dataclass(tp):
        hints = typing.get_type_hints(tp)
        out: set[str] = set()
        for f in dataclasses.fields(tp):
            out |= _field_paths(hints[f.name], f"{prefix}{f.name}.")
        return out
    if tp is Cases:
        return _field_paths(CaseConfig, f"{prefix}*.")
    args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple and dataclasses.is_dataclass(args[0]):
        return _field_paths(args[0], f"{prefix}*.")
    return {prefix.rstrip(".")}


def test_every_default_key_has_a_typed_field_and_every_field_a_key() -> None:
    yaml_keys, typed = _leaf_keys(defaults()), _field_paths(Config)
    assert yaml_keys - typed == set(), "keys of defaults.yaml without a field in hil.config_types"
    assert typed - yaml_keys == set(), "fields of hil.config_types without a key in defaults.yaml"
    assert "cases.*.index" in typed and "road.bumps.*.height" in typed    # the walk reaches leaves


def test_the_typed_configuration_is_frozen_and_built_once() -> None:
    cfg = load()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.damper.c_min = 1.0                                  # type: ignore[misc]
    with pytest.raises(TypeError):
        cfg.cases["passive"] = CaseConfig("hard")               # type: ignore[index]
    assert isinstance(cfg.lqr.q_text, tuple) and isinstance(cfg.road.bumps, tuple)
    assert isinstance(cfg.damper.fuzzy_mfs, int) and isinstance(cfg.bench.quantize, bool)
    assert as_dict(cfg) == defaults()                           # nothing lost or added
    assert hash(cfg) == hash(load())                            # usable as a cache key


def test_override_builds_a_new_configuration() -> None:
    base = load()
    out = override(base, {"simulation.duration": 1.0, "cases.sky.mode": "skyhook"})
    assert out.simulation == SimulationConfig(base.simulation.dt, 1.0)
    assert out.cases["sky"] == CaseConfig("skyhook") and "sky" not in base.cases
    assert base == load()


def test_dump_round_trips(tmp_path) -> None:
    cfg = load()
    f = tmp_path / "full.yaml"
    f.write_text(dump(cfg))
    assert load(f) == cfg


@pytest.mark.parametrize("sets, key", [
    (["vehicle.mass=3"], "vehicle.mass"),                # unknown key
    (["vehicle.ms=heavy"], "vehicle.ms"),                # wrong type
    (["vehicle.ms=-300"], "vehicle.ms"),                 # impossible value
    (["damper.c_min=2500"], "damper.c_min"),             # C_min > C_max
    (["lqr.q_set=best"], "lqr.q_set"),                   # not one of the choices
    (["lqr.q_text=[1, 2]"], "lqr.q_text"),               # wrong length
    (["road.bumps.5.height=0.02"], "road.bumps"),        # no such item
])
def test_errors_name_the_key(sets: list[str], key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load(None, sets)


@pytest.mark.parametrize("item", ["supervisor.rate_on=sometimes", "supervisor.gate=maybe",
                                  "cases.x.mode=fuzzy", "strategies.hybrid.blend=1.5"])
def test_unknown_supervisor_readings_and_strategies_are_refused(item: str) -> None:
    with pytest.raises(ConfigError, match=item.split("=")[0]):
        load(None, [item])


def test_a_new_case_may_name_any_strategy_and_the_paper_law_needs_an_index() -> None:
    cfg = load(None, ["cases.sky.mode=skyhook", "cases.sys3.mode=active", "cases.sys3.index=1e-3"])
    assert cfg.cases["sky"] == CaseConfig("skyhook")
    assert cfg.cases["sys3"].index == 1e-3
    with pytest.raises(ConfigError, match="cases.bad.index"):
        load(None, ["cases.bad.mode=active"])


def test_file_errors_give_the_line(tmp_path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("vehicle:\n  ms: 300.0\n  wheel_mass: 25.0\n")
    with pytest.raises(ConfigError, match=r"vehicle\.wheel_mass.*:3\)"):
        load(f)
    f.write_text("damper:\n  c_min: 2500.0\n")
    with pytest.raises(ConfigError, match=r"damper\.c_min.*:2\)"):
        load(f)
    f.write_text("vehicle:\n\n  ms: -1.0\n")
    with pytest.raises(ConfigError, match=r"vehicle\.ms.*:3\)"):
        load(f)


def test_file_errors_give_the_file_name(tmp_path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("vehicle:\n  ms: 300.0\n  wheel_mass: 25.0\n")
    with pytest.raises(ConfigError, match=r"vehicle\.wheel_mass.*bad\.yaml:3"):
        load(f)


def test_set_list_item_keeps_the_other_keys() -> None:
    base = load()
    cfg = load(None, ["road.bumps.0.height=0.02"])
    b0, d0 = cfg.road.bumps[0], base.road.bumps[0]
    assert b0.height == 0.02
    assert b0.length == d0.length and b0.position == d0.position
    assert cfg.road.bumps[1] == base.road.bumps[1]


def test_partial_file_overrides_only_its_keys(tmp_path) -> None:
    f = tmp_path / "part.yaml"
    f.write_text("simulation:\n  duration: 1.5\n")
    cfg = load(f, ["simulation.dt=1e-4"])
    assert as_dict(cfg.simulation) == {**defaults()["simulation"], "duration": 1.5, "dt": 1e-4}


def test_hil_config_exit_codes(tmp_path, capsys) -> None:
    assert main(["config", "--set", "damper.c_min=2500"]) == 2
    assert "damper.c_min" in capsys.readouterr().err
    assert main(["config", "--set", "vehicle.ms=-1"]) == 2
    assert "vehicle.ms" in capsys.readouterr().err
    f = tmp_path / "bad.yaml"
    f.write_text("road:\n  speed_kmh: 80.0\n  colour: red\n")
    assert main(["config", "--config", str(f)]) == 2
    err = capsys.readouterr().err
    assert "road.colour" in err and ":3)" in err
    assert main(["config", "--json", "--set", "road.bumps.1.length=2.5"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["road"]["bumps"][1]["length"] == 2.5


def test_hil_config_prints_loadable_yaml() -> None:
    r = _hil("config", "--set", "simulation.duration=2.0")
    assert r.returncode == 0, r.stderr
    assert yaml.safe_load(r.stdout)["simulation"]["duration"] == 2.0
    r = _hil("config", "--set", "vehicle.kp=soft")
    assert r.returncode == 2 and "vehicle.kp" in r.stderr


LAUGHS = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{n}: &{n} [{', '.join([f'*{p}'] * 9)}]\n" for p, n in zip("abcdef", "bcdefg", strict=True))


@pytest.mark.parametrize("content, says", [
    ("vehicle: &v {ms: *v}\n", "recursive alias"),
    ("vehicle: !!python/object/apply:os.system [echo hi]\n", "not valid YAML"),
    (b"vehicle:\n  ms: \xff\n", "not UTF-8"),
    ("vehicle: {ms: .inf}\n", "finite number"),
    ("cases: {mine: {mode: active}}\n", "cases.mine.index: required"),
    (LAUGHS, "aliases are expanded"),
])
def test_hostile_configuration_is_one_line_exit_2_at_once(tmp_path, capsys, content, says) -> None:
    f = tmp_path / "c.yaml"
    f.write_bytes(content if isinstance(content, bytes) else content.encode())
    # CPU time of this process: a hang (aliases expanded, a recursion) is work; a loaded machine
    # stretches the wall clock but not the work.
    start = time.process_time()
    code = main(["config", "--config", str(f)])
    took = time.process_time() - start
    err = capsys.readouterr().err.strip()
    assert code == 2 and took < 1.0
    assert says in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_a_huge_file_is_refused_unread(tmp_path, capsys) -> None:
    f = tmp_path / "big.yaml"
    with open(f, "wb") as fh:
        fh.truncate(50_000_000)
    start = time.process_time()
    assert main(["config", "--config", str(f)]) == 2
    assert time.process_time() - start < 1.0
    assert "at most" in capsys.readouterr().err


def test_a_new_active_case_is_accepted(tmp_path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("cases: {mine: {mode: active, index: 1.0e-3}}\n")
    assert load(f).cases["mine"] == CaseConfig("active", index=1e-3)


@pytest.mark.parametrize("item, says", [
    ("simulation.dt=1e-12", "simulation.dt (1e-12 s) gives 1e+09 sub-steps per bench.tick"),
    ("simulation.dt=9.9e-7", "1 to 1000 are allowed"),
    ("simulation.dt=2e-3", "gives 0.5 sub-steps per bench.tick"),
    ("valve.dt=1e-12", "valve.dt (1e-12 s)"),
])
def test_a_step_with_too_many_or_too_few_sub_steps_is_bad_input(tmp_path, capsys, item, says):
    """Refused with the configuration, exit 2, before a bus opens or a node starts: the run
    folder is never made (a node would allocate its sub-steps' arrays and fail in the plant)."""
    out = tmp_path / "run"
    t0 = time.monotonic()
    assert main(["run", "--set", item, "--out", str(out), "--duration", "0.1"]) == 2
    assert time.monotonic() - t0 < 5.0
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1 and not out.exists()


def test_the_sub_step_bounds_are_inclusive():
    assert load(None, ["simulation.dt=1e-6", "valve.dt=1e-3"]).simulation.dt == 1e-6


def test_scenario_and_fault_files_are_read_by_the_configuration_s_reader(tmp_path) -> None:
    """One reader, one rule: an exponent without a sign is a float (``1e-3`` was a string to
    the scenario reader, and refused), aliases are guarded, errors give file:line."""
    from hil.bench.scenario import load_scenario, load_timeline
    from hil.contract.codec import Codec, load_database

    f = tmp_path / "s.yaml"
    f.write_text("duration: 1e-3\nfaults:\n  - {kind: stop, message: GAP_CMD, start: 5e-4, duration: 1e-4}\n")
    sc = load_scenario(f)
    assert sc.duration == 1e-3 and sc.faults[0].start == 5e-4
    f.write_text("duration: &d [*d]\n")
    with pytest.raises(ConfigError, match="recursive alias"):
        load_scenario(f)
    f.write_text(LAUGHS)
    with pytest.raises(ConfigError, match="aliases are expanded"):
        load_scenario(f)
    f.write_text("faults:\n  - {kind: stop, message: GAP_CMD, start: 0.1}\n"
                 "  - {kind: stop, message: ECU_STATUS, start: 0.2}\n")
    with pytest.raises(ConfigError, match=rf"faults\.1: .*\({f}:3\)"):
        load_timeline(f, Codec(load_database()))
