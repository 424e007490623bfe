"""The ECU's diagnostic interface as data: services' timing, sessions, security, data identifiers,
routines and DTCs, read from ``diagnostics.yaml`` (package data beside the DBC).

One reader for the file; the emulated ECU's UDS server (:mod:`firmware_sim.uds`), the bench's
tester (:mod:`hil.diag`) and the ICD's generated tables (:mod:`hil.contract.diag_icd`) all take
it from here. Why a file of the project's own and not ODX: the interface is one ECU with eleven
DIDs, one routine and nine DTCs; an ODX (ASAM MCD-2D) database of it is thousands of lines of XML
that nobody here edits by hand, and every consumer would still need the bench's own view of it
(field scales, the fault each DTC mirrors). The YAML is read in one place, validated here, and
the ICD tables are generated from it, so the two cannot drift; an ODX export could be generated
from it the same way if a commercial tester needs one.

Each DID's value codec is a :class:`udsoncan.DidCodec` (:class:`FieldCodec`): the server encodes
with it and udsoncan's client decodes with it, both from this one description.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass
from importlib import resources
from typing import Any

import udsoncan
import yaml

DESCRIPTION_FILE = "diagnostics.yaml"
MASK32 = 0xFFFFFFFF


class DescriptionError(ValueError):
    """The description file is not a valid diagnostic interface."""


class FieldCodec(udsoncan.DidCodec):
    """A DID's value: a big-endian struct of named fields (physical = raw x ``scale``), or an
    ASCII string of fixed length (``"ascii N"``, right-padded with spaces). Decodes to a dict of
    fields (``{"value": x}`` for a single unnamed field, ``{"text": s}`` for ASCII)."""

    def __init__(self, spec: str, fields: tuple[str, ...] = (),
                 scale: float | tuple[float | None, ...] | None = None) -> None:
        self.spec = spec
        if spec.startswith("ascii "):
            self.ascii_len: int | None = int(spec.split()[1])
            self.fields: tuple[str, ...] = ("text",)
            super().__init__(None)
        else:
            self.ascii_len = None
            n = len(struct.unpack(spec, bytes(struct.calcsize(spec))))
            self.fields = fields or (("value",) if n == 1 else tuple(f"f{i}" for i in range(n)))
            if len(self.fields) != n:
                raise DescriptionError(f"codec {spec!r} has {n} fields, named {list(self.fields)}")
            super().__init__(spec)
        # one scale per field (None: the raw value)
        self.scales = tuple(scale) if isinstance(scale, (tuple, list)) else (scale,) * len(self.fields)
        if len(self.scales) != len(self.fields):
            raise DescriptionError(f"codec {spec!r}: {len(self.scales)} scales for {len(self.fields)} fields")

    def encode(self, *did_value: Any) -> bytes:
        """``encode(values)``: a dict of the fields (physical units), or the one value / text."""
        value = did_value[0] if len(did_value) == 1 else did_value
        if self.ascii_len is not None:
            text = value["text"] if isinstance(value, dict) else str(value)
            raw = text.encode("ascii")
            if len(raw) > self.ascii_len:
                raise ValueError(f"{text!r} is longer than {self.ascii_len} characters")
            return raw.ljust(self.ascii_len, b" ")
        if not isinstance(value, dict):
            value = dict(zip(self.fields, value if isinstance(value, tuple) else (value,), strict=True))
        raw = [value[f] if k is None else round(value[f] / k) for f, k in zip(self.fields, self.scales,
                                                                             strict=True)]
        if not self.packstr.endswith("f"):
            raw = [int(round(r)) for r in raw]
        return struct.pack(self.packstr, *raw)

    def decode(self, did_payload: bytes) -> dict[str, Any]:
        if self.ascii_len is not None:
            if len(did_payload) != self.ascii_len:
                raise ValueError(f"expected {self.ascii_len} bytes, got {len(did_payload)}")
            return {"text": did_payload.decode("ascii", errors="replace").rstrip(" \x00")}
        raw = struct.unpack(self.packstr, did_payload)
        return {f: (r if k is None else r * k) for f, r, k in zip(self.fields, raw, self.scales,
                                                                  strict=True)}

    def __len__(self) -> int:
        return self.ascii_len if self.ascii_len is not None else struct.calcsize(self.packstr)


@dataclass(frozen=True)
class Did:
    id: int
    name: str
    codec: FieldCodec
    meaning: str
    unit: str = ""
    write_session: str | None = None     # None: read only
    write_security: int = 0
    ranges: tuple[tuple[float, float], ...] = ()

    @property
    def writable(self) -> bool:
        return self.write_session is not None


@dataclass(frozen=True)
class Service:
    id: int
    name: str
    sessions: tuple[str, ...]
    subfunctions: tuple[int, ...]
    nrcs: tuple[int, ...]


@dataclass(frozen=True)
class Routine:
    id: int
    name: str
    session: str
    security: int
    steps: tuple[float, ...]
    step_time: float
    tolerance: float
    result: FieldCodec
    meaning: str

    @property
    def duration(self) -> float:
        return len(self.steps) * self.step_time


@dataclass(frozen=True)
class DtcSpec:
    code: int            # 3 bytes, ISO 14229-1 DTC format
    name: str            # the fault it mirrors
    meaning: str

    @property
    def label(self) -> str:
        """The SAE J2012 text of the code with its failure type: ``C1001-87``."""
        letter = "PCBU"[self.code >> 22]
        return f"{letter}{(self.code >> 20) & 0x3}{(self.code >> 8) & 0xFFF:03X}-{self.code & 0xFF:02X}"


@dataclass(frozen=True)
class Description:
    version: str
    request_physical: str
    request_functional: str
    response: str
    frame_length: int
    padding: int
    stmin_ms: int
    block_size: int
    p2: float
    p2_star: float
    s3: float
    pending_every: float
    sessions: dict[str, int]
    security_level: int
    seed_bytes: int
    key_xor: int
    key_rotate: int
    key_add: int
    max_attempts: int
    security_delay: float
    init_time: float
    services: dict[int, Service]
    part_number: str
    serial: str
    dids: dict[int, Did]
    routines: dict[int, Routine]
    dtc_availability: int
    confirm_periods: int
    e2e_error_threshold: int
    tracking_tolerance: float
    tracking_periods: int
    dtcs: tuple[DtcSpec, ...]
    snapshot_record: int
    snapshot_dids: tuple[int, ...]
    extended_record: int
    extended_codec: FieldCodec

    def did(self, name: str) -> Did:
        """The DID named ``name``; ``KeyError`` if there is none."""
        for d in self.dids.values():
            if d.name == name:
                return d
        raise KeyError(f"no DID {name!r}; known: {', '.join(d.name for d in self.dids.values())}")

    def routine(self, name: str) -> Routine:
        for r in self.routines.values():
            if r.name == name:
                return r
        raise KeyError(f"no routine {name!r}; known: {', '.join(r.name for r in self.routines.values())}")

    def dtc(self, name: str) -> DtcSpec:
        for d in self.dtcs:
            if d.name == name:
                return d
        raise KeyError(f"no DTC for {name!r}; known: {', '.join(d.name for d in self.dtcs)}")

    def session_name(self, value: int) -> str:
        return next((k for k, v in self.sessions.items() if v == value), f"0x{value:02X}")

    def key(self, seed: int) -> int:
        """The SecurityAccess key of ``seed``: rotl32(seed ^ key_xor, key_rotate) ^ key_add."""
        x = (seed ^ self.key_xor) & MASK32
        r = self.key_rotate % 32
        x = ((x << r) | (x >> (32 - r))) & MASK32 if r else x
        return (x ^ self.key_add) & MASK32

    def did_codecs(self) -> dict[int, FieldCodec]:
        """``{did: codec}``: udsoncan's client configuration ``data_identifiers``."""
        return {d.id: d.codec for d in self.dids.values()}


def _int(v: Any, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise DescriptionError(f"{what}: expected an integer, got {v!r}")
    return v


def parse(doc: dict[str, Any]) -> Description:
    """The description of a parsed YAML document; :class:`DescriptionError` when it is not one."""
    try:
        a, t, sec = doc["addressing"], doc["timing"], doc["security"]
        dids = {}
        for d in doc["dids"]:
            did_id = _int(d["id"], "dids.id")
            if did_id in dids or not 0 <= did_id <= 0xFFFF:
                raise DescriptionError(f"DID 0x{did_id:04X}: duplicate or not 16 bits")
            w = d.get("write")
            dids[did_id] = Did(did_id, d["name"], FieldCodec(d["codec"], tuple(d.get("fields", ())),
                                                             d.get("scale")),
                               d["meaning"], d.get("unit", ""), None if w is None else w["session"],
                               0 if w is None else int(w.get("security", 0)),
                               tuple((float(lo), float(hi)) for lo, hi in d.get("ranges", ())))
        routines = {}
        for r in doc["routines"]:
            routines[_int(r["id"], "routines.id")] = Routine(
                r["id"], r["name"], r["session"], int(r.get("security", 0)),
                tuple(float(s) for s in r["steps"]), float(r["step_time"]), float(r["tolerance"]),
                FieldCodec(r["result_codec"], ("status", "steps_done", "worst_error"),
                           tuple(r["result_scales"])), r["meaning"])
        dtcs = tuple(DtcSpec(_int(d["code"], "dtcs.code"), d["name"], d["meaning"])
                     for d in doc["dtcs"])
        desc = Description(
            str(doc["version"]), a["request_physical"], a["request_functional"], a["response"],
            int(a["frame_length"]), int(a["padding"]), int(a["stmin_ms"]), int(a["block_size"]),
            float(t["p2"]), float(t["p2_star"]), float(t["s3"]), float(t["pending_every"]),
            {k: _int(v, f"sessions.{k}") for k, v in doc["sessions"].items()},
            int(sec["level"]), int(sec["seed_bytes"]), int(sec["key_xor"]), int(sec["key_rotate"]),
            int(sec["key_add"]), int(sec["max_attempts"]), float(sec["delay"]),
            float(doc["ecu_reset"]["init_time"]),
            {_int(x["id"], "services.id"): Service(x["id"], x["name"], tuple(x["sessions"]),
                                                  tuple(x.get("subfunctions", ())), tuple(x["nrcs"]))
             for x in doc["services"]},
            doc["identification"]["part_number"],
            doc["identification"]["serial"], dids, routines, int(doc["dtc_status_availability"]),
            int(doc["confirm_periods"]), int(doc["e2e_error_threshold"]),
            float(doc["tracking_tolerance"]), int(doc["tracking_periods"]), dtcs,
            int(doc["snapshot"]["record"]), tuple(int(x) for x in doc["snapshot"]["dids"]),
            int(doc["extended_data"]["record"]), FieldCodec(doc["extended_data"]["codec"],
                                                           ("occurrences",)))
    except (KeyError, TypeError) as exc:
        raise DescriptionError(f"{DESCRIPTION_FILE}: missing or malformed entry {exc}") from None
    _validate(desc)
    return desc


def _validate(d: Description) -> None:
    if not {"default", "extended"} <= set(d.sessions):
        raise DescriptionError("sessions: default and extended are required")
    if not 0 < d.p2 < d.p2_star or d.pending_every >= d.p2_star:
        raise DescriptionError("timing: 0 < p2 < p2_star and pending_every < p2_star")
    if not d.p2 * 1000 <= 0xFFFF or not d.p2_star * 100 <= 0xFFFF:
        raise DescriptionError("timing: p2 and p2_star must fit the session response (ms, 10 ms)")
    codes = [x.code for x in d.dtcs]
    if len(set(codes)) != len(codes) or any(not 0 < c < 1 << 24 for c in codes):
        raise DescriptionError("dtcs: codes must be unique 3-byte values")
    for did in d.snapshot_dids:
        if did not in d.dids:
            raise DescriptionError(f"snapshot: DID 0x{did:04X} is not described")
    for service in d.services.values():
        if not set(service.sessions) <= set(d.sessions):
            raise DescriptionError(f"{service.name}: unknown session in {list(service.sessions)}")
    for x in list(d.dids.values()) + list(d.routines.values()):
        session = x.write_session if isinstance(x, Did) else x.session
        if session is not None and session not in d.sessions:
            raise DescriptionError(f"{x.name}: unknown session {session!r}")


@functools.cache
def load_description() -> Description:
    """The packaged description, parsed once per process (read-only)."""
    text = resources.files("hil.contract").joinpath(DESCRIPTION_FILE).read_text(encoding="utf-8")
    return parse(yaml.safe_load(text))
