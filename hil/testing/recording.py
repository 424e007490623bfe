"""A recorded bus log as `hil replay` reads it: the bench side's frames in steps, the ECU's answers.

The source is a ``hil run`` folder (its bus log: ``bus.blf``, ``bus.asc`` or ``bus.mf4``) or a
log from elsewhere in any format python-can reads by its suffix (``can.LogReader``: ASC, BLF,
MF4, candump ``-L`` ``.log``, TRC): one reader per format, python-can's.

What is replayed is decided by the DBC: the messages the ECU receives and does not send
(BENCH_CONTROL, PLANT_STATE, GAP_CMD), each where the log has it — a receiver forgets its
counters at each BENCH_CONTROL start (ECU-E06), so a start is part of what an E2E fault did —
with BENCH_CONTROL.CLOCK lockstep (the replay's clock: the ECU's plant watchdog stays off). The
ECU's own messages (ECU_STATUS, HEARTBEAT_ECU) are the recorded answers; every other DBC message
is counted and left out, as are ids the DBC does not know, error and remote frames.

Steps: each PLANT_STATE opens a step; the replayed frames after it, up to the next one, belong
to it and are sent right after it, in the recorded order (frames before the first PLANT_STATE go
before it). A step's place in time is its PLANT_STATE's TICK less the first one's (the TICK is
rebased to start at 0, so a log of another time base — epoch timestamps, a lockstep run's wall
clock — replays the same), so missing ticks (a gap) leave the replaying bench silent as long.
A TICK going back (a second run in the same log), or jumping ahead by more than
:data:`MAX_GAP_TICKS`, ends what is replayed.

E2E (``e2e="keep"``, the default): each frame is re-protected — its counter rebased so each
message's first one is 0, the CRC computed afresh under the DBC's DataID — and keeps what the
recorded frame was to a receiver: a CRC that failed fails again by the same bits (the recorded
CRC's difference from the right one), a counter that repeated or jumped repeats or jumps alike,
a frame of the wrong length goes as it was. ``e2e="fresh"``: every frame valid, counters 0, 1, 2,
... (a log whose CRCs were made under another DataID).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from hil.bench.observers import FrameLog
from hil.contract import e2e
from hil.contract.codec import Codec
from hil.contract.enums import Clock, Command, Scenario

#: The bus log of a ``hil run`` folder, by preference.
RUN_LOGS = ("bus.blf", "bus.asc", "bus.mf4")
#: The suffixes ``can.LogReader`` reads (the compressed ``.gz`` of each too).
LOG_SUFFIXES = (".asc", ".blf", ".mf4", ".log", ".trc")
E2E_MODES = ("keep", "fresh")
ECU = "ECU"
RUNNER_MESSAGE = "BENCH_CONTROL"
#: A TICK further ahead than this ends what is replayed, as one going back does (an hour at 1 ms:
#: not a gap, another run or a corrupted frame).
MAX_GAP_TICKS = 3_600_000
#: Signals a replay sets whatever the log says: BENCH_CONTROL.CLOCK, the replay's (lockstep).
REPLAY_SETS = {(RUNNER_MESSAGE, "CLOCK"): int(Clock.LOCKSTEP)}


class RecordingError(ValueError):
    """A source that cannot be replayed (not found, not a log, nothing to replay); says why."""


def log_path(source: str | Path) -> Path:
    """The bus log of ``source``: a run folder's (:data:`RUN_LOGS`) or the file itself."""
    path = Path(source)
    if path.is_dir():
        for name in RUN_LOGS:
            if (path / name).is_file():
                return path / name
        raise RecordingError(f"{path}: a folder without a bus log ({', '.join(RUN_LOGS)})")
    if not path.is_file():
        raise RecordingError(f"{path}: no such file or folder")
    suffix = "".join(path.suffixes[-2:]) if path.suffix == ".gz" else path.suffix
    if suffix.removesuffix(".gz").lower() not in LOG_SUFFIXES:
        raise RecordingError(f"{path}: not a bus log python-can reads (suffix {', '.join(LOG_SUFFIXES)})")
    return path


def replayed_messages(codec: Codec) -> tuple[str, ...]:
    """The DBC messages a replay sends: received by the ECU, not sent by it."""
    return tuple(m.name for m in codec.db.messages if ECU in m.receivers and ECU not in m.senders)


def answer_messages(codec: Codec) -> tuple[str, ...]:
    """The DBC messages the ECU sends: its answers."""
    return tuple(m.name for m in codec.db.messages if ECU in m.senders)


@dataclass
class Notes:
    """What the log held besides what was replayed, for the report."""

    frames: int = 0                         #: frames read
    replayed: Counter[str] = field(default_factory=Counter)      #: frames sent, by message
    answers: Counter[str] = field(default_factory=Counter)       #: recorded ECU frames
    left_out: Counter[str] = field(default_factory=Counter)      #: other DBC messages
    unknown_ids: Counter[int] = field(default_factory=Counter)   #: ids the DBC lacks
    error_or_remote: int = 0
    bad_crc: Counter[str] = field(default_factory=Counter)       #: replayed with their CRC failing
    counter_steps: Counter[str] = field(default_factory=Counter)  #: counters not advanced by one
    wrong_length: Counter[str] = field(default_factory=Counter)  #: sent as they were
    set_signals: Counter[str] = field(default_factory=Counter)   #: MESSAGE.SIGNAL replaced (REPLAY_SETS)
    gaps: list[tuple[int, int]] = field(default_factory=list)    #: (last tick before, ticks missing)
    tick_offset: int = 0                    #: the first PLANT_STATE's TICK (rebased to 0)
    ticks_back: tuple[int, int, int] | None = None   #: (frame, from TICK, to TICK) where it ended
    span_s: tuple[float, float] = (0.0, 0.0)         #: first and last timestamp, as recorded
    unanswered_end: bool = False            #: the log ends before the answer to its last tick

    def as_dict(self) -> dict[str, Any]:
        return {"frames": self.frames, "replayed": dict(self.replayed), "answers": dict(self.answers),
                "left_out": dict(self.left_out),
                "unknown_ids": {f"{k:#x}": v for k, v in sorted(self.unknown_ids.items())},
                "error_or_remote": self.error_or_remote, "bad_crc": dict(self.bad_crc),
                "counter_steps": dict(self.counter_steps), "wrong_length": dict(self.wrong_length),
                "set_signals": dict(self.set_signals),
                "gaps": [{"after_tick": a, "missing_ticks": n} for a, n in self.gaps],
                "tick_offset": self.tick_offset,
                "ticks_back": None if self.ticks_back is None else dict(zip(
                    ("frame", "from_tick", "to_tick"), self.ticks_back, strict=True)),
                "span_s": list(self.span_s), "unanswered_end": self.unanswered_end}

    def lines(self) -> list[str]:
        """The notes worth a reader's attention, one sentence each."""
        out = []
        if self.unknown_ids:
            ids = ", ".join(f"{k:#x}" for k in sorted(self.unknown_ids)[:8])
            more = "" if len(self.unknown_ids) <= 8 else f" and {len(self.unknown_ids) - 8} more"
            out.append(f"{sum(self.unknown_ids.values())} frames of {len(self.unknown_ids)} ids "
                       f"the DBC does not know ({ids}{more}): not replayed")
        for key, n in sorted(self.set_signals.items()):
            out.append(f"{n} frames with {key} other than the replay's lockstep: replayed lockstep")
        if self.left_out:
            out.append("not replayed (the ECU does not receive them): "
                       + ", ".join(f"{n} {k}" for k, n in sorted(self.left_out.items())))
        if self.error_or_remote:
            out.append(f"{self.error_or_remote} error or remote frames: not replayed")
        for what, counts in (("with a failing CRC, replayed failing", self.bad_crc),
                             ("with a counter not advanced by one, replayed alike", self.counter_steps),
                             ("of the wrong length, replayed as recorded", self.wrong_length)):
            if counts:
                out.append(f"frames {what}: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items())))
        for after, n in self.gaps:
            out.append(f"gap: {n} ticks missing after tick {after} (the bench silent as long)")
        if self.tick_offset:
            out.append(f"TICK rebased by {-self.tick_offset} (the log's first PLANT_STATE is TICK "
                       f"{self.tick_offset})")
        if self.unanswered_end:
            out.append("the log ends before the answer to its last tick: that tick not compared")
        if self.ticks_back is not None:
            i, a, b = self.ticks_back
            out.append(f"TICK went from {a} to {b} at frame {i} (another run?): replayed up to there")
        return out


@dataclass
class Recording:
    """A log made ready to replay: ``steps[k]`` the frames to send at tick k (rebased), ``log``
    every recorded frame (the ECU's answers among them) with the TICKs as recorded."""

    path: Path
    steps: dict[int, list[can.Message]]
    log: FrameLog
    notes: Notes
    n_ticks: int
    scenario: int | None        #: the recorded START's BENCH_CONTROL.SCENARIO (None: no START)
    #: the PLANT_STATE ticks (rebased) the recorded ECU answered: a bench on a bus waits for
    #: those answers only
    answered: set[int] = field(default_factory=set)

    @property
    def compared_upto(self) -> int:
        """The last tick whose answers are compared: the log's last, unless the log ends before
        its answer (a log stops with the plant's last tick; its answer may come after)."""
        last = self.n_ticks - 1
        return last if last in self.answered or not self.answered else last - 1

    @property
    def case(self) -> str | None:
        try:
            return None if self.scenario is None else Scenario(self.scenario).name.lower()
        except ValueError:
            return None


class _Reprotect:
    """Re-protects one message's frames (see the module doc, ``e2e``)."""

    def __init__(self, codec: Codec, name: str, mode: str, offset: int, notes: Notes) -> None:
        self.message = codec.message(name)
        self.name, self.mode, self.offset, self.notes = name, mode, offset, notes
        self.data_id = codec.data_id(name)
        self.tick = "TICK" in [s.name for s in self.message.signals]
        self.sets = {sig: v for (m, sig), v in REPLAY_SETS.items() if m == name}
        self.first: int | None = None      # the first recorded counter
        self.previous: int | None = None   # the last recorded counter
        self.sent = 0

    def next_counter(self) -> int:
        """The counter of a frame sent after every replayed one."""
        if self.mode == "keep" and self.first is not None:
            return (e2e.counter_delta(self.first, self.previous) + 1) % e2e.COUNTER_MODULO
        return self.sent % e2e.COUNTER_MODULO

    def frame(self, msg: can.Message) -> can.Message:
        data = bytearray(msg.data)
        if len(data) != self.message.length:
            self.notes.wrong_length[self.name] += 1
            return _copy(msg, bytes(data))
        if (self.tick and self.offset) or self.sets:
            raw = self.message.decode(bytes(data), decode_choices=False, scaling=False)
            if self.tick:
                raw["TICK"] = max(0, int(raw["TICK"]) - self.offset)
            for sig, value in self.sets.items():
                if raw[sig] != value:
                    self.notes.set_signals[f"{self.name}.{sig}"] += 1
                    raw[sig] = value
            data = bytearray(self.message.encode(raw, scaling=False, padding=False, strict=False))
        if self.data_id is not None:
            count = e2e.counter(msg.data)
            crc_error = 0
            if self.mode == "keep":
                right = bytearray(msg.data)
                e2e.protect(right, self.data_id, count)
                crc_error = msg.data[e2e.CRC_BYTE] ^ right[e2e.CRC_BYTE]
                if self.first is None:
                    self.first = count
                elif e2e.counter_delta(self.previous, count) != 1:
                    self.notes.counter_steps[self.name] += 1
                self.previous = count
                count = e2e.counter_delta(self.first, count)
            else:
                count = self.sent
            e2e.protect(data, self.data_id, count)
            if crc_error:
                self.notes.bad_crc[self.name] += 1
                data[e2e.CRC_BYTE] ^= crc_error
        self.sent += 1
        return _copy(msg, bytes(data))


def control_frame(codec: Codec, command: int, counter: int, scenario: int | None = None) -> can.Message:
    """BENCH_CONTROL ``command`` on the replay's clock (lockstep) with E2E counter ``counter``;
    ``scenario`` None: the DBC's first labelled one (the ECU does not read it)."""
    message = codec.message(RUNNER_MESSAGE)
    if scenario is None:
        scenario = min(int(s) for s in Scenario)
    raw = {"COMMAND": int(command), "SCENARIO": scenario, "CLOCK": int(Clock.LOCKSTEP),
           "E2E_CRC": 0, "E2E_COUNTER": 0}
    data = bytearray(message.encode(raw, scaling=False, padding=False, strict=False))
    e2e.protect(data, codec.data_id(RUNNER_MESSAGE), counter)
    return can.Message(arbitration_id=message.frame_id, is_extended_id=message.is_extended_frame,
                       is_fd=message.is_fd, bitrate_switch=message.is_fd, data=bytes(data))


def _copy(msg: can.Message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, data=data)


def read(source: str | Path, codec: Codec, e2e_mode: str = "keep") -> Recording:
    """The :class:`Recording` of ``source`` (a run folder or a log file);
    :class:`RecordingError` when it cannot be read or holds no PLANT_STATE."""
    if e2e_mode not in E2E_MODES:
        raise RecordingError(f"e2e {e2e_mode!r}: one of {', '.join(E2E_MODES)}")
    path = log_path(source)
    messages = _read_log(path)
    replayed, answers = set(replayed_messages(codec)), set(answer_messages(codec))
    notes = Notes(frames=len(messages))
    if messages:
        notes.span_s = (float(messages[0].timestamp), float(messages[-1].timestamp))
    log = FrameLog(codec)
    state_id = codec.message("PLANT_STATE")
    offset = None
    for msg in messages:
        if (msg.arbitration_id, msg.is_extended_id) == (state_id.frame_id, state_id.is_extended_frame):
            decoded = codec.decode(msg)
            if decoded is not None:
                offset = int(decoded[1]["TICK"])
                break
    if offset is None:
        raise RecordingError(f"{path}: no PLANT_STATE in {len(messages)} frames: the ECU answers "
                             "only those, there is nothing to replay")
    notes.tick_offset = offset
    shapers = {n: _Reprotect(codec, n, e2e_mode, offset, notes) for n in sorted(replayed)}
    steps: dict[int, list[can.Message]] = {}
    before: list[can.Message] = []
    current: list[can.Message] = before
    last_tick, scenario = None, None
    for i, msg in enumerate(messages):
        if msg.is_error_frame or msg.is_remote_frame:
            notes.error_or_remote += 1
            continue
        name = codec.name_of(msg)
        if name is None:
            notes.unknown_ids[msg.arbitration_id] += 1
            continue
        if name in answers:
            notes.answers[name] += 1
            log(msg)
            continue
        if name == RUNNER_MESSAGE and scenario is None:
            decoded = codec.decode(msg)
            if decoded is not None and decoded[1]["COMMAND"] == Command.START:
                scenario = int(decoded[1]["SCENARIO"])
        if name not in replayed:
            notes.left_out[name] += 1
            log(msg)
            continue

        decoded = codec.decode(msg) if name == "PLANT_STATE" else None
        if decoded is not None:
            tick = int(decoded[1]["TICK"]) - offset
            if last_tick is not None and not last_tick <= tick <= last_tick + MAX_GAP_TICKS:
                notes.ticks_back = (i, last_tick + offset, tick + offset)
                break
            if last_tick is not None and tick > last_tick + 1:
                notes.gaps.append((last_tick, tick - last_tick - 1))
            if tick != last_tick:
                current = steps.setdefault(tick, [])
                if before:
                    current.extend(before)
                    before = []
            last_tick = tick
        frame = shapers[name].frame(msg)
        frame.timestamp = msg.timestamp
        current.append(frame)
        notes.replayed[name] += 1
        log(msg)
    # The run's START (for a log without one: before its first frame, by a counter the log's first
    # BENCH_CONTROL then advances from) and its STOP, after its last frame.
    control = shapers[RUNNER_MESSAGE]
    if scenario is None:
        steps[0].insert(0, control_frame(codec, Command.START, (-1) % e2e.COUNTER_MODULO))
    steps[last_tick].append(control_frame(codec, Command.STOP, control.next_counter(), scenario))
    answered = {int(f.values["TICK"]) - offset for f in log.frames
                if f.name == "ECU_STATUS" and f.values is not None}
    rec = Recording(path, steps, log, notes, (last_tick or 0) + 1, scenario, answered)
    notes.unanswered_end = rec.compared_upto < rec.n_ticks - 1
    return rec


def _read_log(path: Path) -> list[can.Message]:
    try:
        with can.LogReader(str(path)) as reader:
            return list(reader)
    except Exception as exc:  # noqa: BLE001 - any reader's error on a damaged or foreign file
        raise RecordingError(f"{path}: cannot read it as a bus log: {type(exc).__name__}: {exc}") from None


__all__ = ["LOG_SUFFIXES", "Notes", "Recording", "RecordingError", "answer_messages", "log_path",
           "read", "replayed_messages"]
