"""Fixtures shared by the model tests, and the suite's BLAS threads."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings
from threadpoolctl import threadpool_limits

from firmware_sim.valve_loop import ValveParams
from hil.config import load

pytest_plugins = ["socketcan_lane"]    # tests marked socketcan: here, or in a guest that has it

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


@pytest.fixture
def vcan() -> str:
    """The SocketCAN interface of the tests marked ``socketcan`` (``vcan0``, CAN FD MTU): a test
    that gets it runs where SocketCAN is (tests/socketcan_lane.py), and fails where it is not."""
    from hil.transport.connect import socketcan_available

    if not socketcan_available():
        pytest.fail("no SocketCAN in this kernel (CONFIG_CAN unset): run it in the lane's guest")
    if not os.path.exists("/sys/class/net/vcan0"):
        pytest.fail("SocketCAN, but no vcan0: ip link add dev vcan0 type vcan && "
                    "ip link set vcan0 mtu 72 up")
    return "vcan0"


# Hypothesis profiles of the fuzz tests (tests/test_fuzz.py): `hil-ci` bounded to a few seconds and
# the same examples every run; `hil-long` for a long search (`pytest tests/test_fuzz.py
# --hypothesis-profile=hil-long`). No example database: CI starts from a fresh clone anyway.
settings.register_profile("hil-ci", max_examples=25, deadline=None, derandomize=True, database=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("hil-long", max_examples=2000, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.load_profile("hil-ci")
