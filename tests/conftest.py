"""Fixtures shared by the model tests, and the suite's BLAS threads."""

from __future__ import annotations

import os

import pytest
from threadpoolctl import threadpool_limits

from firmware_sim.valve_loop import ValveParams
from hil.config import load

# One BLAS thread in this process and in every process the suite starts (they inherit the
# variable; this process loaded numpy with the plugin, before this file: threadpoolctl). OpenBLAS's
# threads wait for each other spinning, so on two cores shared with the bench or a CPU-bound
# neighbour they multiply a solve's time (`hil fit` at load 5: 12.5 s with two threads, 3.3 s with
# one). No test asserts anything of BLAS threading; a value set by the caller is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
threadpool_limits(int(os.environ["OPENBLAS_NUM_THREADS"]), user_api="blas")


@pytest.fixture(scope="module")
def cfg():
    """The default configuration."""
    return load()


@pytest.fixture(scope="module")
def valve(cfg):
    """The valve of the default configuration."""
    return ValveParams.from_config(cfg.valve)
