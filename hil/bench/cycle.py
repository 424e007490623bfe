"""Per-message cycle statistics against the DBC's ``GenMsgCycleTime``, CANoe-style.

For every cyclic message the periods are the differences of consecutive send timestamps of that
message, in log order (``msg.timestamp``: the sender's clock at send on the embedded bus, the
kernel's receive time on SocketCAN). Against the cycle time T of the DBC:

* ``period_ms``: p50 / p99 / min / max of the periods;
* ``jitter_ms``: the period's deviation from T: std of the periods, p99 and max of |period − T|;
* ``rate_error_pct``: mean period over the whole log against T (a drifting sender shows here even
  when every single period is within tolerance);
* ``violations`` (the rule of CANoe's cycle-time check, with its usual defaults): a period longer
  than ``SLOW`` × T is ``slow`` (the frame came late or was missing), one shorter than ``FAST`` × T
  is ``fast`` (a burst, e.g. ticks caught up after a stall); ``total`` = slow + fast, and
  ``pct`` = total per period.

Non-cyclic messages (no cycle time in the DBC) get ``n`` only.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import can
import numpy as np

from hil.contract.codec import Codec

SLOW = 1.5   # period > SLOW * cycle time: a "slow" violation
FAST = 0.5   # period < FAST * cycle time: a "fast" violation
RULE = f"violation: period > {SLOW:g} x or < {FAST:g} x the DBC cycle time (GenMsgCycleTime)"


def cycle_stats(times: np.ndarray, cycle: float | None, slow: float = SLOW, fast: float = FAST) -> dict:
    """Statistics of one message's send ``times`` [s] against its ``cycle`` time [s]."""
    t = np.asarray(times, dtype=float)
    doc: dict = {"n": int(t.size), "cycle_ms": cycle * 1e3 if cycle else None}
    if not cycle or t.size < 2:
        return doc
    periods = np.diff(t)
    dev = np.abs(periods - cycle)
    n_slow = int(np.count_nonzero(periods > slow * cycle))
    n_fast = int(np.count_nonzero(periods < fast * cycle))
    p50, p99 = np.percentile(periods, [50, 99])
    doc.update(
        period_ms={"p50": float(p50 * 1e3), "p99": float(p99 * 1e3),
                   "min": float(periods.min() * 1e3), "max": float(periods.max() * 1e3)},
        jitter_ms={"std": float(periods.std() * 1e3), "p99": float(np.percentile(dev, 99) * 1e3),
                   "max": float(dev.max() * 1e3)},
        rate_error_pct=float(100.0 * ((t[-1] - t[0]) / periods.size / cycle - 1.0)),
        violations={"slow": n_slow, "fast": n_fast, "total": n_slow + n_fast,
                    "pct": float(100.0 * (n_slow + n_fast) / periods.size)})
    return doc


def timestamps_by_message(frames: Iterable[can.Message], codec: Codec) -> dict[str, np.ndarray]:
    """Send timestamps of every DBC message in ``frames``, in their order."""
    by_name: dict[str, list[float]] = defaultdict(list)
    for msg in frames:
        if msg.is_error_frame:
            continue
        name = codec.name_of(msg)
        if name is not None:
            by_name[name].append(msg.timestamp)
    return {name: np.array(ts) for name, ts in by_name.items()}


def cycle_times(frames: Iterable[can.Message], codec: Codec) -> dict[str, dict]:
    """``message name -> cycle_stats`` for every DBC message seen in ``frames``."""
    return {name: cycle_stats(ts, codec.cycle_time(name))
            for name, ts in sorted(timestamps_by_message(frames, codec).items())}


def cycle_times_from_log(path: str | Path, codec: Codec) -> dict[str, dict]:
    """:func:`cycle_times` of a bus log (``.asc``, ``.blf``, ... — anything ``can.LogReader`` reads)."""
    return cycle_times(can.LogReader(str(path)), codec)


class CycleMeter:
    """:func:`cycle_stats` of one message, taken frame by frame in constant memory.

    Periods go into a histogram of ``BINS`` bins per cycle time, up to ``SPAN`` cycle times (the
    last bin holds every longer one; min and max are exact): percentiles are exact to 1/BINS of
    the cycle (1 µs at 1 ms), whatever the length of the run.
    """

    BINS, SPAN = 1000, 4

    def __init__(self, cycle: float | None) -> None:
        self.cycle = cycle
        self.n = 0
        self.first = self.last = 0.0
        self.hist = [0] * (self.BINS * self.SPAN + 1)   # a list: one frame's count is a C add
        self.sum = self.sumsq = 0.0
        self.lo, self.hi = math.inf, 0.0
        self.slow = self.fast = 0
        self.dev_max = 0.0

    def add(self, t: float) -> None:
        self.n += 1
        if self.n == 1:
            self.first = self.last = t
            return
        period, self.last = t - self.last, t
        if not self.cycle:
            return
        # clipped: a period out of order (another clock) lands in the first bin, not elsewhere
        self.hist[min(max(int(period / self.cycle * self.BINS), 0), len(self.hist) - 1)] += 1
        self.sum += period
        self.sumsq += period * period
        self.lo, self.hi = min(self.lo, period), max(self.hi, period)
        self.slow += period > SLOW * self.cycle
        self.fast += period < FAST * self.cycle
        self.dev_max = max(self.dev_max, abs(period - self.cycle))

    def _quantile(self, values: np.ndarray, counts: np.ndarray, q: float) -> float:
        order = np.argsort(values, kind="stable")
        cum = np.cumsum(counts[order])
        return float(values[order][np.searchsorted(cum, q * cum[-1])])

    def stats(self) -> dict:
        doc: dict = {"n": self.n, "cycle_ms": self.cycle * 1e3 if self.cycle else None}
        m = self.n - 1
        if not self.cycle or m < 1:
            return doc
        hist = np.array(self.hist, dtype=np.int64)
        centres = (np.arange(hist.size) + 0.5) * self.cycle / self.BINS
        centres[-1] = self.hi   # the overflow bin: longer than SPAN cycles
        mean = self.sum / m
        total = self.slow + self.fast
        dev = np.abs(centres - self.cycle)
        doc.update(
            period_ms={"p50": self._quantile(centres, hist, 0.5) * 1e3,
                       "p99": self._quantile(centres, hist, 0.99) * 1e3,
                       "min": self.lo * 1e3, "max": self.hi * 1e3},
            jitter_ms={"std": math.sqrt(max(self.sumsq / m - mean * mean, 0.0)) * 1e3,
                       "p99": self._quantile(dev, hist, 0.99) * 1e3,
                       "max": self.dev_max * 1e3},
            rate_error_pct=100.0 * ((self.last - self.first) / m / self.cycle - 1.0),
            violations={"slow": int(self.slow), "fast": int(self.fast), "total": int(total),
                        "pct": 100.0 * total / m})
        return doc


class CycleTimes:
    """:class:`CycleMeter` of every DBC message, fed with each frame's (name, time)."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.meters: dict[str, CycleMeter] = {}

    def add(self, name: str, t: float) -> None:
        meter = self.meters.get(name)
        if meter is None:
            meter = self.meters[name] = CycleMeter(self.codec.cycle_time(name))
        meter.add(t)

    def stats(self) -> dict[str, dict]:
        return {name: self.meters[name].stats() for name in sorted(self.meters)}
