"""The DBC as the data model: encode and decode frames by message name, E2E protection included.

Range rule (one for both directions): every signal has ``[minimum, maximum]`` in the DBC. A value
outside is replaced by the nearest limit and counted under ``"MESSAGE.SIGNAL"``; the frame is still
sent / accepted, because a saturated sensor is information and a dropped frame is not. A signal
with a value table (an enum: MODE, STATE, ...) has no nearest value: outside its range it is
counted and passed on raw, and the application rejects it (the ECU: FAULT command_invalid). On receive a
value counts as outside only when it exceeds a limit by more than half a step (quantization).
``NaN`` has no nearest limit: :meth:`Codec.encode` raises ``ValueError`` for it (a sender bug).

Node code uses message and signal names only, never raw ids.

Transport frames: a message the DBC marks ``DiagRequest`` or ``DiagResponse`` (the diagnostic
ISO-TP frames) carries a PDU of ISO 15765-2, not signals: its values are ``{"DATA": bytes}``
one way and ``{"DATA": bytes, "N_PCI_TYPE": int}`` the other (the frame type, its one signal in
the DBC, for the log). Its length is any CAN FD length up to the DBC's (ISO-TP chooses it and
pads); it has no E2E (:func:`is_transport`).

Speed: each message is compiled once from the DBC into straight-line Python
(:mod:`hil.contract.codegen`: the range rule folded in, one statement per signal), instead of a
generic encode/decode per frame. cantools stays the source of truth (every constant is read from
its database, the conversions are its own) and the reference: tests/test_codec.py checks both
directions against cantools over random values for every message. A message the generator cannot
express (big-endian or float signals, multiplexing) is encoded and decoded by cantools, with the
range rule applied by a loop over its signals; ``Codec(db, compiled=False)`` takes that generic
path for every message (the reference of the tests and of ``hil bench codec``).
"""

from __future__ import annotations

import copy
import functools
import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import can
import cantools
from cantools.database import Database, Message

from hil.contract import e2e, errorframes
from hil.contract.codegen import Bound, compile_message, fits

DBC_FILE = "active_damper.dbc"
E2E_SIGNALS = ("E2E_CRC", "E2E_COUNTER")
DATA_ID_ATTRIBUTE = "E2EDataID"
#: How much earlier than its deadline a receiver looks at a message's timeout [s]: the skip test
#: and the timeout test are two float expressions that may round apart at the boundary.
_EXPIRY_MARGIN = 1e-9
#: (message, signal, label) of the frame that starts a run: BENCH_CONTROL start. A receiver
#: forgets the last counter of every other message there (ECU-E06).
RUN_START = ("BENCH_CONTROL", "COMMAND", "start")
#: A message times out when MORE than its timeout passed since its last accepted frame, by more
#: than this [s]: bench times are sums of float ticks, and a frame exactly 3 cycles after the last
#: one (2 missing at 1 ms) must not time out or not by how the sum rounded (ECU-E08).
TIMEOUT_TOLERANCE = 1e-6


def load_database(path: str | Path | None = None) -> Database:
    """Load the bench DBC: ``path``, or the one shipped in this package (package data, so a wheel
    carries it; ``dbc/active_damper.dbc`` in the repository links to it).

    The packaged one is parsed once per process and shared (every node, bench and codec of a
    process reads it, none changes it): treat it as read-only."""
    if path is not None:
        return cantools.database.load_file(str(path), strict=True)
    return _packaged_database()


@functools.cache
def _packaged_database() -> Database:
    text = resources.files("hil.contract").joinpath(DBC_FILE).read_text(encoding="utf-8")
    return cantools.database.load_string(text, database_format="dbc", strict=True)


class _Limit(NamedTuple):
    lo: float
    hi: float
    half: float           # half a quantization step
    enum: bool            # a value-table signal: outside its range counted, passed on raw


def _limits(message: Message) -> dict[str, _Limit]:
    """The limits of every signal that has both."""
    return {s.name: _Limit(s.minimum, s.maximum, abs(s.scale) / 2, bool(s.choices))
            for s in message.signals if s.minimum is not None and s.maximum is not None}


def _data_id(message: Message) -> int | None:
    attrs = message.dbc.attributes if message.dbc is not None else {}
    return int(attrs[DATA_ID_ATTRIBUTE].value) if DATA_ID_ATTRIBUTE in attrs else None


def is_protected(message: Message) -> bool:
    """True if the message carries both E2E signals where profile 11 puts them."""
    sigs = {s.name: s for s in message.signals}
    crc, cnt = sigs.get("E2E_CRC"), sigs.get("E2E_COUNTER")
    return (crc is not None and cnt is not None and (crc.start, crc.length) == (0, 8)
            and (cnt.start, cnt.length) == (8, 4) and crc.byte_order == cnt.byte_order == "little_endian")


TRANSPORT_ATTRIBUTES = ("DiagRequest", "DiagResponse")
#: The one value of a transport frame's values that a sender gives.
PDU = "DATA"
_FD_LENGTHS = frozenset((*range(0, 9), 12, 16, 20, 24, 32, 48, 64))


def is_transport(message: Message) -> bool:
    """True for a diagnostic ISO-TP frame (``DiagRequest``/``DiagResponse`` yes in the DBC)."""
    attrs = message.dbc.attributes if message.dbc is not None else {}
    return any(a in attrs and int(attrs[a].value) == 1 for a in TRANSPORT_ATTRIBUTES)


def _apply(values: dict[str, Any], counts: Counter[str], bounds: tuple[Bound, ...]) -> dict[str, Any]:
    """The range rule over ``bounds``, in place: the generic path (the generated one writes it out)."""
    for b in bounds:
        v = values.get(b.signal)
        if v is not None and (v < b.low or v > b.high):
            counts[b.key] += 1
            if not b.enum:
                values[b.signal] = b.lo if v < b.lo else b.hi
    return values


class _Spec:
    """One message as a codec uses it: its numbers, its TX counter and its three functions
    (``encode``, ``decode``, ``receive``: generated for the message, or the generic ones)."""

    def __init__(self, message: Message, data_id: int | None, compiled: bool) -> None:
        self.message = message
        self.name: str = message.name
        self.length: int = message.length
        self.frame_id: int = message.frame_id
        self.extended: bool = message.is_extended_frame
        self.fd: bool = message.is_fd
        self.data_id = data_id
        self.tx_counter = 0
        self.limits = _limits(message)
        self.signals = frozenset(s.name for s in message.signals)
        given = [s.name for s in message.signals if s.name not in E2E_SIGNALS]
        self.given = frozenset(given)             # the signals a sender gives (not E2E's)
        self._bounds: dict[float, tuple[Bound, ...]] = {}
        self.transport = is_transport(message)
        if self.transport:
            self.limits, self.given = {}, frozenset((PDU,))
            self.encode, self.decode = self._encode_pdu, self._decode_pdu
            self.receive = lambda data, counts: self._decode_pdu(data)
        elif compiled and fits(message):
            send = tuple(b for b in self.bounds(0.0) if b.signal in self.given)
            code = compile_message(message, given, send, self.bounds(1.0), self.check_keys)
            self.encode, self.decode, self.receive = code.encode, code.decode, code.receive
        else:
            self.encode, self.decode, self.receive = self._encode, self._decode, self._receive

    def bounds(self, tolerance_steps: float) -> tuple[Bound, ...]:
        """The range rule's bounds with ``tolerance_steps`` half steps, computed once."""
        found = self._bounds.get(tolerance_steps)
        if found is None:
            found = self._bounds[tolerance_steps] = tuple(
                Bound(sig, lim.lo - lim.half * tolerance_steps, lim.hi + lim.half * tolerance_steps,
                      lim.lo, lim.hi, lim.enum, f"{self.name}.{sig}")
                for sig, lim in self.limits.items())
        return found

    def check_keys(self, values: Mapping[str, Any]) -> dict[str, Any]:
        """``values`` less the E2E signals; ``ValueError`` unless that is every given signal."""
        payload = {k: v for k, v in values.items() if k not in E2E_SIGNALS}
        if payload.keys() != self.given:
            missing, unknown = self.given - set(payload), set(payload) - self.signals
            raise ValueError(f"{self.name}: missing signals {sorted(missing)}, unknown {sorted(unknown)}")
        return payload

    def _encode(self, values: Mapping[str, Any], counts: Counter[str]) -> bytearray:
        payload = self.check_keys(values)
        for sig, value in payload.items():
            if value != value:        # NaN, the one value unequal to itself
                raise ValueError(f"{self.name}.{sig} is NaN")
        _apply(payload, counts, self.bounds(0.0))
        payload.update(dict.fromkeys(self.signals - self.given, 0))
        return bytearray(self.message.encode(payload, scaling=True, padding=False, strict=False))

    def fits_length(self, n: int) -> bool:
        """True if a frame of ``n`` data bytes can be one of this message."""
        return n == self.length or (self.transport and 1 <= n <= self.length and n in _FD_LENGTHS)

    def _encode_pdu(self, values: Mapping[str, Any], counts: Counter[str]) -> bytearray:
        if values.keys() != {PDU}:
            raise ValueError(f"{self.name}: a transport frame takes {{{PDU!r}: bytes}}, "
                             f"not {sorted(values)}")
        data = bytearray(values[PDU])
        if not self.fits_length(len(data)):
            raise ValueError(f"{self.name}: {len(data)} bytes is no CAN FD length up to {self.length}")
        return data

    def _decode_pdu(self, data: bytes | bytearray) -> dict[str, Any]:
        return {PDU: bytes(data), "N_PCI_TYPE": data[0] >> 4}

    def _decode(self, data: bytes | bytearray) -> dict[str, Any] | None:
        try:
            return self.message.decode(bytes(data), decode_choices=False, scaling=True)
        except (cantools.database.DecodeError, ValueError):
            return None

    def _receive(self, data: bytes | bytearray, counts: Counter[str]) -> dict[str, Any] | None:
        values = self._decode(data)
        return None if values is None else _apply(values, counts, self.bounds(1.0))


class Codec:
    """Encode/decode by name; keeps one TX counter per message and the clamp counts."""

    def __init__(self, db: Database, data_ids: Mapping[str, int] | None = None,
                 compiled: bool = True) -> None:
        """``data_ids`` overrides the DBC's DataID of some messages (a seeded ECU defect only);
        ``compiled=False`` encodes and decodes every message through cantools (the reference)."""
        self.db = db
        self._specs: dict[str, _Spec] = {}
        for m in db.messages:
            data_id = _data_id(m) if is_protected(m) else None
            if data_id is not None and data_ids and m.name in data_ids:
                data_id = data_ids[m.name]
            self._specs[m.name] = _Spec(m, data_id, compiled)
        self._by_id = {(s.frame_id, s.extended): s for s in self._specs.values()}
        #: ``"MESSAGE.SIGNAL" -> count`` of values clamped by :meth:`encode`.
        self.out_of_range: Counter[str] = Counter()

    def fresh(self) -> Codec:
        """A codec like this one — its database, DataIDs and compiled messages — with TX counters
        of its own from 0 and no clamp counts: a codec per node in microseconds, not the
        milliseconds of compiling every message again (a test bench makes three per run)."""
        other = copy.copy(self)
        other._specs = {name: copy.copy(spec) for name, spec in self._specs.items()}
        for spec in other._specs.values():
            spec.tx_counter = 0
        other._by_id = {(s.frame_id, s.extended): s for s in other._specs.values()}
        other.out_of_range = Counter()
        return other

    @property
    def names(self) -> list[str]:
        return list(self._specs)

    def message(self, name: str) -> Message:
        return self._specs[name].message

    def cycle_time(self, name: str) -> float | None:
        """``GenMsgCycleTime`` of the message in seconds (None if not cyclic)."""
        ms = self._specs[name].message.cycle_time
        return ms / 1000.0 if ms else None

    def length_rule(self, name: str) -> Any:
        """``(n) -> bool``: True if a frame of ``n`` data bytes can be one of ``name``."""
        return self._specs[name].fits_length

    def transport(self, name: str) -> bool:
        """True if ``name`` is a diagnostic ISO-TP frame (:func:`is_transport`)."""
        return self._specs[name].transport

    def data_id(self, name: str) -> int | None:
        """The E2E DataID, or None if the message is not E2E protected."""
        return self._specs[name].data_id

    def name_of(self, msg: can.Message) -> str | None:
        spec = self._by_id.get((msg.arbitration_id, msg.is_extended_id))
        return None if spec is None else spec.name

    def clamp(self, name: str, values: dict[str, Any], counts: Counter[str],
              tolerance_steps: float = 0.0) -> dict[str, Any]:
        """Apply the range rule to a copy of ``values``, counting into ``counts``;
        ``tolerance_steps`` half steps beyond a limit are still inside."""
        return _apply(dict(values), counts, self._specs[name].bounds(tolerance_steps))

    def initial_values(self, name: str) -> dict[str, float]:
        """Zero for every signal, or the nearest limit when zero is outside its range."""
        limits = self._specs[name].limits
        return {s.name: min(max(0, limits[s.name].lo), limits[s.name].hi) if s.name in limits else 0
                for s in self._specs[name].message.signals}

    def encode(self, name: str, values: Mapping[str, float]) -> can.Message:
        """One frame of ``name``; E2E_CRC/E2E_COUNTER are filled here (given values are ignored).

        Every other signal must be given; unknown names are an error.
        """
        spec = self._specs[name]
        data = spec.encode(values, self.out_of_range)
        if spec.data_id is not None:
            e2e.protect(data, spec.data_id, spec.tx_counter)
            spec.tx_counter = (spec.tx_counter + 1) % e2e.COUNTER_MODULO
        return can.Message(arbitration_id=spec.frame_id, is_extended_id=spec.extended,
                           is_fd=spec.fd, bitrate_switch=spec.fd, data=data)

    def decode(self, msg: can.Message) -> tuple[str, dict[str, Any]] | None:
        """Raw decode, no E2E or range check: ``(name, values)``, or None if the id is unknown or
        the frame does not fit the message (wrong length, error/remote frame)."""
        spec = self._by_id.get((msg.arbitration_id, msg.is_extended_id))
        if spec is None or msg.is_error_frame or msg.is_remote_frame or not spec.fits_length(len(msg.data)):
            return None
        values = spec.decode(msg.data)
        return None if values is None else (spec.name, values)

    def receive(self, name: str, msg: can.Message, counts: Counter[str]) -> dict[str, Any] | None:
        """The values of ``msg``, a frame of ``name`` of the right length, with the receive range
        rule (half a step of tolerance) applied and counted into ``counts``; None if cantools cannot
        decode it. What :class:`Receiver` calls for a frame that passed its checks."""
        return self._specs[name].receive(msg.data, counts)


@dataclass(slots=True)
class _RxState:
    name: str
    length: int
    fits_length: Any            # (n) -> bool: the codec's length rule of the message
    data_id: int | None
    timeout: float | None       # [s], None if not cyclic
    values: dict[str, Any]
    valid: bool = False
    last_time: float | None = None
    counter: int | None = None
    resync: bool = True         # the next new frame sets the counter, no loss counted
    received: int = 0
    crc_errors: int = 0
    lost: int = 0
    repeated: int = 0
    timeouts: int = 0
    malformed: int = 0


class RxPolicy(NamedTuple):
    """What a receiver drops. The bench always uses the default; the emulated ECU's seeded
    defects (``accept_bad_crc``, ``ignore_frozen_counter``) turn a check off, counting still on."""

    drop_bad_crc: bool = True
    drop_repeated: bool = True


STRICT = RxPolicy()


class Receiver:
    """Accepts fresh, intact frames of ``names`` (like opendbc's CANParser); never raises on a bad
    frame, it counts it. The rule (docs/ecu_interface.md, ECU-E05..E09):

    - CRC fails (profile 11's check also fails a frame whose counter is 15, the value it
      reserves) → dropped, ``crc_errors``; wrong length / undecodable → dropped, ``malformed``.
    - Counter: a frame is new only if its counter advanced. The same counter as the last accepted
      frame → not new: dropped and counted (``repeated``), the receiver stays on that counter;
      ``lost`` += steps − 1 between consecutive counters otherwise. After a timeout (or at start)
      the first new frame resynchronizes, no loss counted; a frame repeating the last accepted
      counter is not new even then (a frozen counter must not get through once per timeout).
    - ``e2e_errors`` in :meth:`stats` = ``crc_errors`` + ``repeated`` + ``malformed``: every frame
      dropped by the E2E and length checks (what HEARTBEAT_*.E2E_ERRORS carries).
    - A message not received for ``timeout_cycles`` × its cycle time is invalid (``timeouts`` += 1)
      until the next accepted frame. Timeouts are checked on every update and by
      :meth:`check_timeouts`.
    - Ids not in the DBC count as ``unknown``; DBC messages not in ``names`` as ``ignored``;
      error frames as ``error_frames``, by class (:mod:`hil.contract.errorframes`).

    The checks run in that order; a frame of a message decoded by cantools (one the codec does not
    compile) that cantools cannot decode counts as ``malformed`` once it passed the E2E checks.
    """

    COUNTS = ("received", "crc_errors", "lost", "repeated", "timeouts", "malformed")

    def __init__(self, codec: Codec, names: list[str], timeout_cycles: float = 3,
                 policy: RxPolicy = STRICT) -> None:
        self.codec = codec
        self.policy = policy
        self._state: dict[str, _RxState] = {}
        self._by_id: dict[tuple[int, bool], _RxState] = {}
        for n in names:
            m, cycle = codec.message(n), codec.cycle_time(n)
            st = _RxState(n, m.length, codec.length_rule(n), codec.data_id(n),
                          timeout_cycles * cycle if cycle else None, codec.initial_values(n))
            self._state[n] = self._by_id[(m.frame_id, m.is_extended_frame)] = st
        self.unknown = 0
        self.ignored = 0
        self.error_frames: Counter[str] = Counter()
        self.out_of_range: Counter[str] = Counter()
        self._start = None          # RUN_START's raw value, when this receiver takes that message
        if RUN_START[0] in self._state:
            choices = codec.message(RUN_START[0]).get_signal_by_name(RUN_START[1]).choices
            self._start = next(int(v) for v, lab in choices.items() if str(lab) == RUN_START[2])
        # No message can time out before this (a little early, never late): an update skips the
        # loop over every message until then.
        self._next_expiry = math.inf

    def update(self, msg: can.Message, now: float) -> str | None:
        """Offer one received frame; returns its message name if it was accepted."""
        if now >= self._next_expiry:
            self.check_timeouts(now)
        if msg.is_error_frame:          # the bus's, not a message's: counted by class
            errorframes.count(self.error_frames, msg)
            return None
        st = self._by_id.get((msg.arbitration_id, msg.is_extended_id))
        if st is None:
            if self.codec.name_of(msg) is None:
                self.unknown += 1
            else:
                self.ignored += 1
            return None
        data = msg.data
        if (len(data) != st.length and not st.fits_length(len(data))) or msg.is_error_frame \
                or msg.is_remote_frame:
            st.malformed += 1
            return None
        data_id = st.data_id
        if data_id is not None:
            if not e2e.check(data, data_id):
                st.crc_errors += 1
                if self.policy.drop_bad_crc:
                    return None
            count = e2e.counter(data)
            step = None if st.counter is None else e2e.counter_delta(st.counter, count)
            if step == 0:
                st.repeated += 1
                if self.policy.drop_repeated:
                    return None
        values = self.codec.receive(st.name, msg, self.out_of_range)
        if values is None:
            st.malformed += 1
            return None
        if data_id is not None:
            if not st.resync and step > 1:      # (no resync: there is a counter, so a step)
                st.lost += step - 1
            st.counter, st.resync = count, False
        st.values, st.valid, st.last_time = values, True, now
        st.received += 1
        if st.name == RUN_START[0] and values.get(RUN_START[1]) == self._start:
            self._restart(st)
        expiry = None if st.timeout is None else now + st.timeout + TIMEOUT_TOLERANCE - _EXPIRY_MARGIN
        if expiry is not None and expiry < self._next_expiry:
            self._next_expiry = expiry
        return st.name

    def _restart(self, start: _RxState) -> None:
        """A new run begins (BENCH_CONTROL start, ECU-E06): every other message forgets its last
        counter, so that its first frame of the run is new whatever its counter (the senders of
        a new run start theirs afresh); the counts since power-up stay."""
        for st in self._state.values():
            if st is not start:
                st.counter, st.resync = None, True

    def check_timeouts(self, now: float) -> list[str]:
        """Mark messages invalid that are overdue at ``now``; returns the ones that just timed out."""
        expired = []
        next_expiry = math.inf
        for name, st in self._state.items():
            limit = st.timeout
            if not st.valid or limit is None:
                continue
            if now - st.last_time > limit + TIMEOUT_TOLERANCE:
                st.valid, st.resync = False, True
                st.timeouts += 1
                expired.append(name)
            else:
                next_expiry = min(next_expiry, st.last_time + limit + TIMEOUT_TOLERANCE - _EXPIRY_MARGIN)
        self._next_expiry = next_expiry
        return expired

    def valid(self, name: str) -> bool:
        return self._state[name].valid

    def values(self, name: str) -> dict[str, Any]:
        """Last accepted values (initial values: 0 clamped into range, before the first frame)."""
        return dict(self._state[name].values)

    def last_time(self, name: str) -> float | None:
        return self._state[name].last_time

    def stats(self) -> dict[str, Any]:
        """Totals of every count, plus ``per_message`` and ``out_of_range`` by ``MESSAGE.SIGNAL``."""
        per = {n: {k: getattr(st, k) for k in self.COUNTS} for n, st in self._state.items()}
        totals = {k: sum(p[k] for p in per.values()) for k in self.COUNTS}
        totals["e2e_errors"] = totals["crc_errors"] + totals["repeated"] + totals["malformed"]
        return {**totals, "out_of_range": sum(self.out_of_range.values()), "unknown": self.unknown,
                "ignored": self.ignored, "error_frames": dict(self.error_frames), "per_message": per,
                "out_of_range_signals": dict(self.out_of_range)}
