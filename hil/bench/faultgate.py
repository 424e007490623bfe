"""The lockstep plant of ``hil run --faults``: it does not wait for answers a fault withholds.

In lockstep plant tick k waits for GAP_CMD and ECU_STATUS answering tick k - ``answer_ticks``
(:meth:`hil.nodes.plant.PlantNode.ready`). A fault that stops, drops, delays or corrupts GAP_CMD
(or the PLANT_STATE the ECU and the controller answer), or a paused or killed controller or ECU,
would make that wait expire, ``bench.lockstep_timeout`` of
wall time per frame; the plant knows the timeline (the runner gives it to every node), so for a
tick inside such a window it waits only for what can come. Outside every window the gate is the
plant's own, so the run stays exactly as deterministic as one without faults; inside a window of
a fault that only sometimes withholds (a drop with probability < 1) a frame that does come may
reach the ECU a tick later than without the fault.
"""

from __future__ import annotations

import math

from hil.bench.faults import Fault, withholds
from hil.nodes.plant import PlantNode, PlantParts


class FaultGatedPlant(PlantNode):
    def __init__(self, parts: PlantParts, duration: float | None, faults: list[Fault]) -> None:
        super().__init__(parts, duration)
        self.faults = faults
        self.excused = 0     #: ticks that ran without an answer a fault withheld

    def ready(self) -> bool:
        if super().ready():
            return True
        j = self.tick - self.answer_ticks
        t = j * self.period
        # PLANT_STATE j withheld: neither the ECU nor the controller answers it.
        unsent = withholds(self.faults, "PLANT_STATE", t, self.period)
        command = (self.command_seen[j] or unsent
                   or withholds(self.faults, "GAP_CMD", t, self.period, "controller"))
        status = (not math.isnan(self.status_times[j]) or unsent
                  or withholds(self.faults, "ECU_STATUS", t, self.period, "ecu"))
        if command and status:
            self.excused += 1
            return True
        return False
