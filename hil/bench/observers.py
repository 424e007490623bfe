"""Observers over the frame stream (CANoe Chk-style): what went over the bus, judged per message.

:class:`FrameLog` is the tap: every frame with its bench time, decoded raw by the DBC and its E2E
checked — the wire's view, not a receiver's (a frame with a bad CRC is in the log, flagged).
:func:`observe` turns a log into :class:`Observations`:

* ``cycles``: per-message cycle statistics and violations (:mod:`hil.bench.cycle`: absolute
  periods and relative to GenMsgCycleTime);
* ``nodes``: per sender, dead (a heartbeat gap longer than ``dead_cycles`` cycles) and babbling
  (frames of ids outside the DBC, with their peak rate);
* ``e2e``: per message CRC errors and sequence errors (repeated counter, jumps), with the sender;
* ``out_of_range``: per ``MESSAGE.SIGNAL`` values beyond the DBC limits by more than half a step;
* ``latency``: ECU_STATUS k after PLANT_STATE k (seconds), and the PLANT_STATE ticks never
  answered;
* ``ecu``: the ECU's STATE/FAULT trace, SAFE entries (time, reason) and time in SAFE;
* ``reactions``: per injected fault, the time from its start to the ECU's first SAFE frame.

For ``hil run`` (the ECU's states from the recorded signals, the fault windows from every
transmitter): :func:`fault_reactions` (SAFE after a fault's start, SAFE left after its end) and
:func:`unexplained_safe` (SAFE entries no fault explains), which the run's verdict judges.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from hil.bench.cycle import SLOW, cycle_stats
from hil.bench.faults import FaultEvent
from hil.contract import e2e
from hil.contract.codec import Codec
from hil.contract.enums import EcuFault, EcuState, label_of

NS = 9   # times are rounded to the nanosecond: bench times are sums of float ticks


@dataclass
class Frame:
    t: float                  # bench time at which the frame was on the bus
    wall: float               # the sender's timestamp (wall clock of the node that sent it)
    name: str | None          # DBC message, None for an unknown id
    arbitration_id: int
    values: dict[str, float] | None   # None: undecodable (wrong length, unknown id)
    crc_ok: bool
    counter: int | None


class FrameLog:
    """Collects the frame stream; call it with each frame (a tap), read :attr:`frames`.

    A call only keeps the frame (it may run in a real-time bench's reader thread); the frames
    are decoded when :attr:`frames` is first read after it."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self._frames: list[Frame] = []
        #: the frames as they were on the bus (timestamp = bench time), for a bus log
        self.messages: list[can.Message] = []
        self._walls: list[float] = []

    def __call__(self, msg: can.Message, wall: float | None = None) -> None:
        self.messages.append(msg)
        self._walls.append(msg.timestamp if wall is None else wall)

    @property
    def frames(self) -> list[Frame]:
        """Every frame of the log, decoded and checked (E2E CRC, counter)."""
        for msg, wall in zip(self.messages[len(self._frames):], self._walls[len(self._frames):],
                             strict=True):
            self._frames.append(self._decode(msg, wall))
        return self._frames

    def _decode(self, msg: can.Message, wall: float) -> Frame:
        name = self.codec.name_of(msg)
        decoded = self.codec.decode(msg) if name is not None else None
        data_id = self.codec.data_id(name) if name is not None else None
        crc_ok = data_id is None or e2e.check(msg.data, data_id)
        counter = e2e.counter(msg.data) if data_id is not None and len(msg.data) >= 2 else None
        return Frame(msg.timestamp, wall, name, msg.arbitration_id,
                     decoded[1] if decoded is not None else None, crc_ok, counter)

    def signal(self, message: str, signal: str, valid_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``(t, values)`` of one DBC signal over the run; ``valid_only``: frames with a good CRC."""
        rows = [(f.t, f.values[signal]) for f in self.frames
                if f.name == message and f.values is not None and (f.crc_ok or not valid_only)]
        arr = np.array(rows, dtype=float).reshape(-1, 2)
        return arr[:, 0], arr[:, 1]


@dataclass
class Observations:
    cycles: dict[str, dict] = field(default_factory=dict)
    nodes: dict[str, dict] = field(default_factory=dict)
    e2e: dict[str, dict] = field(default_factory=dict)
    out_of_range: dict[str, int] = field(default_factory=dict)
    latency: dict[str, Any] = field(default_factory=dict)
    ecu: dict[str, Any] = field(default_factory=dict)
    reactions: list[dict] = field(default_factory=list)
    pace: dict[str, int] = field(default_factory=dict)   # real bus: expired waits, late ticks
    #: real time with the emulated ECU: the machine's watch during the run (its stalls, the
    #: answers they make late: :meth:`hil.testing.bench.Bench.run`)
    machine: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"cycles": self.cycles, "nodes": self.nodes, "e2e": self.e2e,
                "out_of_range": self.out_of_range, "latency": self.latency, "ecu": self.ecu,
                "reactions": self.reactions, "pace": self.pace, "machine": self.machine}


def observe(log: FrameLog, events: Iterable[FaultEvent] = (), dead_cycles: float = 3.0,
            end: float | None = None, timer_wall: bool = False,
            answer_ticks: float | None = None) -> Observations:
    """Everything the observers see in ``log``; ``events`` are the injected faults' edges.

    ``timer_wall``: the cycle times of the ECU's heartbeat (its own timer, not an answer) on
    the sender's wall clock — for a lockstep bench, whose bench time is not the ECU's time.
    ``answer_ticks`` (the tick [s]): the ECU's state history, and so its reactions to faults,
    on the ticks its answers answer — counted in cycles, as its requirements are, and not
    lengthened by each answer's latency on a real-time bus (judged apart, ``latency``). In
    lockstep an answer is at the time of its tick anyway."""
    codec, frames = log.codec, log.frames
    end = end if end is not None else (frames[-1].t if frames else 0.0)
    obs = Observations()
    by_name: dict[str, list[Frame]] = defaultdict(list)
    unknown: dict[int, list[float]] = defaultdict(list)
    for f in frames:
        if f.name is None:
            unknown[f.arbitration_id].append(f.t)
        else:
            by_name[f.name].append(f)
    for name, fs in sorted(by_name.items()):
        wall = timer_wall and name == "HEARTBEAT_ECU"
        obs.cycles[name] = cycle_stats(np.array([f.wall if wall else f.t for f in fs]),
                                       codec.cycle_time(name))
        obs.e2e[name] = _e2e(codec, name, fs)
    obs.nodes = _nodes(codec, by_name, unknown, dead_cycles, end)
    obs.out_of_range = _out_of_range(codec, by_name)
    obs.latency = _latency(by_name, codec.cycle_time("ECU_STATUS"))
    obs.ecu = ecu_history(by_name.get("ECU_STATUS", []), end, answer_ticks)
    obs.reactions = _reactions(list(events), obs.ecu["safe_entries"])
    return obs


def _sender(codec: Codec, name: str) -> str:
    senders = codec.message(name).senders
    return senders[0] if senders else "?"


def _e2e(codec: Codec, name: str, fs: list[Frame]) -> dict:
    crc = sum(1 for f in fs if not f.crc_ok)
    repeated = jumps = lost = 0
    prev = None
    for f in fs:
        if not f.crc_ok or f.counter is None:
            continue
        if prev is not None:
            step = e2e.counter_delta(prev, f.counter)
            if step == 0:
                repeated += 1
            elif step > 1:
                jumps += 1
                lost += step - 1
        prev = f.counter
    malformed = sum(1 for f in fs if f.values is None)
    return {"sender": _sender(codec, name), "frames": len(fs), "crc_errors": crc,
            "repeated": repeated, "jumps": jumps, "lost": lost, "malformed": malformed,
            "sequence_errors": repeated + jumps}


def _nodes(codec: Codec, by_name: dict[str, list[Frame]], unknown: dict[int, list[float]],
           dead_cycles: float, end: float) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for m in codec.db.messages:
        if not m.name.startswith("HEARTBEAT_"):
            continue
        node = m.name.removeprefix("HEARTBEAT_")
        ts = np.array([f.t for f in by_name.get(m.name, [])])
        cycle = codec.cycle_time(m.name) or 0.1
        gaps = np.diff(np.concatenate([ts, [end]])) if ts.size else np.array([end])
        out[node] = {"heartbeats": int(ts.size), "max_gap_s": float(gaps.max()) if gaps.size else 0.0,
                     "dead": bool(ts.size == 0 or gaps.max() > dead_cycles * cycle),
                     "states": _runs([f.values["STATE"] for f in by_name.get(m.name, [])
                                      if f.values is not None])}
    babble = {}
    for ident, ts in unknown.items():
        t = np.array(ts)
        window = 0.01
        peak = max(int(np.count_nonzero((t >= x) & (t < x + window))) for x in t) / window
        babble[f"0x{ident:03X}"] = {"frames": int(t.size), "peak_rate_per_s": float(peak)}
    out["unknown_ids"] = {"babbling": bool(babble), "ids": babble}
    return out


def _runs(values: Iterable[float]) -> list[int]:
    """Consecutive distinct values: the STATE sequence."""
    seq: list[int] = []
    for v in values:
        if not seq or seq[-1] != int(v):
            seq.append(int(v))
    return seq


def _out_of_range(codec: Codec, by_name: dict[str, list[Frame]]) -> dict[str, int]:
    counts: Counter[str] = Counter()
    for name, fs in by_name.items():
        for sig in codec.message(name).signals:
            if sig.minimum is None or sig.maximum is None:
                continue
            tol = abs(sig.scale) / 2
            for f in fs:
                if f.values is not None and f.crc_ok:
                    v = f.values[sig.name]
                    if v < sig.minimum - tol or v > sig.maximum + tol:
                        counts[f"{name}.{sig.name}"] += 1
    return dict(counts)


def _latency(by_name: dict[str, list[Frame]], cycle: float | None) -> dict[str, Any]:
    """ECU_STATUS k after PLANT_STATE k. ``cycle_violations``: the answers' period against the
    period of the PLANT_STATE frames they answer (an answer keeps its question's cycle), off by
    more than the cycle rule's tolerance (:data:`~hil.bench.cycle.SLOW` - 1 of ``cycle``) —
    the ECU's own share of its cycle, whatever the plant's jitter (real time)."""
    sent = {int(f.values["TICK"]): f.t for f in by_name.get("PLANT_STATE", [])
            if f.values is not None and f.crc_ok}
    answered: dict[int, float] = {}
    extra = 0
    for f in by_name.get("ECU_STATUS", []):
        if f.values is None or not f.crc_ok:
            continue
        k = int(f.values["TICK"])
        if k in answered:
            extra += 1
        elif k in sent:
            answered[k] = round(f.t - sent[k], NS)
    lat = np.array(list(answered.values()))
    return {"answered": len(answered), "plant_ticks": len(sent),
            "unanswered": len(set(sent) - set(answered)), "extra": extra,
            "cycle_violations": answer_cycle_violations(answered, cycle),
            "max_s": float(lat.max()) if lat.size else None,
            "p99_s": float(np.percentile(lat, 99)) if lat.size else None,
            "answers_s": {int(k): float(v) for k, v in answered.items()}}


def answer_cycle_violations(latency: dict[int, float], cycle: float | None) -> int:
    """Answers of consecutive ticks whose latencies (tick -> seconds) differ by more than the
    cycle rule's tolerance: their period is off against that of the frames they answer."""
    ticks = sorted(latency)
    tolerance = (SLOW - 1.0) * cycle if cycle else math.inf
    return sum(1 for a, b in zip(ticks, ticks[1:], strict=False)
               if b == a + 1 and abs(latency[b] - latency[a]) > tolerance)


def ecu_history(status: list[Frame], end: float, tick: float | None = None) -> dict[str, Any]:
    """STATE/FAULT of the ECU over time from its ECU_STATUS frames: see :func:`state_history`.
    With ``tick``, each frame is at the tick it answers (TICK x ``tick``), not when it came."""
    rows = [(f.t if tick is None else int(f.values["TICK"]) * tick, int(f.values["STATE"]),
             int(f.values["FAULT"])) for f in status if f.values is not None and f.crc_ok]
    t, state, fault = (list(c) for c in zip(*rows, strict=True)) if rows else ([], [], [])
    return state_history(t, state, fault, end)


def state_history(t: list[float], state: list[int], fault: list[int], end: float) -> dict[str, Any]:
    """The ECU's SAFE entries (time, reason, when it left), time in SAFE and STATE sequence.

    SAFE counts from the ECU's first ACTIVE frame on: an ECU found in SAFE at the start (on a
    bus, still safe from the pause between two runs) has not entered it during this run."""
    entries, in_safe = [], 0.0
    safe_since = None
    was_active = False
    for i, s in enumerate(state):
        was_active = was_active or s == EcuState.ACTIVE
        if not was_active:
            continue
        if s == EcuState.SAFE and safe_since is None:
            safe_since = t[i]
            entries.append({"t": t[i], "fault": label_of(EcuFault, fault[i])})
        elif s != EcuState.SAFE and safe_since is not None:
            in_safe += t[i] - safe_since
            entries[-1]["left_t"] = t[i]
            safe_since = None
    if safe_since is not None:
        in_safe += end - safe_since
    return {"t": list(t), "state": list(state), "fault": list(fault), "safe_entries": entries,
            "time_in_safe_s": in_safe, "state_sequence": [label_of(EcuState, s) for s in _runs(state)]}


def _reactions(events: list[FaultEvent], entries: list[dict]) -> list[dict]:
    out = []
    for ev in events:
        if ev.edge != "start":
            continue
        first = next((e for e in entries if e["t"] >= ev.t), None)
        out.append({"fault": ev.label, "start_s": ev.t,
                    "safe_after_s": None if first is None else round(first["t"] - ev.t, NS),
                    "reason": None if first is None else first["fault"]})
    return out


def _in_window(t: float, w: dict) -> bool:
    return w["start_s"] is not None and w["start_s"] <= t <= w["end_s"] + w["reaction_limit_s"]


def fault_reactions(windows: list[dict], safe_entries: list[dict]) -> list[dict]:
    """Per fault window of a run (:func:`hil.bench.faults.fault_windows`): how the ECU reacted —
    ``safe_after_ms`` from the fault's start to its first SAFE entry within the window (and the
    reaction limit after it), ``left_safe_after_ms`` from the fault's end to leaving SAFE again."""
    out = []
    for w in windows:
        first = next((e for e in safe_entries if _in_window(e["t"], w)), None)
        left = None
        if first is not None and w["ended"] and first.get("left_t") is not None:
            left = round((first["left_t"] - w["end_s"]) * 1e3, 6)
        out.append({"fault": w["label"], "start_s": w["start_s"], "end_s": w["end_s"],
                    "ended": w["ended"], "expects_safe": w["expects_safe"],
                    "limit_ms": round(w["reaction_limit_s"] * 1e3, 6),
                    "safe_after_ms": None if first is None else round((first["t"] - w["start_s"]) * 1e3, 6),
                    "reason": None if first is None else first["fault"],
                    "left_safe_after_ms": left})
    return out


def unexplained_safe(safe_entries: list[dict], windows: list[dict]) -> int:
    """SAFE entries outside every fault's window (its start to its end plus the reaction limit)."""
    return sum(1 for e in safe_entries if not any(_in_window(e["t"], w) for w in windows))
