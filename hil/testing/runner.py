"""A node of the test bench as the runner's node faults pause, resume and kill it: a runtime of
the bench's :class:`~hil.runtime.driver.RuntimeGroup`, in virtual time or on a bus (the runner
itself is :class:`hil.nodes.runner.RunnerNode`)."""

from __future__ import annotations

from hil.runtime.driver import RuntimeGroup
from hil.runtime.node import Runtime


class RuntimeHandle:
    """A runtime of ``group`` as :class:`~hil.bench.faults.NodeFaults` handles it."""

    def __init__(self, group: RuntimeGroup, runtime: Runtime) -> None:
        self.group, self.runtime = group, runtime

    def pause(self) -> None:
        self.group.pause(self.runtime)

    def resume(self) -> None:
        self.group.resume(self.runtime)

    def kill(self) -> None:
        self.group.kill(self.runtime)
