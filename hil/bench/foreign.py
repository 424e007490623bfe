"""Foreign traffic: what a bus carries that no bench node sent, counted per kind with its peak rate.

Three kinds (:data:`KINDS`), as a reader that takes every frame of the bus (``hil run``'s runner)
tells them apart:

* ``refused_datagrams``: datagrams that are no CAN frame, refused by the embedded bus itself
  (:attr:`hil.transport.multicast.LoopbackMulticastBus.refused`); other buses have none to count;
* ``unknown_ids``: frames of ids the DBC does not define (any python-can bus);
* ``unexpected_senders``: frames of a DBC id that its DBC sender did not send: they do not fit
  the message (length, error or remote frame) or fail its E2E check (every DBC message carries
  one). On a bench's bus nothing corrupts a frame on its way, so a frame failing its CRC came
  from someone else. (A second sender whose frames pass E2E — another bench on the same bus — is
  found by its counters, :class:`hil.bench.control.SenderWatch`, and ends the run.)

Counting frames works on any python-can bus (:meth:`ForeignTraffic.frame`, with the frame's own
time stamp); the refused datagrams are the embedded bus's (:meth:`ForeignTraffic.refused`). The
policy (``verdict.foreign_rate_max_per_s``, ``verdict.foreign_senders_max``) is applied by
:func:`hil.bench.verdicts.judge_run`; :func:`describe` is the sentence a verdict starts with.
"""

from __future__ import annotations

import time
from typing import Any

import can

from hil.contract import e2e
from hil.contract.codec import Codec
from hil.transport.rate import RateCount

KINDS = ("refused_datagrams", "unknown_ids", "unexpected_senders")
LABELS = {"refused_datagrams": "refused datagrams",
          "unknown_ids": "frames of ids not in the DBC",
          "unexpected_senders": "frames of DBC ids from an unexpected sender"}
#: The kinds judged against the rate limit: a reader drops them at once (the nodes' kernel
#: filter or their first check). Frames of DBC ids reach the nodes' receivers: judged by count.
RATED = ("refused_datagrams", "unknown_ids")


def foreign_kind(codec: Codec, msg: can.Message, name: str | None) -> str | None:
    """The kind of foreign frame ``msg`` is (``name``: its DBC message, or None), or None for a
    frame its DBC sender may have sent. An error frame is none: the bus's own report
    (:mod:`hil.contract.errorframes`)."""
    if msg.is_error_frame:
        return None
    if name is None:
        return "unknown_ids"
    if msg.is_error_frame or msg.is_remote_frame or not codec.length_rule(name)(len(msg.data)):
        return "unexpected_senders"     # (a diagnostic ISO-TP frame has any CAN FD length to 64)
    data_id = codec.data_id(name)
    if data_id is not None and not e2e.check(msg.data, data_id):
        return "unexpected_senders"
    return None


class ForeignTraffic:
    """The foreign traffic one reader of the bus saw: per kind and in all, each a
    :class:`~hil.transport.rate.RateCount` (count and peak per second)."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.kinds: dict[str, RateCount] = {k: RateCount() for k in KINDS}
        #: every kind of :data:`RATED` together (refused datagrams at the time they were taken)
        self.rated = RateCount()
        self._refused_taken = 0

    def frame(self, msg: can.Message, name: str | None) -> str | None:
        """Count ``msg`` if it is foreign (see :func:`foreign_kind`); returns its kind or None."""
        kind = foreign_kind(self.codec, msg, name)
        if kind is not None:
            self.kinds[kind].add(msg.timestamp)
            if kind in RATED:
                self.rated.add(msg.timestamp)
        return kind

    def refused(self, bus: can.BusABC, now: float | None = None) -> None:
        """Take the datagrams ``bus`` refused since the last call (at ``now``, epoch seconds; the
        bus keeps their own peak); a bus that refuses none (not the embedded bus) adds nothing."""
        count = getattr(bus, "refused", None)
        if not isinstance(count, RateCount):
            return
        self.kinds["refused_datagrams"] = count
        new = count.count - self._refused_taken
        if new > 0:
            self.rated.add(time.time() if now is None else now, new)
            self._refused_taken = count.count

    def summary(self) -> dict[str, Any]:
        """Per kind ``{count, peak_per_s}``, and ``rated``: the kinds of :data:`RATED` together."""
        return {**{k: c.as_dict() for k, c in self.kinds.items()}, "rated": self.rated.as_dict()}


def _n(value: float) -> str:
    """9000 -> ``9 000``."""
    return f"{round(value):,}".replace(",", " ")


def present(summary: dict[str, Any] | None) -> bool:
    """True if ``summary`` (:meth:`ForeignTraffic.summary`) counts any foreign traffic."""
    return bool(summary) and any(summary.get(k, {}).get("count") for k in KINDS)


def describe(summary: dict[str, Any] | None) -> str | None:
    """``the bus carried 9 000 refused datagrams, peak 3 000/s`` (each kind seen, and with two or
    more kinds of :data:`RATED` their joint peak); None without foreign traffic."""
    if not present(summary):
        return None
    parts = [f"{_n(summary[k]['count'])} {LABELS[k]}, peak {_n(summary[k]['peak_per_s'])}/s"
             for k in KINDS if summary.get(k, {}).get("count")]
    text = "the bus carried " + "; ".join(parts)
    if sum(1 for k in RATED if summary.get(k, {}).get("count")) > 1 and "rated" in summary:
        text += f" (together peak {_n(summary['rated']['peak_per_s'])}/s)"
    return text
