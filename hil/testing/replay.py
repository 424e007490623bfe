"""A recorded run's bench side replayed into an ECU in lockstep: :class:`ReplayBench`.

The replay is a :class:`~hil.testing.bench.Bench` whose plant is a :class:`ReplayNode`: the
bench's time master that, at its tick k, sends the frames of the recording's step k
(:mod:`hil.testing.recording`: PLANT_STATE k and what followed it, re-protected, the recorded
BENCH_CONTROL frames among them) instead of simulating the car. Everything else is the test
bench's: its runner (:class:`ReplayRunner`) sends only a START at bench time 0 when the log has
none and the STOP at the end, the emulated ECU runs in this
process on the virtual clock (deterministic: the same log into the same ECU gives the same
answers, bit for bit), or — ``bus`` given, or ``ecu="external"`` — on a bus in lockstep
(:mod:`hil.testing.realbus`), where tick k + 1 waits for the ECU_STATUS answering tick k if the
recorded ECU answered it. The frame log of the run holds the replayed ECU's answers.
"""

from __future__ import annotations

import math
from typing import Any

import can
import numpy as np

from hil.config import Config
from hil.contract.enums import Clock, Command
from hil.nodes.runner import RunnerNode
from hil.runtime.node import READY, RUNNING, STOPPED, Node
from hil.testing.bench import Bench, Result
from hil.testing.recording import Recording


class ReplayNode(Node):
    """The plant's place on the bench, sending a recording's steps from bench time 0 on: tick k
    sends step k (none in a gap). Its records (``send_times``, ``status_times``, ``late_ticks``)
    are the plant's, so a bench on a bus gates and judges it as it does the plant."""

    name = "PLANT"
    rx = ("ECU_STATUS",)

    def __init__(self, recording: Recording, period: float) -> None:
        super().__init__(period)
        self.steps = recording.steps
        self.n_ticks = recording.n_ticks
        self.answered = recording.answered
        self.state = READY
        self.tick = 0
        self.send_times = np.full(self.n_ticks, np.nan)
        self.status_times = np.full(self.n_ticks, np.nan)
        self.sent = 0

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        if name == "ECU_STATUS":
            k = int(values["TICK"])
            if 0 <= k < self.tick and math.isnan(self.status_times[k]):
                self.status_times[k] = now

    def ready(self) -> bool:
        """The answer to the previous tick is in, or the recorded ECU gave none to wait for."""
        j = self.tick - 1
        return j < 0 or j not in self.answered or not math.isnan(self.status_times[j])

    def on_tick(self, now: float) -> None:
        if self.state == READY and now >= -0.5 * self.period:
            self.state = RUNNING        # bench time 0: its first step holds the run's START
        if self.state != RUNNING:
            return
        k = self.tick
        self.send_times[k] = now
        for msg in self.steps.get(k, ()):
            self.transmit(can.Message(arbitration_id=msg.arbitration_id,
                                      is_extended_id=msg.is_extended_id, is_fd=msg.is_fd,
                                      bitrate_switch=msg.bitrate_switch, data=msg.data))
            self.sent += 1
        if k not in self.steps or k not in self.answered:
            self.status_times[k] = now      # nothing to wait for: not unanswered
        self.tick += 1
        if self.tick >= self.n_ticks:
            self.state = STOPPED


class ReplayRunner(RunnerNode):
    """The runner of a replay sends nothing: BENCH_CONTROL is the recording's, replayed where it
    was, with a START before the first frame of a log without one and a STOP after its last
    (:func:`hil.testing.recording.read`), all on one E2E counter, as from one sender."""

    def on_tick(self, now: float) -> None:
        if self.state == READY and now >= -0.5 * self.period:
            self.state = RUNNING

    def control(self, command: int) -> None:
        if command == Command.STOP:
            self.state = STOPPED


class ReplayBench(Bench):
    """A :class:`Bench` whose stimulus is ``recording`` (see the module doc); ``run()`` replays it
    whole. ``ecu``, ``bus``, ``defect``: as for the test bench; the clock is lockstep."""

    def __init__(self, recording: Recording, cfg: Config | None = None, ecu: str = "emulated",
                 bus: str | None = None, defect: str | None = None) -> None:
        super().__init__(cfg, ecu=ecu, bus=bus, clock="lockstep", defect=defect)
        self.load(recording)

    def load(self, recording: Recording) -> None:
        """Replay ``recording`` from now on (a bench replays one log after another)."""
        if recording.case is not None and recording.case in self.cfg.cases:
            self.case = recording.case
        self.recording = recording
        self.duration = recording.n_ticks * self.tick

    def _nodes(self, duration: float) -> dict[str, Node]:
        from hil.contract.enums import scenario_of

        nodes: dict[str, Node] = {
            "runner": ReplayRunner(self.codec, int(scenario_of(self.case)), Clock.LOCKSTEP, self.tick),
            "plant": ReplayNode(self.recording, self.tick)}
        if self.in_process:
            nodes["ecu"] = self._ecu_node()
        return nodes


def replay(recording: Recording, cfg: Config | None = None, ecu: str = "emulated",
           bus: str | None = None, defect: str | None = None) -> Result:
    """``recording`` replayed into the ECU (:class:`ReplayBench`): the run's :class:`Result`."""
    return ReplayBench(recording, cfg, ecu, bus, defect).run()


__all__ = ["ReplayBench", "ReplayNode", "replay"]
