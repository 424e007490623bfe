"""The ECU's hardware abstraction: the valve position loop it drives, injected by whoever builds
the ECU (the bench emulates it, the prototype has the real driver stage and valve).

The firmware hands the loop one GAP reference per bus period and reads back what it measured; it
never sees the valve's physics. On the bench, :class:`hil.plant.valve.SimulatedValve` runs the
firmware's PID (:mod:`firmware_sim.valve_loop`) against the valve model at the PID's sample time.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol


class ValveLimits(NamedTuple):
    """The valve's physical range: what a GAP_REF may ask for, and the PZT force limit."""

    gap_min: float        # smallest GAP the valve can set [m]
    gap_open: float       # GAP fully open [m]: the open and the safe position
    force_limit: float    # PZT force limit [N]


class ValveReading(NamedTuple):
    """What the position loop measured at the end of a period."""

    gap: float            # [m]
    f_pzt: float          # PZT force [N]
    f_valve: float        # hydraulic force on the core [N], positive closing


class ValveDriver(Protocol):
    """The valve position loop as the firmware sees it."""

    limits: ValveLimits

    def run_period(self, gap_ref: float, vx: float) -> ValveReading:
        """Track ``gap_ref`` for one bus period at relative velocity ``vx``; the reading at its end."""
        ...

    def gains(self) -> tuple[float, float, float]:
        """The position loop's PID gains (kp [N/m], ki [N/(m s)], kd [N s/m]): its calibration."""
        ...

    def set_gains(self, kp: float, ki: float, kd: float) -> None:
        """New PID gains from the next period on (calibration written over UDS)."""
        ...
