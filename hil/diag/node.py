"""The bench's diagnostic tester as a node: scripted UDS requests at bench times, every answer
recorded with its time (:class:`Exchange`), on the bench's clock (virtual, lockstep or real).

One request at a time, as a tester does: the next one leaves at its time, once the previous one
has its final answer, or none came within the client's P2 (P2* after an NRC 0x78; both the
server's plus :data:`hil.diag.client.NETWORK_MARGIN`): a request that expects none
(suppressPosRsp, functional) waits that P2 for an answer that should not come.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import udsoncan

from hil.contract.codec import PDU
from hil.contract.diagnostics import Description, load_description
from hil.diag.client import NETWORK_MARGIN
from hil.diag.link import TesterLink, interpret
from hil.runtime.node import READY, Node

PENDING = udsoncan.Response.Code.RequestCorrectlyReceived_ResponsePending


@dataclass
class Exchange:
    """One request and its answers: ``answers`` is ``[(t, payload)]`` on the bench time base."""

    at: float                       # when it was due [s]
    request: bytes
    label: str
    functional: bool = False
    sent: float | None = None       # when it left (None: never: the run ended first)
    answers: list[tuple[float, bytes]] = field(default_factory=list)
    done: bool = False
    #: the request made when it is due from the exchanges before it (a key from a seed)
    make: Callable[[list[Exchange]], bytes] | None = None

    @property
    def final(self) -> bytes | None:
        """The final answer (not an NRC 0x78), None if none came."""
        finals = [a for _, a in self.answers if not _pending(a)]
        return finals[-1] if finals else None

    @property
    def latency(self) -> float | None:
        """Seconds from the request to its first answer (a 0x78 included)."""
        return None if self.sent is None or not self.answers else self.answers[0][0] - self.sent

    @property
    def final_latency(self) -> float | None:
        finals = [t for t, a in self.answers if not _pending(a)]
        return None if self.sent is None or not finals else finals[-1] - self.sent

    def response(self, desc: Description | None = None) -> udsoncan.Response | None:
        """The final answer parsed as udsoncan's client does."""
        final = self.final
        return None if final is None else interpret(udsoncan.Request.from_payload(self.request),
                                                    final, desc)

    @property
    def nrc(self) -> int | None:
        """The NRC of the final answer, None if positive or no answer."""
        f = self.final
        return f[2] if f is not None and len(f) >= 3 and f[0] == 0x7F else None

    def as_dict(self) -> dict[str, Any]:
        return {"label": self.label, "at": self.at, "sent": self.sent, "request": self.request.hex(),
                "functional": self.functional, "latency_s": self.latency,
                "answers": [{"t": t, "payload": a.hex()} for t, a in self.answers]}


def _pending(payload: bytes) -> bool:
    return len(payload) >= 3 and payload[0] == 0x7F and payload[2] == PENDING


class TesterNode(Node):
    """Sends ``script`` (:class:`Exchange` items, by their ``at``) and records the answers."""

    name = "TESTER"
    #: PLANT_STATE gives the bench time (TICK x period): on a bus in lockstep the node's own
    #: clock is the wall's, ahead of the bench's; the script and the answers are timed on it.
    rx = ("DIAG_RESP", "BENCH_CONTROL", "PLANT_STATE")

    def __init__(self, period: float, script: list[Exchange], desc: Description | None = None) -> None:
        super().__init__(period)
        self.desc = desc or load_description()
        self.script = sorted(script, key=lambda e: e.at)
        self.link = TesterLink(lambda name, data: self.send(name, {PDU: data}), self.desc)
        self._next = 0
        self._current: Exchange | None = None
        self._deadline = 0.0
        self.state = READY      # it takes BENCH_CONTROL start and stop as every node does
        self._bench: float | None = None     # the newest PLANT_STATE's time [s]

    def _time(self, now: float) -> float:
        """Bench time: the newest PLANT_STATE's (before the first one, the node's clock)."""
        return now if self._bench is None else self._bench

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        if name == "PLANT_STATE":
            self._bench = int(values["TICK"]) * self.period
            return
        if name == "BENCH_CONTROL":
            self.bench_control(values)
            return
        self.link.frame(values[PDU])
        self._collect(self._time(now))

    def on_tick(self, now: float) -> None:
        now = self._time(now)
        if self.link.busy():
            self._collect(now)
        cur = self._current
        if cur is not None and not cur.done and now > self._deadline:
            cur.done = True                                  # no (more) answer within P2 / P2*
        if (cur is None or cur.done) and self._next < len(self.script) \
                and self.script[self._next].at <= now:
            ex = self.script[self._next]
            if ex.make is not None:
                ex.request = ex.make(self.script[:self._next])
            self._next += 1
            self._current, ex.sent = ex, now
            self._deadline = now + self.desc.p2 + NETWORK_MARGIN
            self.link.send(ex.request, ex.functional)

    def _collect(self, now: float) -> None:
        for payload in self.link.process():
            cur = self._current
            if cur is None:
                continue
            cur.answers.append((now, payload))
            if _pending(payload):
                self._deadline = now + self.desc.p2_star + NETWORK_MARGIN
            else:
                cur.done = True
