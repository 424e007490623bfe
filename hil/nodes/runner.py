"""The RUNNER of the DBC as a bench node: BENCH_CONTROL for the other nodes.

One node for both benches that run it in process (the runner of ``hil run`` is the bench
session, :mod:`hil.bench.control`):

* the single-process bench (:mod:`hil.studies.mil`, ``follow_heartbeats=True``) starts the run
  once every node's heartbeat says READY, stops it when the plant's says STOPPED, and records
  what the bus carries;
* the test bench (:mod:`hil.testing.bench`) starts the run at bench time 0 — the ECU under test
  may be left RUNNING by the session's previous run, so its heartbeat is not waited for — applies
  the ``node_pause`` / ``node_kill`` faults due at each tick, and is stopped by the bench
  (:meth:`RunnerNode.control`).

From the start on, both repeat START at the DBC cycle of BENCH_CONTROL, as the bench runner does
(running nodes ignore it).
"""

from __future__ import annotations

from typing import Any, Protocol

from hil.contract.codec import Codec
from hil.contract.enums import HEARTBEATS, Clock, Command
from hil.runtime.node import READY, RUNNING, STOPPED, Node


class Polled(Protocol):
    """What the runner polls at each tick (the node faults of a bench: pause, resume, kill)."""

    def poll(self) -> None: ...


class Records(Protocol):
    """What takes every frame the runner receives (a bench's recorder)."""

    def add(self, name: str, values: dict[str, Any]) -> None: ...



class RunnerNode(Node):
    """BENCH_CONTROL for ``scenario`` on ``clock`` (a ``Clock`` label), ticking every ``period``
    (default: the BENCH_CONTROL cycle); see the module doc for ``follow_heartbeats``."""

    name = "RUNNER"

    def __init__(self, codec: Codec, scenario: int, clock: int = Clock.LOCKSTEP,
                 period: float | None = None, follow_heartbeats: bool = False,
                 recorder: Records | None = None) -> None:
        cycle = codec.cycle_time("BENCH_CONTROL")
        super().__init__(period or cycle)
        self.scenario, self.clock = scenario, clock
        self.control_every = max(1, round(cycle / self.period))
        self.follow_heartbeats, self.recorder = follow_heartbeats, recorder
        self.rx = ("PLANT_STATE", "GAP_CMD", "ECU_STATUS", *HEARTBEATS.values()) if (
            follow_heartbeats or recorder is not None) else ()
        self.node_faults: Polled | None = None
        self.node_states: dict[str, int] = {}
        self.ticks = 0            # ticks from the start of the run on
        self.state = READY

    def control(self, command: int) -> None:
        """BENCH_CONTROL ``command`` now; after a stop the runner sends nothing more."""
        self.send("BENCH_CONTROL", {"COMMAND": command, "SCENARIO": self.scenario,
                                    "CLOCK": self.clock})
        if command == Command.STOP:
            self.state = STOPPED

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        if name not in HEARTBEATS.values():
            if self.recorder is not None:
                self.recorder.add(name, values)
            return
        self.node_states[name] = int(values["STATE"])
        if not self.follow_heartbeats:
            return
        if self.state == READY and all(self.node_states.get(n) == READY for n in HEARTBEATS.values()):
            self.control(Command.START)
            self.state = RUNNING
        elif self.state == RUNNING and self.node_states["HEARTBEAT_PLANT"] == STOPPED:
            self.control(Command.STOP)

    def on_tick(self, now: float) -> None:
        if self.state == READY and not self.follow_heartbeats and now >= -0.5 * self.period:
            self.state = RUNNING          # bench time 0: the run starts (powering up before)
        if self.state != RUNNING:
            return
        if self.node_faults is not None:
            self.node_faults.poll()
        if self.ticks % self.control_every == 0:
            self.control(Command.START)
        self.ticks += 1

    def finished(self) -> bool:
        return False      # it runs until the bench ends the run
