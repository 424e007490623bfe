"""Timing statistics cheap enough to leave on: samples go into arrays reserved at start.

A tick is *late* when it starts more than half a period after its absolute deadline (the rule of
:class:`hil.runtime.node.Runtime`); lateness is reported in µs, clipped at 0 (a tick never starts early).
A *catch-up* tick starts a whole period or more after its deadline: the next one was due already,
so the scheduler ran it back-to-back.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

LATE_FRACTION = 0.5  # a tick starting more than this many periods after its deadline is late
CATCH_UP = 4.0      # a stall's catch-up lasts at most this many times the stall
STALL = 5e-3         # a tick starting this much later than the previous one's lateness: a stall


class StallAccounting(NamedTuple):
    """The late ticks of a run split into the catch-up after the machine's stalls and the rest."""

    stalls: int               # ticks whose lateness jumped by more than STALL
    stall_ms_total: float     # the jumps, summed [ms]
    stall_ms_max: float       # the largest jump [ms]
    late_after_stall: int     # late ticks while catching up after a stall
    late_other: int           # late ticks outside every recovery: the node's own slowness


def stall_accounting(lateness: np.ndarray, period: float, stall: float = STALL) -> StallAccounting:
    """Which late ticks are the catch-up after a stall of the machine, which are not.

    A stall is a tick whose lateness exceeds the previous tick's by more than ``stall`` (the
    process did not run for that long: a VM pause, CPU contention). Its recovery is that tick and
    the following ones until the lag it added is gone (the back-to-back catch-up), at most
    ``CATCH_UP`` times the stall in ticks. ``late_other``
    are the late ticks outside every recovery: a node too slow for its period shows there.
    """
    late = lateness > LATE_FRACTION * period
    # The first tick has no predecessor: a lag it starts with is not a stall of the run.
    jumps = np.diff(lateness, prepend=lateness[:1]) if lateness.size else lateness
    starts = np.flatnonzero(jumps > stall)
    in_recovery = np.zeros(lateness.size, dtype=bool)
    for i in starts:
        # Until the lag the stall added is gone (back within half a period of the lateness before
        # it), at most CATCH_UP x the stall in ticks: a node that never catches up is slow.
        before = lateness[i - 1] if i > 0 else 0.0
        cap = int(np.ceil(CATCH_UP * jumps[i] / period))
        window = lateness[i: i + cap]
        back = np.flatnonzero((window - before <= LATE_FRACTION * period) | ~late[i: i + cap])
        in_recovery[i: i + (back[0] if back.size else window.size)] = True
    after = int(np.count_nonzero(late & in_recovery))
    return StallAccounting(int(starts.size), float(jumps[starts].sum() * 1e3),
                           float(jumps[starts].max() * 1e3) if starts.size else 0.0,
                           after, int(np.count_nonzero(late)) - after)


def percentiles(samples: np.ndarray, scale: float = 1e6) -> dict[str, float | int]:
    """p50 / p99 / max (and count) of ``samples`` times ``scale`` (µs from seconds by default)."""
    if samples.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(samples, [50, 99])
    return {"n": int(samples.size), "p50": float(p50 * scale), "p99": float(p99 * scale),
            "max": float(samples.max() * scale)}


class Series:
    """A float64 sample buffer reserved up front.

    ``capacity`` samples are allocated and written once here, so their pages are resident from
    the start: a long run filling them does not grow its process's memory (an array from
    ``np.zeros`` or ``np.empty`` is only paged in as it is written). Past the capacity it doubles
    (appends stay O(1) amortized): size it to the run.
    """

    def __init__(self, capacity: int = 4096) -> None:
        self._data = np.full(max(int(capacity), 1), np.nan)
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
    """Tick lateness against the absolute deadline and processing time per tick, for up to
    ``capacity`` ticks without allocating (:class:`Series`)."""

    def __init__(self, period: float, capacity: int = 4096) -> None:
        self.period = period
        self.lateness = Series(capacity)
        self.processing = Series(capacity)

    def record_tick(self, lateness: float, processing: float) -> None:
        self.lateness.add(lateness)
        self.processing.add(processing)

    def summary(self) -> TimingSummary:
        late = self.lateness.values
        n_late = int(np.count_nonzero(late > LATE_FRACTION * self.period))
        return TimingSummary(
            ticks=int(late.size), late_ticks=n_late,
            catch_up_ticks=int(np.count_nonzero(late >= self.period)),
            late_fraction=n_late / late.size if late.size else None,
            stall_accounting=stall_accounting(late, self.period),
            lateness_us=percentiles(np.maximum(late, 0.0)),
            processing_us=percentiles(self.processing.values))


@dataclass(frozen=True)
class TimingSummary:
    """A node's ticks of a run: how many were late, caught up, after a stall; the percentiles
    (:func:`percentiles`, µs) of their lateness and of their processing time."""

    ticks: int
    late_ticks: int
    catch_up_ticks: int
    late_fraction: float | None
    stall_accounting: StallAccounting
    lateness_us: dict[str, Any]
    processing_us: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        """The JSON document of a node report's ``timing`` (the stall accounting inlined)."""
        return {"ticks": self.ticks, "late_ticks": self.late_ticks,
                "catch_up_ticks": self.catch_up_ticks, "late_fraction": self.late_fraction,
                **self.stall_accounting._asdict(), "lateness_us": self.lateness_us,
                "processing_us": self.processing_us}


def bare_tick_loop(ticks: int, period: float) -> TimingStats:
    """The machine's own periodic loop, as a reference for the bench: ``ticks`` absolute deadlines
    ``period`` apart, each busy-waited for, nothing done; its lateness under the runtime's rule.

    Late ticks here are what the machine gave (preemption, VM pauses, the catch-up after them);
    timing tests bound the bench relative to this, measured in the same run.
    """
    stats = TimingStats(period, ticks)
    deadline = time.perf_counter() + period
    for _ in range(ticks):
        now = time.perf_counter()
        while now < deadline:
            now = time.perf_counter()
        stats.record_tick(now - deadline, 0.0)
        deadline += period
    return stats


class GcWatch:
    """Counts and times the collections of the cyclic garbage collector while installed
    (``gc.callbacks``): what the GC handling of a node (freeze, disable) actually bought."""

    def __init__(self) -> None:
        self.pauses = Series(256)
        self.by_generation = [0, 0, 0]
        self._start = 0.0

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._start = time.perf_counter()
        else:
            self.pauses.add(time.perf_counter() - self._start)
            self.by_generation[info["generation"]] += 1

    def install(self) -> GcWatch:
        gc.callbacks.append(self._callback)
        return self

    def remove(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def summary(self) -> dict:
        return {"collections": int(self.pauses.values.size), "by_generation": list(self.by_generation),
                "pause_us": percentiles(self.pauses.values)}
