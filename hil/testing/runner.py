"""The runner's part of a test-bench run, as a node: BENCH_CONTROL and the node faults' timeline.

:class:`BenchRunner` is the RUNNER of the DBC under a :class:`~hil.runtime.node.Runtime` like
every bench node: from bench time 0 (its first tick there) it sends BENCH_CONTROL start at the
DBC cycle, as the bench runner does (running nodes ignore it), and before that it applies the
``node_pause`` / ``node_kill`` faults due at the tick. Its bus carries the runner's own faults
(babble), so the runtime's reads poll them.
"""

from __future__ import annotations

from typing import Any

from hil.bench.faults import NodeFaults
from hil.contract.codec import Codec
from hil.contract.enums import Command
from hil.runtime.node import READY, STOPPED, Node, Runtime
from hil.runtime.virtual import VirtualBench


class BenchRunner(Node):
    """BENCH_CONTROL for ``scenario`` on ``clock`` (a ``Clock`` label); see the module doc."""

    name = "RUNNER"
    rx = ()

    def __init__(self, codec: Codec, tick: float, scenario: int, clock: int) -> None:
        super().__init__(tick)
        self.scenario, self.clock = scenario, clock
        self.control_every = max(1, round((codec.cycle_time("BENCH_CONTROL") or 0.1) / tick))
        self.node_faults: NodeFaults | None = None
        self.ticks = 0            # ticks from bench time 0 on
        self.state = READY

    def control(self, command: int) -> None:
        """BENCH_CONTROL ``command`` now; after a stop the runner sends nothing more."""
        self.send("BENCH_CONTROL", {"COMMAND": command, "SCENARIO": self.scenario,
                                    "CLOCK": self.clock})
        if command == Command.STOP:
            self.state = STOPPED

    def on_tick(self, now: float) -> None:
        if self.state != READY or now < -0.5 * self.period:   # powering up: the run starts at 0
            return
        if self.node_faults is not None:
            self.node_faults.poll()
        if self.ticks % self.control_every == 0:
            self.control(Command.START)
        self.ticks += 1

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        """Nothing: the runner's own view of the bus is the bench's frame log."""

    def finished(self) -> bool:
        return False      # it runs until the bench ends the run


class RuntimeHandle:
    """A node of a virtual bench as :class:`~hil.bench.faults.NodeFaults` handles it."""

    def __init__(self, bench: VirtualBench, runtime: Runtime) -> None:
        self.bench, self.runtime = bench, runtime

    def pause(self) -> None:
        self.bench.pause(self.runtime)

    def resume(self) -> None:
        self.bench.resume(self.runtime)

    def kill(self) -> None:
        self.bench.kill(self.runtime)
