"""Several runtimes in one process on one :class:`~hil.runtime.clock.VirtualClock`: the virtual
case of :class:`~hil.runtime.driver.RuntimeGroup`.

Time moves only when every runtime has settled the current instant — or when a test moves it (a
stall, :attr:`~hil.runtime.driver.RuntimeGroup.before_instant`) or a slow node spends it — so a
run is exactly repeatable and takes no longer than its computations.
"""

from __future__ import annotations

from collections.abc import Sequence

from hil.runtime.clock import VirtualClock
from hil.runtime.driver import RuntimeGroup
from hil.runtime.node import Runtime


class VirtualBench(RuntimeGroup):
    """Drives ``runtimes`` (all on ``clock``, a virtual clock) by their :meth:`Runtime.step`."""

    clock: VirtualClock

    def __init__(self, clock: VirtualClock, runtimes: Sequence[Runtime]) -> None:
        if not isinstance(clock, VirtualClock):
            raise TypeError("a virtual bench runs on a VirtualClock; on the wall clock use RuntimeGroup")
        super().__init__(clock, runtimes)

