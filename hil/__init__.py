"""Active-damper HIL bench: plant emulator, LQR/LQG supervisor and piezo-driver ECU over CAN.

Public API for testing an ECU (see docs/testing.md)::

    from hil import Bench, Step, Ramp, Sine, Table, Check, Verdict
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

__version__ = "0.1.0"

# name -> module: imported on first use, so `import hil` stays light and cycle-free.
_API = {
    "Bench": "hil.testing.bench", "BenchError": "hil.testing.bench", "Result": "hil.testing.bench",
    "scenario_bench": "hil.testing.bench",
    "Constant": "hil.bench.stimuli", "Step": "hil.bench.stimuli", "Ramp": "hil.bench.stimuli",
    "Sine": "hil.bench.stimuli", "Table": "hil.bench.stimuli", "Stimulus": "hil.bench.stimuli",
    "Fault": "hil.bench.faults", "FaultyBus": "hil.bench.faults", "make_fault": "hil.bench.faults",
    "Check": "hil.bench.verdicts", "Verdict": "hil.bench.verdicts",
    "load_scenario": "hil.bench.scenario",
}
__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        return getattr(import_module(_API[name]), name)
    raise AttributeError(f"module 'hil' has no attribute {name!r}")
