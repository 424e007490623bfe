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
