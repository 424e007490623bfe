"""A node of a virtual test bench as the runner's node faults pause, resume and kill it (the
runner itself is :class:`hil.nodes.runner.RunnerNode`)."""

from __future__ import annotations

from hil.runtime.node import Runtime
from hil.runtime.virtual import VirtualBench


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
