"""The bench runner's public names (the parts live in :mod:`hil.bench.session` and beside it)."""

from hil.bench.metrics import BenchMetrics
from hil.bench.session import BenchRun, Interrupted, RunError, RunOptions

__all__ = ["BenchMetrics", "BenchRun", "Interrupted", "RunError", "RunOptions"]
