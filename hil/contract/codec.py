"""The DBC as the data model: encode and decode frames by message name, E2E protection included.

Range rule (one for both directions): every signal has ``[minimum, maximum]`` in the DBC. A value
outside is replaced by the nearest limit and counted under ``"MESSAGE.SIGNAL"``; the frame is still
sent / accepted, because a saturated sensor is information and a dropped frame is not. A signal
with a value table (an enum: MODE, STATE, ...) has no nearest value: outside its range it is
counted and passed on raw, and the application rejects it (the ECU: FAULT command_invalid). On receive a
value counts as outside only when it exceeds a limit by more than half a step (quantization).
``NaN`` has no nearest limit: :meth:`Codec.encode` raises ``ValueError`` for it (a sender bug).

Node code uses message and signal names only, never raw ids.

Speed: each message's layout is compiled once from the DBC into a :class:`Layout` (bit position,
mask, sign and cantools' own conversion of every signal), so a frame is one ``int.from_bytes``
and a shift and mask per signal, instead of cantools' generic per-frame encode/decode. cantools
stays the source of truth (the layout is read from its database, values go through its
conversions) and the reference: tests/test_codec.py checks both directions against cantools
over random values for every message. A message the layout cannot express (big-endian or float
signals, multiplexing) is encoded and decoded by cantools itself.
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import can
import cantools
from cantools.database import Database, Message
from cantools.database.conversion import IdentityConversion, LinearConversion

from hil.contract import e2e

DBC_FILE = "active_damper.dbc"
E2E_SIGNALS = ("E2E_CRC", "E2E_COUNTER")
DATA_ID_ATTRIBUTE = "E2EDataID"
#: How much earlier than its deadline a receiver looks at a message's timeout [s]: the skip test
#: and the timeout test are two float expressions that may round apart at the boundary.
_EXPIRY_MARGIN = 1e-9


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


class Layout:
    """One message's signals as shifts and masks over the frame read as a little-endian integer.

    Each signal is ``(name, start, mask, sign bit or 0, scale, offset, kind)``; ``kind`` says which
    of cantools' conversions it is, whose arithmetic is repeated here operation for operation
    (identity: the raw value; linear: ``raw * scale + offset`` and ``round((v - offset) / scale)``);
    any other conversion is called through cantools' own ``numeric_scaled_to_raw``.
    """

    def __init__(self, message: Message) -> None:
        self.length = message.length
        self.fields = tuple(
            (s.name, s.start, (1 << s.length) - 1, (1 << (s.length - 1)) if s.is_signed else 0,
             s.conversion.scale, s.conversion.offset, self._kind(s.conversion))
            for s in message.signals)
        self._to_raw = {s.name: s.conversion.numeric_scaled_to_raw for s in message.signals}

    @staticmethod
    def _kind(conversion: Any) -> str:
        if isinstance(conversion, IdentityConversion):
            return "identity"
        return "linear" if isinstance(conversion, LinearConversion) else "other"

    @staticmethod
    def fits(message: Message) -> bool:
        """True if every signal is a little-endian integer of a plain (not multiplexed) message."""
        return not message.is_multiplexed() and all(
            s.byte_order == "little_endian" and not s.is_float and s.multiplexer_ids is None
            for s in message.signals)

    def encode(self, values: dict[str, float]) -> bytearray:
        raw = 0
        for name, start, mask, _, scale, offset, kind in self.fields:
            v = values[name]
            if kind == "identity":
                r = round(v)
            elif kind == "linear":
                r = round((v - offset) / scale)
            else:
                r = self._to_raw[name](v)
            raw |= (r & mask) << start
        return bytearray(raw.to_bytes(self.length, "little"))

    def decode(self, data: bytes | bytearray) -> dict[str, Any]:
        raw = int.from_bytes(data, "little")
        out = {}
        for name, start, mask, sign, scale, offset, kind in self.fields:
            v = (raw >> start) & mask
            if v & sign:
                v -= sign << 1
            out[name] = v if kind == "identity" else v * scale + offset
        return out


@dataclass
class _Spec:
    message: Message
    data_id: int | None
    limits: dict[str, _Limit]
    signals: frozenset[str] = field(init=False)
    given: frozenset[str] = field(init=False)     # the signals a sender gives (not E2E's)
    layout: Layout | None = field(init=False)

    _bounds: dict[float, tuple[_Bound, ...]] = field(init=False)

    def __post_init__(self) -> None:
        self.signals = frozenset(s.name for s in self.message.signals)
        self.given = self.signals - set(E2E_SIGNALS)
        self.layout = Layout(self.message) if Layout.fits(self.message) else None
        self._bounds = {}

    def bounds(self, tolerance_steps: float) -> tuple[_Bound, ...]:
        """The range rule's bounds with ``tolerance_steps`` half steps, computed once."""
        found = self._bounds.get(tolerance_steps)
        if found is None:
            found = self._bounds[tolerance_steps] = tuple(
                _Bound(sig, lim.lo - lim.half * tolerance_steps, lim.hi + lim.half * tolerance_steps,
                       lim, f"{self.message.name}.{sig}")
                for sig, lim in self.limits.items())
        return found


class _Bound(NamedTuple):
    signal: str
    low: float            # a value below is outside (the limit less the tolerance)
    high: float
    limit: _Limit
    key: str              # "MESSAGE.SIGNAL", the count's name


class Codec:
    """Encode/decode by name; keeps one TX counter per message and the clamp counts."""

    def __init__(self, db: Database, data_ids: Mapping[str, int] | None = None) -> None:
        """``data_ids`` overrides the DBC's DataID of some messages (a seeded ECU defect only)."""
        self.db = db
        self._specs: dict[str, _Spec] = {}
        for m in db.messages:
            data_id = _data_id(m) if is_protected(m) else None
            if data_id is not None and data_ids and m.name in data_ids:
                data_id = data_ids[m.name]
            self._specs[m.name] = _Spec(m, data_id, _limits(m))
        self._by_id = {(m.frame_id, m.is_extended_frame): m.name for m in db.messages}
        self._tx_counter: Counter[str] = Counter()
        #: ``"MESSAGE.SIGNAL" -> count`` of values clamped by :meth:`encode`.
        self.out_of_range: Counter[str] = Counter()

    @property
    def names(self) -> list[str]:
        return list(self._specs)

    def message(self, name: str) -> Message:
        return self._specs[name].message

    def cycle_time(self, name: str) -> float | None:
        """``GenMsgCycleTime`` of the message in seconds (None if not cyclic)."""
        ms = self._specs[name].message.cycle_time
        return ms / 1000.0 if ms else None

    def data_id(self, name: str) -> int | None:
        """The E2E DataID, or None if the message is not E2E protected."""
        return self._specs[name].data_id

    def name_of(self, msg: can.Message) -> str | None:
        return self._by_id.get((msg.arbitration_id, msg.is_extended_id))

    def clamp(self, name: str, values: dict[str, Any], counts: Counter[str],
              tolerance_steps: float = 0.0) -> dict[str, Any]:
        """Apply the range rule to a copy of ``values``, counting into ``counts``;
        ``tolerance_steps`` half steps beyond a limit are still inside."""
        return self._clamp_in_place(name, dict(values), counts, tolerance_steps)

    def _clamp_in_place(self, name: str, values: dict[str, Any], counts: Counter[str],
                        tolerance_steps: float) -> dict[str, Any]:
        for sig, low, high, limit, key in self._specs[name].bounds(tolerance_steps):
            v = values.get(sig)
            if v is not None and (v < low or v > high):
                counts[key] += 1
                if not limit.enum:
                    values[sig] = limit.lo if v < limit.lo else limit.hi
        return values

    def initial_values(self, name: str) -> dict[str, float]:
        """Zero for every signal, or the nearest limit when zero is outside its range."""
        limits = self._specs[name].limits
        return {s.name: min(max(0, limits[s.name][0]), limits[s.name][1]) if s.name in limits else 0
                for s in self._specs[name].message.signals}

    def encode(self, name: str, values: dict[str, float]) -> can.Message:
        """One frame of ``name``; E2E_CRC/E2E_COUNTER are filled here (given values are ignored).

        Every other signal must be given; unknown names are an error.
        """
        spec = self._specs[name]
        payload = {k: v for k, v in values.items() if k not in E2E_SIGNALS}
        if payload.keys() != spec.given:
            missing, unknown = spec.given - set(payload), set(payload) - spec.signals
            raise ValueError(f"{name}: missing signals {sorted(missing)}, unknown {sorted(unknown)}")
        for sig, value in payload.items():
            if value != value:        # NaN, the one value unequal to itself
                raise ValueError(f"{name}.{sig} is NaN")
        payload = self._clamp_in_place(name, payload, self.out_of_range, 0.0)
        if spec.data_id is not None:
            for sig in E2E_SIGNALS:
                payload[sig] = 0
        data = (spec.layout.encode(payload) if spec.layout is not None else
                bytearray(spec.message.encode(payload, scaling=True, padding=False, strict=False)))
        if spec.data_id is not None:
            e2e.protect(data, spec.data_id, self._tx_counter[name])
            self._tx_counter[name] = (self._tx_counter[name] + 1) % e2e.COUNTER_MODULO
        return can.Message(arbitration_id=spec.message.frame_id,
                           is_extended_id=spec.message.is_extended_frame,
                           is_fd=spec.message.is_fd, bitrate_switch=spec.message.is_fd,
                           data=data)

    def decode(self, msg: can.Message) -> tuple[str, dict[str, Any]] | None:
        """Raw decode, no E2E or range check: ``(name, values)``, or None if the id is unknown or
        the frame does not fit the message (wrong length, error/remote frame)."""
        name = self.name_of(msg)
        if name is None or msg.is_error_frame or msg.is_remote_frame:
            return None
        spec = self._specs[name]
        if len(msg.data) != spec.message.length:
            return None
        if spec.layout is not None:
            return name, spec.layout.decode(msg.data)
        try:
            return name, spec.message.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except (cantools.database.DecodeError, ValueError):
            return None


@dataclass
class _RxState:
    values: dict[str, Any]
    valid: bool = False
    last_time: float | None = None
    counter: int | None = None
    resync: bool = True         # the next new frame sets the counter, no loss counted
    stats: Counter[str] = field(default_factory=Counter)


class RxPolicy(NamedTuple):
    """What a receiver drops. The bench always uses the default; the emulated ECU's seeded
    defects (``accept_bad_crc``, ``ignore_frozen_counter``) turn a check off, counting still on."""

    drop_bad_crc: bool = True
    drop_repeated: bool = True


STRICT = RxPolicy()


class Receiver:
    """Accepts fresh, intact frames of ``names`` (like opendbc's CANParser); never raises on a bad
    frame, it counts it. The rule (docs/ecu_interface.md, ECU-E05..E09):

    - CRC fails → dropped, ``crc_errors``; wrong length / undecodable → dropped, ``malformed``.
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
    - Ids not in the DBC count as ``unknown``; DBC messages not in ``names`` as ``ignored``.
    """

    COUNTS = ("received", "crc_errors", "lost", "repeated", "timeouts", "malformed")

    def __init__(self, codec: Codec, names: list[str], timeout_cycles: float = 3,
                 policy: RxPolicy = STRICT) -> None:
        self.codec = codec
        self.policy = policy
        self._state = {n: _RxState(codec.initial_values(n)) for n in names}
        self._timeout = {n: (timeout_cycles * c if (c := codec.cycle_time(n)) else None) for n in names}
        self.unknown = 0
        self.ignored = 0
        self.out_of_range: Counter[str] = Counter()
        # No message can time out before this (a little early, never late): an update skips the
        # loop over every message until then.
        self._next_expiry = math.inf

    def update(self, msg: can.Message, now: float) -> str | None:
        """Offer one received frame; returns its message name if it was accepted."""
        if now >= self._next_expiry:
            self.check_timeouts(now)
        codec = self.codec
        name = codec.name_of(msg)
        if name is None:
            self.unknown += 1
            return None
        st = self._state.get(name)
        if st is None:
            self.ignored += 1
            return None
        decoded = codec.decode(msg)      # (a codec may extend it: hil.studies.mil's exact one)
        if decoded is None:
            st.stats["malformed"] += 1
            return None
        data_id = codec.data_id(name)
        if data_id is not None:
            if not e2e.check(msg.data, data_id):
                st.stats["crc_errors"] += 1
                if self.policy.drop_bad_crc:
                    return None
            count = e2e.counter(msg.data)
            if st.counter is not None:
                step = e2e.counter_delta(st.counter, count)
                if step == 0:
                    st.stats["repeated"] += 1
                    if self.policy.drop_repeated:
                        return None
                if not st.resync:
                    st.stats["lost"] += max(step - 1, 0)
            st.counter, st.resync = count, False
        st.values = codec._clamp_in_place(name, decoded[1], self.out_of_range, 1.0)
        st.valid, st.last_time = True, now
        st.stats["received"] += 1
        limit = self._timeout[name]
        if limit is not None:
            self._next_expiry = min(self._next_expiry, now + limit - _EXPIRY_MARGIN)
        return name

    def check_timeouts(self, now: float) -> list[str]:
        """Mark messages invalid that are overdue at ``now``; returns the ones that just timed out."""
        expired = []
        next_expiry = math.inf
        for name, st in self._state.items():
            limit = self._timeout[name]
            if not st.valid or limit is None:
                continue
            if now - st.last_time > limit:
                st.valid, st.resync = False, True
                st.stats["timeouts"] += 1
                expired.append(name)
            else:
                next_expiry = min(next_expiry, st.last_time + limit - _EXPIRY_MARGIN)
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
        per = {n: {k: st.stats[k] for k in self.COUNTS} for n, st in self._state.items()}
        totals = {k: sum(p[k] for p in per.values()) for k in self.COUNTS}
        totals["e2e_errors"] = totals["crc_errors"] + totals["repeated"] + totals["malformed"]
        return {**totals, "out_of_range": sum(self.out_of_range.values()), "unknown": self.unknown,
                "ignored": self.ignored, "per_message": per,
                "out_of_range_signals": dict(self.out_of_range)}
