"""Sweeps over any configuration keys, run on a local process pool or a Dask cluster.

A sweep is a list of cells; a cell is (overrides, case), and its result is
:func:`hil.studies.cells.run_cell` of the base configuration: a pure function, so a cell gives
the same numbers wherever it runs, and a results file can be resumed (cells already in it are
skipped) or split across machines.

Parameters: ``KEY=v1,v2,...`` takes the listed values (crossed with the other parameters, a
grid); ``KEY=lo:hi`` (or ``lo:hi:log``) is a range, sampled by the method: ``grid`` (``levels``
evenly spaced values), ``random`` (``samples`` uniform draws) or ``lhs`` (a Latin hypercube of
``samples`` points); ranges of one sweep are sampled together, then crossed with the listed
values, the seeds and the cases.
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import json
import os
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import Config, ConfigError, parse_value
from hil.studies.cells import run_cell, warm_up
from hil.studies.metrics import RideMetrics

SEED_KEY = "road.iso8608.seed"
METHODS = ("grid", "random", "lhs")


@dataclass(frozen=True)
class Param:
    """One swept key: listed values, or a range [lo, hi] (log-spaced when ``log``)."""

    key: str
    values: tuple[Any, ...] = ()
    lo: float = 0.0
    hi: float = 0.0
    log: bool = False

    @property
    def is_range(self) -> bool:
        return not self.values

    def scale(self, u: np.ndarray) -> list[float]:
        """Points in [0, 1] mapped onto the range."""
        if self.log:
            return [float(v) for v in np.exp(np.log(self.lo) + u * (np.log(self.hi) - np.log(self.lo)))]
        return [float(v) for v in self.lo + u * (self.hi - self.lo)]


def parse_param(text: str) -> Param:
    """``KEY=v1,v2,...`` or ``KEY=lo:hi[:log]``; raises ConfigError."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip() or not raw.strip():
        raise ConfigError(f"--param {text!r}: expected KEY=v1,v2,... or KEY=lo:hi[:log]")
    key = key.strip()
    if ":" in raw and "," not in raw:
        parts = raw.split(":")
        try:
            lo, hi = float(parts[0]), float(parts[1])
        except (ValueError, IndexError):
            raise ConfigError(f"--param {text!r}: a range is lo:hi[:log] with numbers") from None
        log = parts[2:] == ["log"]
        if len(parts) > 3 or (len(parts) == 3 and not log) or not lo < hi or (log and lo <= 0):
            raise ConfigError(f"--param {text!r}: a range is lo:hi[:log] with lo < hi "
                              f"(and lo > 0 for log)")
        return Param(key, lo=lo, hi=hi, log=log)
    values = tuple(parse_value(v) for v in raw.split(","))
    return Param(key, values=values)


def _unit_points(method: str, n_dims: int, samples: int, levels: int, seed: int) -> np.ndarray:
    """Points in the unit cube, shape (n, n_dims)."""
    if n_dims == 0:
        return np.zeros((1, 0))
    if method == "grid":
        axis = np.linspace(0.0, 1.0, levels) if levels > 1 else np.array([0.5])
        return np.array(list(itertools.product(axis, repeat=n_dims)))
    rng = np.random.default_rng(seed)
    if method == "random":
        return rng.uniform(size=(samples, n_dims))
    # Latin hypercube: one point in each of ``samples`` strata per dimension, strata shuffled
    u = (np.arange(samples)[:, None] + rng.uniform(size=(samples, n_dims))) / samples
    for j in range(n_dims):
        u[:, j] = rng.permutation(u[:, j])
    return u


def cells(params: list[Param], cases: list[str], method: str = "grid", samples: int = 10,
          levels: int = 3, seeds: int = 0, sample_seed: int = 0) -> list[tuple[dict, str]]:
    """Every (overrides, case) of the sweep, in a deterministic order."""
    if method not in METHODS:
        raise ConfigError(f"method {method!r} is not one of {', '.join(METHODS)}")
    ranges = [p for p in params if p.is_range]
    listed = [p for p in params if not p.is_range]
    if seeds > 0:
        listed.append(Param(SEED_KEY, values=tuple(range(seeds))))
    u = _unit_points(method, len(ranges), samples, levels, sample_seed)
    sampled = [dict(zip([p.key for p in ranges], [p.scale(u[:, j])[i] for j, p in
                                                    enumerate(ranges)], strict=True))
               for i in range(u.shape[0])]
    out = []
    for point in sampled:
        for combo in itertools.product(*[p.values for p in listed]):
            over = {**point, **dict(zip([p.key for p in listed], combo, strict=True))}
            out.extend((over, case) for case in cases)
    return out


def cell_key(overrides: dict, case: str) -> str:
    """The identity of a cell in a results file (overrides by key, then the case)."""
    return json.dumps({"case": case, **{k: overrides[k] for k in sorted(overrides)}},
                      sort_keys=True, default=float)


def safe_cell(cfg: Config, overrides: dict, case: str) -> dict:
    """:func:`run_cell` with a failure returned as ``{"error": ...}`` instead of raised."""
    try:
        return run_cell(cfg, overrides, case)
    except Exception as exc:     # a cell's failure is data of the sweep, not the end of it
        last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        where = f" ({Path(last.filename).name}:{last.lineno})" if last else ""
        return {"error": f"{type(exc).__name__}: {exc}{where}"}


_WORKER_CFG: dict[str, Any] = {}


def _init_worker(cfg: Config) -> None:
    _WORKER_CFG["cfg"] = cfg
    warm_up(cfg)


def _pool_cell(job: tuple[dict, str]) -> dict:
    return safe_cell(_WORKER_CFG["cfg"], *job)


#: Thread counts of the BLAS / OpenMP libraries numpy and scipy may load.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Worker processes started meanwhile use one BLAS thread each (unless the user set one).

    A cell's LQR / Kalman / PID designs call BLAS, whose idle threads spin: with a thread pool
    per worker, two workers on two cores ran slower than one (measured: 36 s against 19 s for
    500 cells; 14 s with one BLAS thread per worker). The variables are read when a worker's
    numpy loads, so they are set around the pool's start and restored after."""
    saved = {k: os.environ.get(k) for k in BLAS_THREAD_VARIABLES}
    for k in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_local(cfg: Config, jobs: list[tuple[dict, str]], workers: int) -> Iterator[tuple[int, dict]]:
    """(job index, result) as cells finish, on ``workers`` processes (1: in this process)."""
    if workers <= 1:
        warm_up(cfg)
        for i, job in enumerate(jobs):
            yield i, safe_cell(cfg, *job)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    ctx = mp.get_context("spawn")      # no fork of a process that may hold threads
    with one_blas_thread(), ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                                                initargs=(cfg,)) as pool:
        futures = {pool.submit(_pool_cell, job): i for i, job in enumerate(jobs)}
        for f in as_completed(futures):
            yield futures[f], f.result()


def run_dask(cfg: Config, jobs: list[tuple[dict, str]], scheduler: str,
             workers: int) -> Iterator[tuple[int, dict]]:
    """(job index, result) as cells finish on a Dask cluster: ``tcp://HOST:PORT`` of a running
    scheduler, or ``local`` for a LocalCluster of ``workers`` processes on 127.0.0.1."""
    from dask.distributed import Client, LocalCluster, as_completed
    cluster = None
    if scheduler == "local":
        with one_blas_thread():
            cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout=10)
    try:
        client.run(warm_up, cfg)            # numba caches loaded once per worker
        cfg_f = client.scatter(cfg, broadcast=True)
        futures = [client.submit(safe_cell, cfg_f, over, case, key=f"cell-{i}-{cell_key(over, case)}",
                                 pure=False)
                   for i, (over, case) in enumerate(jobs)]
        index = {f.key: i for i, f in enumerate(futures)}
        for f in as_completed(futures):
            yield index[f.key], f.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


class ResultsFile:
    """The CSV of a sweep: one row per cell, the overrides and the case as columns, then the
    metrics (or the error). Rows are appended as cells finish, so an interrupted sweep keeps
    what it did; the rows without an error are the cells done."""

    def __init__(self, path: Path, keys: list[str]) -> None:
        self.path = path
        self.columns = ["cell", "case", *keys, *RideMetrics.__dataclass_fields__, "error"]
        self.done: dict[str, dict] = {}
        if path.exists() and path.stat().st_size > 0:
            with open(path, newline="") as fh:
                reader = csv.DictReader(fh)
                if reader.fieldnames != self.columns:
                    raise ConfigError(f"{path}: its columns are not this sweep's "
                                      f"({', '.join(reader.fieldnames or [])}); use another file")
                for row in reader:
                    if not row["error"]:
                        self.done[row["cell"]] = row
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "w", newline="") as fh:
                csv.writer(fh).writerow(self.columns)

    def append(self, row: dict) -> None:
        with open(self.path, "a", newline="") as fh:
            csv.DictWriter(fh, fieldnames=self.columns, extrasaction="ignore").writerow(
                {c: row.get(c, "") for c in self.columns})


def sweep(cfg: Config, jobs: list[tuple[dict, str]], out: Path, keys: list[str],
          executor: Callable[[Config, list[tuple[dict, str]]], Iterator[tuple[int, dict]]],
          progress: Callable[[int, int, int], None] | None = None) -> list[dict]:
    """Run the cells not yet in ``out`` with ``executor``, appending each row to ``out``.

    Returns every cell's row in the order of ``jobs``, whatever order the cells finished in.
    """
    results = ResultsFile(out, keys)
    rows: list[dict | None] = [None] * len(jobs)
    todo = []
    for i, (over, case) in enumerate(jobs):
        key = cell_key(over, case)
        if key in results.done:
            rows[i] = results.done[key]
        else:
            todo.append(i)
    failed = 0
    if progress is not None:
        progress(len(jobs) - len(todo), len(jobs), failed)
    for j, res in executor(cfg, [jobs[i] for i in todo]):
        i = todo[j]
        over, case = jobs[i]
        failed += "error" in res
        rows[i] = {"cell": cell_key(over, case), "case": case, **over, **res}
        results.append(rows[i])
        if progress is not None:
            progress(sum(r is not None for r in rows), len(jobs), failed)
    return [r for r in rows if r is not None]
