"""The ECU's answers in a frame log, and two logs' answers compared: the verdict of `hil replay`.

:func:`answers` reads, in bus order, every ECU_STATUS (the tick it echoes, rebased, its values,
whether its CRC holds under the DBC's DataID and its counter advanced by one, and its lag: how
many PLANT_STATEs came between the one it answers and it) and every HEARTBEAT_ECU (its interval
on the log's own timestamps). The same reading serves the recorded log and the replayed one.

:func:`compare` puts the replayed answers against the recorded ones, tick by tick:

* ``ECU_STATUS.TICK``: as many answers to each tick; an answer no more than
  ``replay.answer_lag_ticks`` PLANT_STATEs later than the recorded one (earlier is not a
  divergence: a recording from a loaded machine has late answers the replay need not repeat);
* ``ECU_STATUS.E2E_CRC`` / ``E2E_COUNTER``: the first answer's CRC and counter as good as the
  recorded one's;
* ``ECU_STATUS.STATE`` / ``FAULT``: equal (labels from the DBC); ``GAP``, ``F_VALVE``,
  ``F_PZT``: within ``replay.gap_tolerance``, ``f_valve_tolerance``, ``f_pzt_tolerance``;
* ``HEARTBEAT_ECU``: every replayed interval within ``replay.heartbeat_period_pct`` of the
  recorded median interval (when the recording has two heartbeats or more).

A tick answered in one log and not in the other diverges on ``ECU_STATUS.TICK``. The first
divergence is the one of the earliest tick, in the order of the list above within one tick.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from hil.bench.observers import Frame
from hil.config_types import ReplayConfig
from hil.contract import e2e
from hil.contract.enums import EcuFault, EcuState, NodeState, label_of

#: The signals compared, in the order a tick's divergences are named.
ORDER = ("ECU_STATUS.TICK", "ECU_STATUS.E2E_CRC", "ECU_STATUS.E2E_COUNTER", "ECU_STATUS.STATE",
         "ECU_STATUS.FAULT", "ECU_STATUS.GAP", "ECU_STATUS.F_VALVE", "ECU_STATUS.F_PZT",
         "HEARTBEAT_ECU")
ENUMS = {"STATE": EcuState, "FAULT": EcuFault}
UNITS = {"GAP": "m", "F_VALVE": "N", "F_PZT": "N"}


@dataclass
class Answer:
    """One ECU_STATUS as a log carried it."""

    tick: int                 # the TICK it echoes, rebased
    values: dict[str, float]
    crc_ok: bool
    counter_ok: bool          # advanced by one from the previous ECU_STATUS (the first: True)
    lag: int                  # PLANT_STATEs after the one it answers, before it
    t: float                  # the log's time of it


@dataclass
class Answers:
    """The ECU's frames of one log: ECU_STATUS by tick, HEARTBEAT_ECU (tick at it, interval [s])."""

    by_tick: dict[int, list[Answer]] = field(default_factory=dict)
    heartbeats: list[tuple[int, float]] = field(default_factory=list)

    def series(self, signal: str) -> tuple[np.ndarray, np.ndarray]:
        """``(ticks, values)`` of the first answer to each tick."""
        ticks = sorted(self.by_tick)
        return (np.array(ticks, dtype=float),
                np.array([self.by_tick[k][0].values[signal] for k in ticks], dtype=float))

    @property
    def count(self) -> int:
        return sum(len(v) for v in self.by_tick.values())


def answers(frames: Iterable[Frame], offset: int = 0, clock: str = "wall") -> Answers:
    """The ECU's answers among ``frames`` (in bus order, each checked by the DBC: ``crc_ok``,
    ``counter``), their TICKs less ``offset``. ``clock``: the time the heartbeats' intervals are
    taken on — ``wall``, the time each frame was sent with (the ECU's own clock: a recorded log,
    a bus), or ``bench``, the log's (in process, the virtual clock the ECU runs on). Only the
    intervals between two RUNNING heartbeats count (not the last one, at the stop)."""
    out = Answers()
    plant_tick: int | None = None
    counters: dict[str, int] = {}
    last_hb: float | None = None
    running = int(NodeState.RUNNING)
    for f in frames:
        if f.values is None:
            continue
        if f.name == "PLANT_STATE":
            plant_tick = int(f.values["TICK"]) - offset
        elif f.name == "ECU_STATUS":
            k = int(f.values["TICK"]) - offset
            ok = f.counter is None or "ECU_STATUS" not in counters or e2e.counter_delta(
                counters["ECU_STATUS"], f.counter) == 1
            if f.counter is not None:
                counters["ECU_STATUS"] = f.counter
            lag = 0 if plant_tick is None else max(0, plant_tick - k)
            out.by_tick.setdefault(k, []).append(Answer(k, dict(f.values), f.crc_ok, ok, lag, f.t))
        elif f.name == "HEARTBEAT_ECU":
            at = f.wall if clock == "wall" else f.t
            if int(f.values["STATE"]) != running:
                last_hb = None
                continue
            if last_hb is not None:
                out.heartbeats.append((plant_tick if plant_tick is not None else -1, at - last_hb))
            last_hb = at
    return out


@dataclass
class Divergence:
    tick: int
    signal: str
    recorded: Any
    replayed: Any
    text: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Comparison:
    """Recorded against replayed: the divergences (first one first) and what was compared."""

    divergences: list[Divergence]
    ticks: int                  # ticks compared
    recorded_answers: int
    replayed_answers: int
    heartbeat_period_s: float | None     # the recorded median interval (None: not compared)

    @property
    def passed(self) -> bool:
        return not self.divergences

    @property
    def first(self) -> Divergence | None:
        return self.divergences[0] if self.divergences else None

    def by_signal(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for d in self.divergences:
            counts[d.signal] = counts.get(d.signal, 0) + 1
        return counts

    def as_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "divergences": len(self.divergences),
                "first": None if self.first is None else self.first.as_dict(),
                "by_signal": self.by_signal(), "ticks_compared": self.ticks,
                "recorded_answers": self.recorded_answers, "replayed_answers": self.replayed_answers,
                "heartbeat_period_s": self.heartbeat_period_s,
                "list": [d.as_dict() for d in self.divergences[:MAX_LISTED]]}


#: Divergences listed in the JSON and the report (all are counted).
MAX_LISTED = 200


def _show(signal: str, value: Any) -> str:
    if signal in ENUMS:
        return label_of(ENUMS[signal], int(value))
    if signal == "GAP":
        return f"{value * 1e6:.4g} µm"
    return f"{value:.4g} {UNITS.get(signal, '')}".rstrip()


def compare(recorded: Answers, replayed: Answers, tol: ReplayConfig,
            upto: int | None = None) -> Comparison:
    """The divergences of ``replayed`` from ``recorded`` (see the module doc), over the ticks up
    to ``upto`` (all: None)."""
    found: list[Divergence] = []
    limits = {"GAP": tol.gap_tolerance, "F_VALVE": tol.f_valve_tolerance, "F_PZT": tol.f_pzt_tolerance}
    ticks = sorted(k for k in set(recorded.by_tick) | set(replayed.by_tick) if upto is None or k <= upto)
    for k in ticks:
        rec, rep = recorded.by_tick.get(k, []), replayed.by_tick.get(k, [])
        if len(rec) != len(rep):
            found.append(Divergence(k, "ECU_STATUS.TICK", len(rec), len(rep),
                                    f"tick {k}: {len(rep)} answers, recorded {len(rec)}"))
        if not rec or not rep:
            continue
        a, b = rec[0], rep[0]
        if b.lag > a.lag + tol.answer_lag_ticks:
            found.append(Divergence(k, "ECU_STATUS.TICK", a.lag, b.lag,
                                    f"tick {k}: answered {b.lag} PLANT_STATEs late, recorded {a.lag}"))
        if a.crc_ok and not b.crc_ok:
            found.append(Divergence(k, "ECU_STATUS.E2E_CRC", True, False,
                                    f"tick {k}: the answer's CRC fails under the DBC's DataID "
                                    "(recorded: it holds)"))
        if a.counter_ok and not b.counter_ok:
            found.append(Divergence(k, "ECU_STATUS.E2E_COUNTER", True, False,
                                    f"tick {k}: the answer's counter did not advance by one "
                                    "(recorded: it did)"))
        for sig in ("STATE", "FAULT"):
            if int(a.values[sig]) != int(b.values[sig]):
                found.append(Divergence(k, f"ECU_STATUS.{sig}", a.values[sig], b.values[sig],
                                        f"tick {k}: {sig} {_show(sig, b.values[sig])}, recorded "
                                        f"{_show(sig, a.values[sig])}"))
        for sig, limit in limits.items():
            x, y = a.values[sig], b.values[sig]
            if not abs(y - x) <= limit:       # (NaN diverges)
                found.append(Divergence(k, f"ECU_STATUS.{sig}", x, y,
                                        f"tick {k}: {sig} {_show(sig, y)}, recorded {_show(sig, x)} "
                                        f"(tolerance {_show(sig, limit)})"))
    period = None
    if len(recorded.heartbeats) >= 1:
        period = float(np.median([dt for _, dt in recorded.heartbeats]))
        for k, dt in replayed.heartbeats:
            if upto is not None and k > upto:
                continue
            if abs(dt / period - 1.0) * 100.0 > tol.heartbeat_period_pct:
                found.append(Divergence(k, "HEARTBEAT_ECU", period, dt,
                                        f"tick {k}: HEARTBEAT_ECU {dt * 1e3:.4g} ms after the "
                                        f"previous one, recorded period {period * 1e3:.4g} ms"))
    found.sort(key=lambda d: (d.tick, ORDER.index(d.signal) if d.signal in ORDER else len(ORDER)))
    def count(a: Answers) -> int:
        return sum(len(a.by_tick.get(k, ())) for k in ticks)

    return Comparison(found, len(ticks), count(recorded), count(replayed),
                      period if period is not None and math.isfinite(period) else None)


__all__ = ["Answer", "Answers", "Comparison", "Divergence", "answers", "compare"]
