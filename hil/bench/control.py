"""The scenario and its control: BENCH_CONTROL sent by the runner, the nodes' heartbeats, and
what the runner must never accept from the bus — a BENCH_CONTROL it did not send, or a second
sender of a message.

A second sender is told by the E2E counter: each sender's counter steps by one per frame, so one
sender is one chain of counters (a lost frame breaks it once, and the chain goes on from the new
value). Two senders give two chains advancing side by side, the frames passing from one to the
other again and again: when both chains have grown by ``CHAINED`` frames since the second began
and the frames have passed between them ``CHAINED`` times, there are two senders. One sender
whose frames are lost passes to another chain only at a gap, and rarely back (its counter would
have to land on the stale chain's next value), so lost frames are never taken for a second
sender.
"""

from __future__ import annotations

import can

from hil.contract import e2e
from hil.contract.codec import Codec, Receiver
from hil.contract.enums import HEARTBEATS, Clock, Command, scenario_of

#: Consecutive frames each of two interleaved counter chains must reach to count as two senders.
CHAINED = 4


class _Chains:
    """Up to two counter chains of one message: each chain's last counter and its growth (frames
    added since the newer chain began)."""

    def __init__(self) -> None:
        self.last: list[int] = []
        self.growth: list[int] = []
        self.recent = 0     # the chain the previous frame continued: tried first
        self.switches = 0   # frames continuing the other chain than the previous frame did

    def offer(self, counter: int) -> bool:
        """Take one counter; True when two senders are evident.

        The chain the previous frame continued is tried first: one sender's counter, resumed
        after a gap (a burst of lost frames), passes the old chain's next value within one
        counter cycle and must not be taken for that chain's sender."""
        order = (self.recent, 1 - self.recent) if len(self.last) == 2 else range(len(self.last))
        for i in order:
            if e2e.counter_delta(self.last[i], counter) == 1:
                self.last[i] = counter
                self.growth[i] += 1
                if i != self.recent:
                    self.switches += 1
                    self.recent = i
                return (len(self.last) == 2 and min(self.growth) >= CHAINED
                        and self.switches >= CHAINED)
        if len(self.last) == 2:   # a third start: keep the chain that grew (the other broke)
            keep = 0 if self.growth[0] >= self.growth[1] else 1
            self.last = [self.last[keep]]
        self.growth = [0] * len(self.last)
        self.switches = 0
        self.last.append(counter)
        self.growth.append(1)
        self.recent = len(self.last) - 1
        return False


class SenderWatch:
    """Detects a second sender of any E2E-protected message the runner receives."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        #: the chains of every E2E-protected message (the others are not watched: no counter)
        self._chains = {m.name: _Chains() for m in codec.db.messages
                        if codec.data_id(m.name) is not None}

    def offer(self, name: str, msg: can.Message) -> str | None:
        """The reason to end the run, if ``msg`` shows a second sender of ``name``."""
        chains = self._chains.get(name)
        if chains is None or len(msg.data) < 2:
            return None
        if chains.offer(e2e.counter(msg.data)):
            return f"two senders of {name} on the bus (interleaved E2E counters)"
        return None


class Control:
    """BENCH_CONTROL of the run (the scenario, the clock) and the heartbeats of its nodes."""

    def __init__(self, codec: Codec, case: str, clock: str) -> None:
        self.codec = codec
        self.scenario = scenario_of(case)
        self.clock = Clock[clock.upper()]
        self.receiver = Receiver(codec, ["PLANT_STATE", "GAP_CMD", "ECU_STATUS", "PLANT_ROAD",
                                         *HEARTBEATS.values()])
        self.heartbeat_ids = {codec.message(n).frame_id for n in HEARTBEATS.values()}
        self.heartbeat: dict[str, dict] = {}
        self.senders = SenderWatch(codec)
        self._sent: list[bytes] = []    # the runner's own recent frames, should the bus echo them
        self.started = False

    def frame(self, command: int) -> can.Message:
        msg = self.codec.encode("BENCH_CONTROL", {"COMMAND": command, "SCENARIO": self.scenario,
                                                  "CLOCK": self.clock})
        self._sent = [*self._sent[-15:], bytes(msg.data)]
        if command == Command.START:
            self.started = True
        return msg

    def check(self, msg: can.Message, name: str | None) -> str | None:
        """The reason to end the run if ``msg`` (``name``: its DBC message, or None) is not
        acceptable on the bench's bus."""
        if name is None:
            return None
        if name == "BENCH_CONTROL":
            if bytes(msg.data) not in self._sent:
                return "a BENCH_CONTROL the runner did not send was seen on the bus"
            return None
        return self.senders.offer(name, msg)

    def accept(self, msg: can.Message, now: float) -> tuple[str, dict] | None:
        """Decode a frame through the receiver (E2E, counters); heartbeats are kept here."""
        name = self.receiver.update(msg, now)
        if name is None:
            return None
        values = self.receiver.values(name)
        if msg.arbitration_id in self.heartbeat_ids:
            self.heartbeat[name] = values
        return name, values

    def state(self, node: str) -> int | None:
        hb = self.heartbeat.get(HEARTBEATS[node])
        return None if hb is None else int(hb["STATE"])

