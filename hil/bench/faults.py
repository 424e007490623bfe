"""Fault injection on a bench transmitter, modelled on CANoe's interaction-layer disturbances.

:class:`FaultyBus` wraps any :class:`can.BusABC` (python-can style: a bus that holds a bus) and
applies a timeline of :class:`Fault` to the frames sent through it, by DBC message name. Time is
an injected ``now()`` (the bench time), so a fault timeline is deterministic in lockstep and
virtual time and follows the wall clock in real time.

Kinds (``Fault.kind``) and their parameters:

========================  =====================================================================
``stop``                  the message is not sent while the fault is active (``resume`` = end)
``cycle_scale``           ``factor`` >= 1: only frames at least ``factor`` cycle times apart go
``delay``                 each frame leaves ``delay`` s later, plus uniform ``jitter`` s (seeded)
``drop``                  drop with ``probability`` (seeded), or every ``every``-th frame; a burst
                          is ``drop`` with a ``count``
``counter``               E2E counter ``mode``: ``value`` (= ``value``; 15, which profile 11
                          reserves, as is), ``freeze`` (the first
                          affected frame's), ``random`` (seeded), ``offset`` (+ ``value``); the
                          CRC is recomputed, so only the sequence is wrong
``crc``                   byte 0 XOR ``xor`` (default 0xFF): a bad CRC
``dlc``                   the payload cut or zero-padded to ``length`` bytes
``signal_freeze``         ``signal`` keeps the value of the first affected frame
``signal_override``       ``signal`` = ``value`` (physical; may be outside the DBC range)
``babble``                a frame of ``id`` (``length`` bytes) ``rate`` times a second
``node_pause``/``kill``   a node (``node``) is paused for the duration / killed (see NodeFaults)
========================  =====================================================================

A fault is active from ``start`` for ``duration`` seconds, or for ``count`` affected frames, or
(neither) until the end. Signal faults re-encode through the DBC and re-protect E2E (keeping
the frame's counter) unless ``reprotect: false``. Every start and end is an :class:`FaultEvent`
in :attr:`FaultyBus.events`, which the runner writes into the bus log and metrics.json.
"""

from __future__ import annotations

import heapq
import math
import random
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import can

from hil.contract import e2e
from hil.contract.codec import Codec

Now = Callable[[], float]

#: kind -> {parameter: (type, default)}; a default of ``None`` means required.
KINDS: dict[str, dict[str, tuple[type, Any]]] = {
    "stop": {},
    "cycle_scale": {"factor": (float, None)},
    "delay": {"delay": (float, None), "jitter": (float, 0.0), "seed": (int, 0)},
    "drop": {"probability": (float, 1.0), "every": (int, 1), "seed": (int, 0)},
    "counter": {"mode": (str, None), "value": (int, 0), "seed": (int, 0)},
    "crc": {"xor": (int, 0xFF)},
    "dlc": {"length": (int, None)},
    "signal_freeze": {"signal": (str, None), "reprotect": (bool, True)},
    "signal_override": {"signal": (str, None), "value": (float, None), "reprotect": (bool, True)},
    "babble": {"id": (int, None), "rate": (float, 10000.0), "length": (int, 8)},
    "node_pause": {"node": (str, None)},
    "node_kill": {"node": (str, None)},
}
COUNTER_MODES = ("value", "freeze", "random", "offset")
#: Kinds that act on the frames of one DBC message (the others need no ``message``).
FRAME_KINDS = frozenset(KINDS) - {"babble", "node_pause", "node_kill"}
NODE_KINDS = frozenset({"node_pause", "node_kill"})


class FaultError(ValueError):
    """A fault that cannot be applied; the message names it (and file:line from a scenario)."""


@dataclass(frozen=True)
class Fault:
    """One fault on the timeline. ``params`` are the kind's parameters (see :data:`KINDS`)."""

    kind: str
    start: float = 0.0
    message: str | None = None
    duration: float | None = None
    count: int | None = None
    params: dict[str, Any] = field(default_factory=dict)
    name: str = ""

    @property
    def label(self) -> str:
        """A short name for logs and figures: ``drop GAP_CMD`` unless a name was given."""
        if self.name:
            return self.name
        target = self.message or self.params.get("node") or f"0x{self.params.get('id', 0):X}"
        signal = f".{self.params['signal']}" if "signal" in self.params else ""
        return f"{self.kind} {target}{signal}"

    def param(self, key: str) -> Any:
        return self.params.get(key, KINDS[self.kind][key][1])


def make_fault(kind: str, start: float = 0.0, message: str | None = None,
               duration: float | None = None, count: int | None = None, name: str = "",
               codec: Codec | None = None, **params: Any) -> Fault:
    """A validated :class:`Fault` (``FaultError`` says what is wrong); with ``codec``, the message
    and signal names are checked against the DBC."""
    if kind not in KINDS:
        raise FaultError(f"unknown fault kind {kind!r}; known: {', '.join(KINDS)}")
    schema = KINDS[kind]
    unknown = set(params) - set(schema)
    if unknown:
        raise FaultError(f"{kind}: unknown parameter(s) {', '.join(sorted(unknown))}; "
                         f"known: {', '.join(schema) or 'none'}")
    clean: dict[str, Any] = {}
    for key, (typ, default) in schema.items():
        if key not in params:
            if default is None:
                raise FaultError(f"{kind}: parameter {key!r} is required")
            continue
        clean[key] = _typed(f"{kind}.{key}", params[key], typ)
    if kind in FRAME_KINDS and not message:
        raise FaultError(f"{kind}: needs a 'message' (a DBC message name)")
    if kind not in FRAME_KINDS and message:
        raise FaultError(f"{kind}: takes no 'message'")
    if not (isinstance(start, (int, float)) and math.isfinite(start) and start >= 0):
        raise FaultError(f"{kind}: start must be a time >= 0 s, not {start!r}")
    if duration is not None and not (isinstance(duration, (int, float)) and duration > 0):
        raise FaultError(f"{kind}: duration must be > 0 s, not {duration!r}")
    if count is not None and not (isinstance(count, int) and count > 0):
        raise FaultError(f"{kind}: count must be a whole number > 0, not {count!r}")
    if duration is not None and count is not None:
        raise FaultError(f"{kind}: give duration or count, not both")
    _check_values(kind, clean)
    if codec is not None and message is not None:
        if message not in codec.names:
            raise FaultError(f"{kind}: unknown message {message!r}; known: {', '.join(codec.names)}")
        signal = clean.get("signal")
        signals = [s.name for s in codec.message(message).signals]
        if signal is not None and signal not in signals:
            raise FaultError(f"{kind}: {message} has no signal {signal!r}; known: {', '.join(signals)}")
        if kind == "counter" and codec.data_id(message) is None:
            raise FaultError(f"counter: {message} carries no E2E counter")
    return Fault(kind, float(start), message, None if duration is None else float(duration), count,
                 clean, name)


def _typed(key: str, value: Any, typ: type) -> Any:
    if typ is bool:
        if not isinstance(value, bool):
            raise FaultError(f"{key} must be true or false, not {value!r}")
        return value
    if typ is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        if not math.isfinite(value):
            raise FaultError(f"{key} must be finite, not {value!r}")
        return float(value)
    if typ is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if typ is str and isinstance(value, str):
        return value
    raise FaultError(f"{key} must be a {typ.__name__}, not {value!r}")


def _check_values(kind: str, p: dict[str, Any]) -> None:
    rules = {
        "factor": (lambda v: v >= 1.0, "must be >= 1 (the wrapper can remove frames, not add them)"),
        "delay": (lambda v: v >= 0, "must be >= 0 s"),
        "jitter": (lambda v: v >= 0, "must be >= 0 s"),
        "probability": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
        "every": (lambda v: v >= 1, "must be >= 1"),
        "mode": (lambda v: v in COUNTER_MODES, f"must be one of {', '.join(COUNTER_MODES)}"),
        "xor": (lambda v: 1 <= v <= 255, "must be in 1..255"),
        "length": (lambda v: 0 <= v <= 64, "must be in 0..64 bytes"),
        "id": (lambda v: 0 <= v <= 0x7FF, "must be an 11-bit id (0..0x7FF)"),
        "rate": (lambda v: 0 < v <= 1e5, "must be in (0, 100000] frames/s"),
    }
    for key, value in p.items():
        if key in rules and not rules[key][0](value):
            raise FaultError(f"{kind}.{key} = {value!r} {rules[key][1]}")


@dataclass(frozen=True)
class FaultEvent:
    """A fault started or ended at bench time ``t``."""

    t: float
    edge: str        # "start" | "end"
    label: str
    kind: str

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "edge": self.edge, "label": self.label, "kind": self.kind}


#: Bench times closer than this [s] are the same instant: a tick's time is k * tick on the bus
#: (PlantTime) and a sum of ticks on a virtual clock, and an edge at 0.1 + 0.05 must fall on the
#: same tick in both.
EDGE_TOLERANCE = 1e-9


class _Active:
    """The run-time state of one fault: its window, affected frames and memory (freeze)."""

    def __init__(self, fault: Fault) -> None:
        self.fault = fault
        self.started = self.ended = False
        self.affected = 0
        self.seen = 0
        self.last_sent: float | None = None
        self.frozen: Any = None
        self.rng = random.Random(fault.params.get("seed", 0))

    def update(self, t: float, events: list[FaultEvent]) -> None:
        f = self.fault
        t += EDGE_TOLERANCE
        if not self.started and t >= f.start:
            self.started = True
            events.append(FaultEvent(f.start, "start", f.label, f.kind))
        if self.started and not self.ended:
            over_time = f.duration is not None and t >= f.start + f.duration
            over_count = f.count is not None and self.affected >= f.count
            if over_time or over_count:
                self.ended = True
                end = f.start + f.duration if over_time else t
                events.append(FaultEvent(end, "end", f.label, f.kind))

    @property
    def active(self) -> bool:
        return self.started and not self.ended


class FaultyBus(can.BusABC):
    """A bus that sends through ``bus`` with the faults of ``faults`` applied (see module doc).

    ``recv`` and the rest are the wrapped bus's; each ``send`` and ``recv`` first releases the
    delayed frames that are due and the babble frames, so do :meth:`poll` in a loop that sends
    nothing for a while. Frames of messages without a fault pass untouched.
    """

    def __init__(self, bus: can.BusABC, codec: Codec, faults: Iterable[Fault], now: Now,
                 on_event: Callable[[FaultEvent], None] | None = None,
                 watch: Callable[[can.Message], None] | None = None,
                 on_wire: Callable[[can.Message], None] | None = None, **kwargs: Any) -> None:
        self.bus, self.codec, self.now = bus, codec, now
        #: called with every frame as it goes onto the wrapped bus (passed, altered, released
        #: late, babbled): the sender's own bus log records what the bus carried.
        self._on_wire = on_wire
        #: sees every frame sent (before the faults) and received: a clock read from the bus
        #: (:class:`PlantTime`) advances with it.
        self._watch = watch
        self._faults = [_Active(f) for f in faults if f.kind not in NODE_KINDS]
        self.events: list[FaultEvent] = []
        self._on_event = on_event
        self._delayed: list[tuple[float, int, can.Message]] = []
        self._seq = 0
        #: frames the faults removed, and frames they added (babble).
        self.dropped = 0
        self.injected = 0
        super().__init__(channel=getattr(bus, "channel_info", "faulty"), **kwargs)
        self.channel_info = f"faulty({getattr(bus, 'channel_info', bus)})"

    # --- the python-can interface ------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._watch is not None:
            self._watch(msg)
        t = self.poll()
        name = self.codec.name_of(msg)
        out: can.Message | None = msg
        release = t
        for st in self._faults:
            if out is None:
                break
            if not st.active or st.fault.message != name:
                continue
            out, release = self._apply(st, out, t, release)
            self._update(t)
        if out is None:
            self.dropped += 1
            return
        if release > t:
            self._seq += 1
            heapq.heappush(self._delayed, (release, self._seq, out))
            return
        self._put(out, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self.poll()
        msg = self.bus.recv(timeout)
        if msg is not None and self._watch is not None:
            self._watch(msg)
        return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()

    @property
    def state(self) -> can.BusState:
        return self.bus.state

    def fileno(self) -> int:
        """The wrapped bus's: a driver waiting in ``select()`` wakes for its frames."""
        return self.bus.fileno()

    # --- the timeline ------------------------------------------------------------------------
    def poll(self) -> float:
        """Advance the timeline to ``now()``: fault edges, due delayed frames, babble; returns now."""
        t = self.now()
        self._update(t)
        while self._delayed and self._delayed[0][0] <= t:
            self._put(heapq.heappop(self._delayed)[2])
        for st in self._faults:
            if st.fault.kind == "babble" and st.started:
                self._babble(st, t)
        return t

    def _put(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        if self._on_wire is not None:
            self._on_wire(msg)

    def _update(self, t: float) -> None:
        new: list[FaultEvent] = []
        for st in self._faults:
            st.update(t, new)
        for ev in new:
            self.events.append(ev)
            if self._on_event is not None:
                self._on_event(ev)

    def _babble(self, st: _Active, t: float) -> None:
        """The babble frames due by ``t``: frame n at start + n / rate, within the window."""
        f = st.fault
        rate = f.param("rate")
        while True:
            due = f.start + st.affected / rate
            if due > t or (f.duration is not None and due >= f.start + f.duration) or (
                    f.count is not None and st.affected >= f.count):
                return
            self._put(can.Message(arbitration_id=f.param("id"), is_extended_id=False,
                                  is_fd=f.param("length") > 8, timestamp=due,
                                  data=bytes([0xAA] * f.param("length"))))
            st.affected += 1
            self.injected += 1

    def _apply(self, st: _Active, msg: can.Message, t: float,
               release: float) -> tuple[can.Message | None, float]:
        """One fault on one frame: the frame (None = dropped) and when it leaves."""
        f, kind = st.fault, st.fault.kind
        st.seen += 1
        if kind == "stop":
            st.affected += 1
            return None, release
        if kind == "cycle_scale":
            cycle = self.codec.cycle_time(f.message) or 0.0
            # Half a tick of slack so a frame due exactly at the scaled cycle is kept.
            if st.last_sent is not None and t - st.last_sent < f.param("factor") * cycle - 0.5 * cycle:
                st.affected += 1
                return None, release
            st.last_sent = t
            return msg, release
        if kind == "drop":
            hit = st.seen % f.param("every") == 0 and st.rng.random() < f.param("probability")
            if hit:
                st.affected += 1
                return None, release
            return msg, release
        st.affected += 1
        if kind == "delay":
            return msg, release + f.param("delay") + st.rng.uniform(0.0, f.param("jitter"))
        return self._mutate(st, msg), release

    def _mutate(self, st: _Active, msg: can.Message) -> can.Message:
        f, kind = st.fault, st.fault.kind
        data = bytearray(msg.data)
        data_id = self.codec.data_id(f.message)
        if kind == "crc":
            data[e2e.CRC_BYTE] ^= f.param("xor")
        elif kind == "dlc":
            n = f.param("length")
            data = data[:n] + bytearray(max(0, n - len(data)))
        elif kind == "counter":
            count = e2e.counter(data)
            mode = f.param("mode")
            if mode == "freeze":
                st.frozen = count if st.frozen is None else st.frozen
                count = st.frozen
            elif mode == "value":
                count = f.param("value")
            elif mode == "random":
                count = st.rng.randrange(e2e.COUNTER_MODULO)
            else:
                count = (count + f.param("value")) % e2e.COUNTER_MODULO
            e2e.protect(data, data_id, count)      # (value: onto the ring; 15, reserved, as given)
        else:
            data = self._resignal(st, data, data_id)
        return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                           is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, data=bytes(data),
                           timestamp=msg.timestamp)

    def _resignal(self, st: _Active, data: bytearray, data_id: int | None) -> bytearray:
        f = st.fault
        message = self.codec.message(f.message)
        values = message.decode(bytes(data), decode_choices=False, scaling=True)
        signal = f.param("signal")
        if f.kind == "signal_freeze":
            st.frozen = values[signal] if st.frozen is None else st.frozen
            values[signal] = st.frozen
        else:
            values[signal] = f.param("value")
        out = bytearray(message.encode(values, scaling=True, padding=False, strict=False))
        if data_id is not None and f.param("reprotect"):
            e2e.protect(out, data_id, e2e.counter(data))
        return out


# --- nodes -----------------------------------------------------------------------------------
class NodeHandle(Protocol):
    """What :class:`NodeFaults` needs of a node: pause, resume, kill (a process or in-process)."""

    def pause(self) -> None: ...

    def resume(self) -> None: ...

    def kill(self) -> None: ...


class ProcessHandle:
    """A node process of the runner (``subprocess.Popen``): SIGSTOP / SIGCONT / SIGKILL by pid."""

    def __init__(self, proc: Any) -> None:
        self.proc = proc

    def _signal(self, sig: int) -> None:
        import os

        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def pause(self) -> None:
        import signal
        self._signal(signal.SIGSTOP)

    def resume(self) -> None:
        import signal
        self._signal(signal.SIGCONT)

    def kill(self) -> None:
        import signal
        self._signal(signal.SIGKILL)


class NodeFaults:
    """The ``node_pause`` / ``node_kill`` faults of a timeline, applied to ``handles`` by name
    (``plant``, ``controller``, ``ecu``, ...) as bench time passes: call :meth:`poll`."""

    def __init__(self, faults: Iterable[Fault], handles: dict[str, NodeHandle], now: Now,
                 on_event: Callable[[FaultEvent], None] | None = None) -> None:
        self._faults = [_Active(f) for f in faults if f.kind in NODE_KINDS]
        for st in self._faults:
            if st.fault.param("node") not in handles:
                raise FaultError(f"{st.fault.kind}: no node {st.fault.param('node')!r}; "
                                 f"known: {', '.join(handles)}")
        self.handles, self.now, self._on_event = handles, now, on_event
        self.events: list[FaultEvent] = []

    def poll(self) -> None:
        t = self.now()
        for st in self._faults:
            new: list[FaultEvent] = []
            st.update(t, new)
            handle = self.handles[st.fault.param("node")]
            for ev in new:
                if st.fault.kind == "node_kill":
                    if ev.edge == "start":
                        handle.kill()
                elif ev.edge == "start":
                    handle.pause()
                else:
                    handle.resume()
                self.events.append(ev)
                if self._on_event is not None:
                    self._on_event(ev)


def log_event_writer(writer: can.ASCWriter) -> Callable[[FaultEvent], None]:
    """An ``on_event`` that marks each fault edge in an ASC log as an event line
    (``<t> hil fault start: drop GAP_CMD``). python-can's ASC reader skips such lines; the same
    events are in metrics.json (``faults.events``)."""
    def mark(ev: FaultEvent) -> None:
        writer.log_event(f"hil fault {ev.edge}: {ev.label}", ev.t)
    return mark


def faults_from_dicts(items: list[dict[str, Any]], codec: Codec | None = None,
                      where: Callable[[int, str | None], str] | None = None) -> list[Fault]:
    """Faults from plain mappings (scenario YAML): keys kind/start/message/duration/count/name and
    the kind's parameters. ``where(index, key)`` adds `` (file:line)`` to errors."""
    faults = []
    for i, item in enumerate(items):
        loc = where(i, None) if where else ""
        if not isinstance(item, dict) or "kind" not in item:
            raise FaultError(f"faults.{i}: a mapping with a 'kind' is needed{loc}")
        spec = dict(item)
        try:
            faults.append(make_fault(spec.pop("kind"), codec=codec, **spec))
        except FaultError as exc:
            token = str(exc).split(" ")[0].rstrip(":")
            key = token.split(".", 1)[1] if "." in token else next(
                (k for k in ("start", "duration", "count", "message") if f"{k} must" in str(exc)
                 or f"'{k}'" in str(exc)), None)
            raise FaultError(f"faults.{i}: {exc}{where(i, key) if where else ''}") from None
    return faults


def write_events(path: str | Path, events: Iterable[FaultEvent]) -> None:
    """The sidecar of a bus log: every fault edge as JSON."""
    import json

    Path(path).write_text(json.dumps([e.as_dict() for e in events], indent=2))


# --- a timeline on a multi-process bench (hil run) --------------------------------------------
class PlantTime:
    """Bench time as a node of ``hil run`` sees it on the bus: the TICK of the newest PLANT_STATE
    it sent or received, times the tick [s].

    The plant is the bench's time master, so this is the time of ``signals.csv`` and of the
    recorded ECU states, the same in every process; in lockstep it is the simulated time (a
    fault 20 ms long spans 20 plant ticks whatever the machine's speed), in real time it follows
    the wall clock. Give :meth:`see` to :class:`FaultyBus` as ``watch`` and :meth:`now` as ``now``.
    """

    def __init__(self, codec: Codec, tick: float) -> None:
        self.codec, self.tick = codec, tick
        self.frame_id = codec.message("PLANT_STATE").frame_id
        self.t = 0.0

    def see(self, msg: can.Message) -> None:
        if msg.arbitration_id != self.frame_id or msg.is_extended_id:
            return
        decoded = self.codec.decode(msg)
        if decoded is not None:
            self.t = max(self.t, int(decoded[1]["TICK"]) * self.tick)

    def now(self) -> float:
        return self.t


def owner(codec: Codec, fault: Fault) -> str:
    """The DBC node whose transmitter carries ``fault``: the sender of its message; the runner
    (``RUNNER``) for a babbling id and for pausing or killing a node."""
    if fault.message is None:
        return "RUNNER"
    senders = codec.message(fault.message).senders
    return senders[0] if senders else "RUNNER"


#: Ticks a node may run past a pause / kill's start: the runner signals it when it sees the
#: start tick on the bus, by when the node may have answered that tick and the next.
NODE_LAG_TICKS = 2
#: Frame faults that leave the ECU without a valid GAP_CMD for as long as they last.
_DEPRIVING = frozenset({"stop", "crc", "dlc"})


def expects_safe(fault: Fault, tick: float, safe_after_cycles: int) -> bool:
    """True when ``fault`` should put the ECU in SAFE: it withholds valid GAP_CMDs (or pauses /
    kills the controller) for longer than the ECU's command watchdog (``safe_after_cycles``
    PLANT_STATE frames, one more for the tick the fault starts in)."""
    span = (safe_after_cycles + 1) * tick
    long_enough = (fault.duration is None and fault.count is None) or (
        fault.duration is not None and fault.duration > span) or (
        fault.count is not None and fault.count > safe_after_cycles + 1)
    if fault.kind in NODE_KINDS:
        return fault.param("node") == "controller" and long_enough
    if fault.message != "GAP_CMD":
        return False
    deprives = (fault.kind in _DEPRIVING
                or (fault.kind == "drop" and fault.param("probability") >= 1.0
                    and fault.param("every") == 1)
                or (fault.kind == "counter" and fault.param("mode") in ("freeze", "value"))
                or (fault.kind == "cycle_scale" and fault.param("factor") > safe_after_cycles + 1))
    return deprives and long_enough


def fault_to_dict(fault: Fault) -> dict[str, Any]:
    """``fault`` as a mapping :func:`faults_from_dicts` reads back (a run folder's faults.yaml)."""
    doc: dict[str, Any] = {"kind": fault.kind, "start": fault.start}
    for key in ("message", "duration", "count"):
        if getattr(fault, key) is not None:
            doc[key] = getattr(fault, key)
    if fault.name:
        doc["name"] = fault.name
    return {**doc, **fault.params}


class EdgeMarks:
    """The edges of a whole timeline as one observer sees bench time pass (:meth:`poll`): every
    start, and every end of a fault with a duration. It marks a bus log while the run goes; a
    fault ended by a ``count`` ends where its transmitter counted it (that node's events), marked
    after the run (:func:`mark_count_ends`)."""

    def __init__(self, faults: Iterable[Fault], now: Now,
                 on_event: Callable[[FaultEvent], None]) -> None:
        self._faults = [_Active(f) for f in faults]
        self.now, self._on_event = now, on_event

    def poll(self) -> None:
        t = self.now()
        new: list[FaultEvent] = []
        for st in self._faults:
            st.update(t, new)
        for ev in sorted(new, key=lambda e: e.t):
            self._on_event(ev)


_ASC_LINE = re.compile(r"^\s*(\d+\.\d+)\s")
_ASC_START = re.compile(r"^\s*(\d+\.\d+) hil fault start: (.+) \(bench time (-?\d+\.\d+) s\)$")


def mark_count_ends(path: str | Path, faults: Iterable[Fault], events: Iterable[FaultEvent]) -> int:
    """Insert into the ASC log ``path`` (marked live by :class:`EdgeMarks`) the end of each fault
    ended by a ``count`` (and not a duration, which :class:`EdgeMarks` marks), at the bench time
    its transmitter counted it (``events``), in time order; returns how many. The log's time of a
    bench time comes from the fault's own start mark (``hil fault start: LABEL (bench time T s)``)."""
    counted = {f.label for f in faults if f.count is not None and f.duration is None}
    ends = [e for e in events if e.edge == "end" and e.label in counted]
    if not ends:
        return 0
    lines = Path(path).read_text().splitlines(keepends=True)
    starts = {m.group(2): float(m.group(1)) - float(m.group(3))
              for m in map(_ASC_START.match, lines) if m is not None}
    marks = sorted((e.t + starts[e.label], e) for e in ends if e.label in starts)
    out, i = [], 0
    for line in lines:
        m = _ASC_LINE.match(line)
        while i < len(marks) and m is not None and float(m.group(1)) > marks[i][0]:
            out.append(_end_line(*marks[i]))
            i += 1
        out.append(line)
    tail = len(out) - (1 if out and out[-1].startswith("End TriggerBlock") else 0)
    out[tail:tail] = [_end_line(*mark) for mark in marks[i:]]
    Path(path).write_text("".join(out))
    return len(marks)


def _end_line(asc_t: float, ev: FaultEvent) -> str:
    return can.ASCWriter.FORMAT_EVENT.format(
        timestamp=asc_t, message=f"hil fault end: {ev.label} (bench time {ev.t:.6f} s)")


def write_timeline(path: str | Path, faults: Iterable[Fault]) -> None:
    """``faults`` as a faults file (:func:`hil.bench.scenario.load_timeline` reads it back):
    what ``hil run`` gives its nodes."""
    import yaml

    Path(path).write_text(yaml.safe_dump({"faults": [fault_to_dict(f) for f in faults]},
                                         sort_keys=False))


#: Bench time after a pause's end during which the runner makes sure the node runs [s]: past it
#: the node has read the pause's start (the plant waits for its answers again).
RESUME_WATCH = 1.0


class _ChildHandle(ProcessHandle):
    """A node process of ``hil run``: killed by a fault, its end is expected (``Child.killed_by_fault``).

    The node stops itself at a pause's exact start (:class:`OwnNodeFaults`); the runner resumes it
    at the end and, should the node have stopped itself only after the runner's resume (it read
    the start tick late), once more at every poll after the end (:meth:`keep_running`)."""

    def __init__(self, child: Any) -> None:
        super().__init__(child.proc)
        self.child = child

    def pause(self) -> None:
        """Nothing: the node has stopped itself at the start tick (:class:`OwnNodeFaults`)."""

    def kill(self) -> None:
        self.child.killed_by_fault = True
        super().kill()

    def keep_running(self) -> None:
        """SIGCONT if the process is stopped (``T`` in ``/proc/<pid>/stat``)."""
        try:
            with open(f"/proc/{self.proc.pid}/stat") as fh:
                stopped = fh.read().rsplit(")", 1)[1].split()[0] == "T"
        except (OSError, IndexError):
            return
        if stopped:
            self.resume()


class OwnNodeFaults:
    """The ``node_pause`` / ``node_kill`` faults on the node running this code, applied by the
    node itself at the exact bench time it reads (``now``: :class:`PlantTime`; call :meth:`poll`
    with every frame): SIGSTOP / SIGKILL to its own pid, before it handles the start tick. A
    runner signalling it lags the bench by what it has not read yet (in lockstep the plant goes
    on meanwhile), so the pause would land a varying number of ticks late. A stopped process
    cannot resume itself: the runner does (:class:`RunFaults`)."""

    def __init__(self, faults: Iterable[Fault], node: str, now: Now) -> None:
        self._due = sorted((f for f in faults if f.kind in NODE_KINDS and f.param("node") == node),
                           key=lambda f: f.start)
        self.now = now

    def __bool__(self) -> bool:
        return bool(self._due)

    def poll(self) -> None:
        import os
        import signal

        t = self.now() + EDGE_TOLERANCE
        while self._due and t >= self._due[0].start:
            f = self._due.pop(0)
            if f.kind == "node_kill":
                os.kill(os.getpid(), signal.SIGKILL)
            elif f.duration is None or t < f.start + f.duration:
                os.kill(os.getpid(), signal.SIGSTOP)


class RunFaults:
    """A fault timeline on the runner's side of ``hil run`` (:class:`hil.bench.session.BenchRun`).

    It writes the timeline for the nodes (:meth:`write`: each applies the faults on its own
    messages), applies the runner's (BENCH_CONTROL, babble: :meth:`wrap`), pauses / kills node
    processes by pid, marks every edge in the live bus log (:class:`EdgeMarks`, :meth:`poll`) and
    at the end gathers every transmitter's exact edges (:meth:`finish`). Bench time is
    :class:`PlantTime` read from the runner's bus.
    """

    def __init__(self, codec: Codec, faults: Iterable[Fault], tick: float, safe_after_cycles: int) -> None:
        self.codec, self.timeline, self.tick = codec, list(faults), tick
        self.safe_after_cycles = safe_after_cycles
        for f in self.timeline:
            if owner(codec, f) == "ECU":
                raise FaultError(f"{f.kind}: {f.message} is sent by the ECU under test; faults go "
                                 "on the bench's transmitters")
            if f.kind == "node_pause" and f.param("node") == "plant":
                raise FaultError("node_pause: not the plant, the bench's clock (paused, no bench "
                                 "time passes to resume it): kill it, or pause the controller or ECU")
        self.time = PlantTime(codec, tick)
        self.events: list[FaultEvent] = []      # the runner's own edges (its bus, the nodes)
        self.bus: FaultyBus | None = None
        self.nodes: NodeFaults | None = None
        self.marks: EdgeMarks | None = None
        self._resumes_checked = -math.inf

    def check_started(self, nodes: Iterable[str]) -> None:
        """``FaultError`` for a fault on a node this run does not start (``--plant external``...):
        nobody would apply it."""
        nodes = list(nodes)
        for f in self.timeline:
            node = owner(self.codec, f).lower() if f.kind not in NODE_KINDS else f.param("node")
            if node != "runner" and node not in nodes:
                raise FaultError(f"{f.label}: the {node} is not started by this run (external), "
                                 "so nobody applies this fault")

    def write(self, path: Path) -> Path:
        write_timeline(path, self.timeline)
        return path

    def wrap(self, bus: can.BusABC, on_wire: Callable[[can.Message], None]) -> FaultyBus:
        """The runner's bus with its faults (``on_wire``: each frame it puts on the bus, for the
        bus log); it also reads the bench time off the bus."""
        mine = [f for f in self.timeline if owner(self.codec, f) == "RUNNER" and f.kind not in NODE_KINDS]
        self.bus = FaultyBus(bus, self.codec, mine, self.time.now, self.events.append,
                             watch=self.time.see, on_wire=on_wire)
        return self.bus

    def start(self, children: Any, buslog: Any) -> None:
        """The nodes are up (``children``: :class:`hil.bench.children.Children`); ``buslog`` is
        the run's :class:`hil.bench.busrecorder.BusLog`, marked from here on."""
        handles = {c.name: _ChildHandle(c) for c in children.all}
        for c in children.all:
            c.kill_expected = any(f.kind == "node_kill" and f.param("node") == c.name
                                  for f in self.timeline)
        self.nodes = NodeFaults(self.timeline, handles, self.time.now, self.events.append)
        self.marks = EdgeMarks(self.timeline, self.time.now, lambda ev: buslog.mark(
            f"hil fault {ev.edge}: {ev.label} (bench time {ev.t:.6f} s)"))

    def poll(self) -> None:
        if self.nodes is not None:
            self.nodes.poll()
            t = self.time.now()
            if t > self._resumes_checked:      # once a bench tick, for a while after each pause
                self._resumes_checked = t
                for f in self.timeline:
                    if (f.kind == "node_pause" and f.duration is not None
                            and 0.0 <= t - (f.start + f.duration) <= RESUME_WATCH):
                        self.nodes.handles[f.param("node")].keep_running()
        if self.marks is not None:
            self.marks.poll()

    def release(self) -> None:
        """Resume every node a fault paused (so that it can end with the run)."""
        if self.nodes is not None:
            for f in self.timeline:
                if f.kind == "node_pause":
                    self.nodes.handles[f.param("node")].resume()

    def finish(self, reports: dict[str, dict | None], out: Path, end: float) -> list[dict[str, Any]]:
        """Every edge (the runner's and each node's report's) into ``out/bus.faults.json``;
        returns the fault windows for metrics.json (:func:`fault_windows`)."""
        events = list(self.events)
        for report in reports.values():
            for e in ((report or {}).get("faults") or {}).get("events", []):
                events.append(FaultEvent(**e))
        events.sort(key=lambda e: e.t)
        write_events(out / "bus.faults.json", events)
        if (out / "bus.asc").exists():
            mark_count_ends(out / "bus.asc", self.timeline, events)
        return fault_windows(self.codec, self.timeline, events, end, self.tick, self.safe_after_cycles)


def fault_windows(codec: Codec, faults: Iterable[Fault], events: list[FaultEvent], end: float,
                  tick: float, safe_after_cycles: int) -> list[dict[str, Any]]:
    """Per fault of the timeline: what it hit, where it was applied, its start and end bench
    times (``None``: it never started; ``ended`` False: it lasted to the run's end) and whether
    the ECU must react (``expects_safe``, within ``reaction_limit_s``: the watchdog's cycles and
    the tick the fault starts in, plus :data:`NODE_LAG_TICKS` for a node paused or killed)."""
    pending = list(events)
    out = []
    for f in faults:
        start = next((e for e in pending if e.label == f.label and e.edge == "start"), None)
        stop = None
        if start is not None:
            pending.remove(start)
            stop = next((e for e in pending if e.label == f.label and e.edge == "end"), None)
            if stop is not None:
                pending.remove(stop)
        target = f.message or f.params.get("node") or f"0x{f.param('id'):03X}"
        out.append({"label": f.label, "kind": f.kind, "target": target,
                    "signal": f.params.get("signal"), "transmitter": owner(codec, f),
                    "start_s": None if start is None else start.t,
                    "end_s": None if start is None else (end if stop is None else stop.t),
                    "ended": stop is not None,
                    "expects_safe": expects_safe(f, tick, safe_after_cycles),
                    "reaction_limit_s": (safe_after_cycles + 1 + (NODE_LAG_TICKS if f.kind in NODE_KINDS
                                                                  else 0)) * tick})
    return out


#: Kinds that can keep a frame from its receivers (absent, late, or dropped by their E2E check).
WITHHOLDING = frozenset({"stop", "drop", "cycle_scale", "delay", "crc", "dlc", "counter"})


def withholds(faults: Iterable[Fault], message: str, t: float, tick: float,
              node: str | None = None) -> bool:
    """True when a fault of the timeline may keep the ``message`` frame sent at bench time ``t``
    from its receivers (as :class:`FaultyBus` times its windows; a ``count`` as frames of one a
    tick) or makes it answer another tick (its TICK overridden or frozen), or pauses / kills
    ``node``, its sender: a lockstep plant does not wait for it."""
    for f in faults:
        retimed = f.kind in ("signal_override", "signal_freeze") and f.param("signal") == "TICK"
        hits = (f.message == message and (f.kind in WITHHOLDING or retimed)) or (
            node is not None and f.kind in NODE_KINDS and f.param("node") == node)
        t += EDGE_TOLERANCE
        if not hits or t < f.start:
            continue
        if f.duration is not None:
            if t < f.start + f.duration:
                return True
        elif f.count is None or t < f.start + f.count * tick:
            return True
    return False
