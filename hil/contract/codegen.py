"""One message's encoder and decoders, generated from the DBC as Python source and compiled once.

:func:`compile_message` writes a function per direction with one straight-line statement per
signal: the signal's start bit, mask, sign bit, scale, offset and range limits, read from
cantools' database, are written into the source as constants, and the source is compiled with
:func:`compile` once (as :mod:`dataclasses` and :func:`collections.namedtuple` do), so a frame
costs no loop over signals, no per-signal lookup and no dispatch on a conversion's kind.

The arithmetic is cantools' own, operation for operation: an identity conversion is ``round(v)``
one way and the raw integer the other, a linear one ``round((v - offset) / scale)`` and
``raw * scale + offset`` (a value table wraps one of these: cantools' ``BaseConversion.factory``
rebuilds it); any other conversion is called through its public ``numeric_scaled_to_raw`` /
``raw_to_scaled``. tests/test_codec.py checks every message against cantools in both directions.

The range rule (see :mod:`hil.contract.codec`) is folded in as :class:`Bound` constants: a value
below ``low`` becomes ``lo`` and is counted, above ``high`` becomes ``hi`` (an enum is counted
and left raw). On receive, a bound the signal's raw range cannot reach is left out (the decoded
value is monotonic in the raw integer, so its extremes are those of the raw range).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache
from types import CodeType
from typing import Any, NamedTuple

from cantools.database import Message
from cantools.database.conversion import BaseConversion, IdentityConversion, LinearConversion

Values = Mapping[str, Any]


class Bound(NamedTuple):
    """The range rule of one signal in one direction."""

    signal: str
    low: float            # a value below is outside (the DBC minimum less the tolerance)
    high: float
    lo: float             # the DBC limits: what an outside value becomes
    hi: float
    enum: bool            # a value-table signal: counted, passed on raw
    key: str              # "MESSAGE.SIGNAL", the count's name


class CompiledMessage(NamedTuple):
    """The generated functions of one message."""

    #: ``encode(values, counts) -> bytearray``: every given signal (not E2E's, which stay 0) with
    #: the send range rule applied and counted into ``counts``. ``ValueError`` for a NaN;
    #: ``KeyError`` when a given signal is missing, ``ValueError`` from ``check_keys`` for any
    #: other set of names.
    encode: Callable[[Values, Counter[str]], bytearray]
    #: ``decode(data) -> dict``: every signal, no range rule.
    decode: Callable[[bytes | bytearray], dict[str, Any]]
    #: ``receive(data, counts) -> dict``: every signal, the receive range rule applied and counted.
    receive: Callable[[bytes | bytearray, Counter[str]], dict[str, Any]]


def fits(message: Message) -> bool:
    """True if every signal is a little-endian integer of a plain (not multiplexed) message."""
    return not message.is_multiplexed() and all(
        s.byte_order == "little_endian" and not s.is_float and s.multiplexer_ids is None
        for s in message.signals)


def compile_message(message: Message, given: Sequence[str], send: Sequence[Bound],
                    receive: Sequence[Bound],
                    check_keys: Callable[[Values], dict[str, Any]]) -> CompiledMessage:
    """Generate and compile the functions of ``message`` (one that :func:`fits`).

    ``given``: the signals a sender gives, in the order of ``message.signals`` (the others are
    encoded as 0); ``send`` / ``receive``: the range rule of each direction; ``check_keys``: called
    with the values when their number differs from ``len(given)``, returns them restricted to
    ``given`` or raises.
    """
    gen = _Source(message)
    gen.namespace["check_keys"] = check_keys
    names = frozenset(given)
    gen.namespace["nan_error"] = lambda values: ValueError(
        f"{message.name}.{next(k for k, v in values.items() if k in names and v != v)} is NaN")
    source = "\n".join([gen.encoder(given, send), gen.decoder("decode", ()),
                        gen.decoder("receive", receive)])
    exec(_compiled(source, f"<codec of {message.name}>"), gen.namespace)  # noqa: S102 - our own source, built from the DBC's numbers
    ns = gen.namespace
    return CompiledMessage(ns["encode"], ns["decode"], ns["receive"])


@lru_cache(maxsize=256)
def _compiled(source: str, filename: str) -> CodeType:
    """``source`` compiled once per process: every codec of one database writes the same source
    for a message (what is not a plain number is bound by name in each codec's own namespace), and
    a process makes many codecs (each node, observer and bench of a test session); compiling it
    was most of a codec's construction."""
    return compile(source, filename, "exec")


class _Field(NamedTuple):
    """A signal as the generated code sees it."""

    var: str               # its local variable
    name: str
    start: int
    mask: int
    sign: int              # the sign bit, 0 if unsigned
    conversion: BaseConversion   # the numeric one (a value table's unwrapped)


class _Source:
    """Writes the source of one message's functions; constants that are not plain numbers are
    bound in :attr:`namespace` instead of written out."""

    def __init__(self, message: Message) -> None:
        self.message = message
        self.namespace: dict[str, Any] = {}
        self.fields = {s.name: _Field(f"v{i}", s.name, s.start, (1 << s.length) - 1,
                                      1 << (s.length - 1) if s.is_signed else 0,
                                      _numeric(s.conversion))
                       for i, s in enumerate(message.signals)}

    def const(self, x: Any) -> str:
        if type(x) in (int, float) and math.isfinite(x):
            return repr(x)
        name = f"c{len(self.namespace)}"
        self.namespace[name] = x
        return name

    def call(self, fn: Callable[..., Any], arg: str) -> str:
        name = f"f{len(self.namespace)}"
        self.namespace[name] = fn
        return f"{name}({arg})"

    # -- send

    def encoder(self, given: Sequence[str], bounds: Sequence[Bound]) -> str:
        fields = [self.fields[n] for n in given]
        lines = ["def encode(values, counts):",
                 f"    if len(values) != {len(fields)}:",
                 "        values = check_keys(values)"]
        if fields:
            lines += ["    try:"] + [f"        {f.var} = values[{f.name!r}]" for f in fields]
            lines += ["    except KeyError:", "        check_keys(values)", "        raise"]
            lines.append(f"    if {' or '.join(f'{f.var} != {f.var}' for f in fields)}:")
            lines.append("        raise nan_error(values)")
        for b in bounds:
            lines += self._range(b, self.fields[b.signal].var)
        packed = [f"({self._to_raw(f)} & {f.mask:#x}) << {f.start}" for f in fields]
        lines.append(f"    raw = {' | '.join(packed) or '0'}")
        lines.append(f"    return bytearray(raw.to_bytes({self.message.length}, 'little'))")
        return "\n".join(lines) + "\n"

    def _to_raw(self, f: _Field) -> str:
        conv = f.conversion
        if _plain(conv, IdentityConversion):
            return f"round({f.var})"
        if _plain(conv, LinearConversion):
            shifted = f.var if conv.offset == 0 else f"({f.var} - {self.const(conv.offset)})"
            return f"round({shifted} / {self.const(conv.scale)})"
        return self.call(conv.numeric_scaled_to_raw, f.var)

    # -- receive

    def decoder(self, fn: str, bounds: Sequence[Bound]) -> str:
        """``fn(data[, counts])``: every signal decoded; one that can go outside its bound in
        ``bounds`` goes through a local variable and the range rule on that side."""
        checked = {b.signal: (b, *self._reachable(b)) for b in bounds}
        lines = [f"def {fn}(data{', counts' if fn == 'receive' else ''}):",
                 "    raw = int.from_bytes(data, 'little')"]
        items = []
        for f in self.fields.values():
            expr = self._to_physical(f)
            b, below, above = checked.get(f.name, (None, False, False))
            if below or above:
                lines.append(f"    {f.var} = {expr}")
                lines += self._range(b, f.var, below, above)
                expr = f.var
            items.append(f"{f.name!r}: {expr}")
        lines.append("    return {" + ", ".join(items) + "}")
        return "\n".join(lines) + "\n"

    @staticmethod
    def _raw(f: _Field) -> str:
        bits = f"(raw >> {f.start}) & {f.mask:#x}" if f.start else f"raw & {f.mask:#x}"
        return f"((({bits}) ^ {f.sign:#x}) - {f.sign:#x})" if f.sign else f"({bits})"

    def _to_physical(self, f: _Field) -> str:
        conv, raw = f.conversion, self._raw(f)
        if _plain(conv, IdentityConversion):
            return raw
        if _plain(conv, LinearConversion):
            # ``+ 0`` is dropped only where it cannot turn a -0.0 into 0.0
            offset = "" if conv.offset == 0 and conv.scale > 0 else f" + {self.const(conv.offset)}"
            return f"{raw} * {self.const(conv.scale)}{offset}"
        return self.call(lambda r, c=conv: c.raw_to_scaled(r, False), raw)

    def _reachable(self, b: Bound) -> tuple[bool, bool]:
        """Whether some raw value of the signal decodes below ``b.low``, above ``b.high``."""
        f = self.fields[b.signal]
        conv = f.conversion
        if not (_plain(conv, IdentityConversion) or _plain(conv, LinearConversion)):
            return True, True
        ends = [-f.sign, f.sign - 1] if f.sign else [0, f.mask]
        phys = [r if _plain(conv, IdentityConversion) else r * conv.scale + conv.offset for r in ends]
        return min(phys) < b.low, max(phys) > b.high

    def _range(self, b: Bound, var: str, below: bool = True, above: bool = True) -> list[str]:
        """The range rule of ``b`` on ``var``, on the sides asked for."""
        key = repr(b.key)
        tests = [f"{var} < {self.const(b.low)}"] * below + [f"{var} > {self.const(b.high)}"] * above
        if b.enum:
            return [f"    if {' or '.join(tests)}:", f"        counts[{key}] += 1"]
        out = []
        for test, limit in zip(tests, [b.lo] * below + [b.hi] * above, strict=True):
            out += [f"    {'elif' if out else 'if'} {test}:", f"        counts[{key}] += 1",
                    f"        {var} = {self.const(limit)}"]
        return out


def _numeric(conversion: BaseConversion) -> BaseConversion:
    """The conversion of a signal's numbers: a value table's is the plain one of its scale and
    offset (what cantools' NamedSignalConversion builds for itself)."""
    if conversion.choices is None:
        return conversion
    return BaseConversion.factory(scale=conversion.scale, offset=conversion.offset, choices=None,
                                  is_float=conversion.is_float)


def _plain(conversion: BaseConversion, kind: type) -> bool:
    """True if ``conversion`` is exactly ``kind`` on integers (the arithmetic written out here)."""
    return type(conversion) is kind and not conversion.is_float
