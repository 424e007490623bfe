"""Sweeps: the cells a specification gives, purity, resume, failures, executors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from hil.cli import main
from hil.config import ConfigError, load
from hil.studies.cells import run_cell
from hil.studies.sweep import (
    BLAS_THREAD_VARIABLES,
    SEED_KEY,
    cells,
    one_blas_thread,
    parse_param,
    run_local,
    sweep,
)

SHORT = ["simulation.duration=0.3", "road.profile=iso8608", "road.iso8608.length=10.0"]


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load(None, SHORT)


def test_parse_param_values_and_ranges() -> None:
    p = parse_param("cases.active2.index=1e-4,1e-3")
    assert p.values == (1e-4, 1e-3) and not p.is_range
    r = parse_param("supervisor.rate_limit=1e4:6e4:log")
    assert r.is_range and r.log and (r.lo, r.hi) == (1e4, 6e4)
    for bad in ("nokey", "a=", "a=2:1", "a=0:1:log", "a=1:2:cubic"):
        with pytest.raises(ConfigError):
            parse_param(bad)


def test_grid_crosses_everything() -> None:
    params = [parse_param("a=1,2,3"), parse_param("b=0:1")]
    jobs = cells(params, ["x", "y"], "grid", levels=4, seeds=2)
    assert len(jobs) == 3 * 4 * 2 * 2
    assert {o["b"] for o, _ in jobs} == {0.0, 1 / 3, 2 / 3, 1.0}
    assert {o[SEED_KEY] for o, _ in jobs} == {0, 1}
    assert len({json.dumps(o, sort_keys=True) + c for o, c in jobs}) == len(jobs)


def test_latin_hypercube_fills_every_stratum_once() -> None:
    params = [parse_param("a=0:1"), parse_param("b=10:20")]
    jobs = cells(params, ["x"], "lhs", samples=8, sample_seed=3)
    a = np.array([o["a"] for o, _ in jobs])
    b = (np.array([o["b"] for o, _ in jobs]) - 10) / 10
    for u in (a, b):
        assert sorted(np.floor(u * 8).astype(int)) == list(range(8))
    again = cells(params, ["x"], "lhs", samples=8, sample_seed=3)
    assert again == jobs                       # seeded: the same points
    rnd = cells(params, ["x"], "random", samples=8, sample_seed=3)
    assert len(rnd) == 8 and rnd != jobs


def test_a_cell_is_a_pure_function(cfg) -> None:
    over = {"cases.active2.index": 1e-3, SEED_KEY: 4}
    a = run_cell(cfg, over, "active2")
    b = run_cell(cfg, over, "active2")
    assert a == b
    assert run_cell(cfg, {**over, SEED_KEY: 5}, "active2") != a
    assert cfg.cases["active2"].index == 1e-4        # the base is not mutated


def test_sweep_resumes_and_reports_failures(cfg, tmp_path) -> None:
    out = tmp_path / "s.csv"
    jobs = cells([parse_param("cases.active2.index=1e-3,-1.0")], ["active2"], seeds=2)
    calls = []

    def executor(c, js):
        calls.append(len(js))
        return run_local(c, js, 1)

    rows = sweep(cfg, jobs, out, ["cases.active2.index", SEED_KEY], executor)
    assert len(rows) == 4
    bad = [r for r in rows if r.get("error")]
    assert len(bad) == 2 and all("index" in r["error"] for r in bad)   # -1 is refused, not fatal
    with open(out, newline="") as fh:
        disk = list(csv.DictReader(fh))
    assert len(disk) == 4 and {"cases.active2.index", SEED_KEY, "wk_acc_rms_ms2"} <= set(disk[0])
    again = sweep(cfg, jobs, out, ["cases.active2.index", SEED_KEY], executor)
    assert calls == [4, 2]                      # only the failed cells run again
    good = [r for r in again if not r.get("error")]
    assert [float(r["wk_acc_rms_ms2"]) for r in good] == \
        [float(r["wk_acc_rms_ms2"]) for r in rows if not r.get("error")]


def test_local_pool_gives_the_same_numbers_as_one_process(cfg) -> None:
    jobs = cells([parse_param("supervisor.rate_limit=2e4,4e4")], ["active2", "skyhook"]
                 if "skyhook" in cfg.cases else ["active2", "active1"], seeds=1)
    one = dict(run_local(cfg, jobs, 1))
    two = dict(run_local(cfg, jobs, 2))
    assert one == two


def test_sweep_cli_json_and_bad_input(tmp_path, capsys) -> None:
    out = tmp_path / "c.csv"
    argv = ["sweep", "--json", "--param", "strategies.skyhook.c_sky=1000,3000", "--case",
            "skyhook", "--workers", "1", "--out", str(out)] + sum((["--set", s] for s in SHORT), [])
    assert main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["cells"] == 2 and doc["failed"] == 0
    assert main(["sweep", "--param", "nonsense", "--out", str(tmp_path / "x.csv")]) == 2
    assert main(["sweep", "--case", "nope", "--out", str(tmp_path / "y.csv")]) == 2
    assert main(["sweep", "--scheduler", "http://x", "--out", str(tmp_path / "z.csv")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_numbers(cfg) -> None:
    pytest.importorskip("dask.distributed", reason="dask[distributed] not installed")
    from hil.studies.sweep import run_dask
    jobs = cells([parse_param("cases.active2.index=1e-4,1e-2")], ["active2"], seeds=2)
    local = dict(run_local(cfg, jobs, 1))
    dask = dict(run_dask(cfg, jobs, "local", 2))
    assert dask == local


def test_workers_start_with_one_blas_thread_and_the_environment_is_restored(monkeypatch):
    import os

    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")            # the user's own choice is kept
    with one_blas_thread():
        assert os.environ["OPENBLAS_NUM_THREADS"] == "1" and os.environ["OMP_NUM_THREADS"] == "3"
    assert "OPENBLAS_NUM_THREADS" not in os.environ and os.environ["OMP_NUM_THREADS"] == "3"
    assert set(BLAS_THREAD_VARIABLES) >= {"OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"}
