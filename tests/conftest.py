"""Fixtures shared by the model tests."""

from __future__ import annotations

import pytest

from firmware_sim.valve_loop import ValveParams
from hil.config import load


@pytest.fixture(scope="module")
def cfg():
    """The default configuration."""
    return load()


@pytest.fixture(scope="module")
def valve(cfg):
    """The valve of the default configuration."""
    return ValveParams.from_config(cfg.valve)
