"""Timing statistics cheap enough to leave on: samples go into preallocated arrays."""

from __future__ import annotations

import numpy as np


def percentiles(samples: np.ndarray, scale: float = 1e6) -> dict[str, float | int]:
    """p50 / p99 / max (and count) of ``samples`` times ``scale`` (µs from seconds by default)."""
    if samples.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(samples, [50, 99])
    return {"n": int(samples.size), "p50": float(p50 * scale), "p99": float(p99 * scale),
            "max": float(samples.max() * scale)}


class Series:
    """A growable float64 sample buffer (doubling, so appends stay O(1) amortized)."""

    def __init__(self, capacity: int = 4096) -> None:
        self._data = np.empty(capacity)
        self._n = 0

    def add(self, value: float) -> None:
        if self._n == self._data.size:
            self._data = np.concatenate([self._data, np.empty(self._data.size)])
        self._data[self._n] = value
        self._n += 1

    @property
    def values(self) -> np.ndarray:
        return self._data[: self._n]


class TimingStats:
    """Tick lateness against the absolute deadline and processing time per tick."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.lateness = Series()
        self.processing = Series()

    def record_tick(self, lateness: float, processing: float) -> None:
        self.lateness.add(lateness)
        self.processing.add(processing)

    def summary(self) -> dict:
        late = self.lateness.values
        return {"ticks": int(late.size),
                "late_ticks": int(np.count_nonzero(late > 0.5 * self.period)),
                "lateness_us": percentiles(np.maximum(late, 0.0)),
                "processing_us": percentiles(self.processing.values)}
