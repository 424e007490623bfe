"""The valve the ECU drives on the bench: eq. (5) with the true parameters (``valve`` section)
and the hydraulic force on the core from the damper's direct model, coupled to the firmware's PID
at the PID's sample time.

It is plant, not firmware: on the prototype bench it is the real valve, and the emulated ECU gets
it through :class:`firmware_sim.hal.ValveDriver` from whoever builds the ECU
(:func:`hil.nodes.ecu.emulated_ecu`).
The PID and the valve run fused in one compiled loop per bus period (the kernel below), because
the PID samples at 15 kHz against the valve's state and a call per sample would cost more than the
physics.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numba import njit

from firmware_sim.hal import ValveLimits, ValveReading
from firmware_sim.valve_loop import (
    FORCE,
    GAP,
    ValveLoop,
    ValveParams,
    initial_state,
    pack_valve_loop,
    valve_pid_step,
)
from hil.config import sub_steps
from hil.config_types import DamperConfig, PidConfig, ValveConfig
from hil.design.autotune import resolve_gains
from hil.plant.direct import DirectArrays, direct_valve_force, load_direct_model


@njit(cache=True)
def valve_pid_run(state: np.ndarray, loop: ValveLoop, gap_ref: float, vx: float,
                  n_steps: int, damper_packed: DirectArrays) -> float:
    """``n_steps`` PID samples with the core force of the direct model at the current GAP;
    returns the core force at the end."""
    for _ in range(n_steps):
        f_valve = direct_valve_force(damper_packed, state[GAP], vx)
        valve_pid_step(state, loop, gap_ref, f_valve)
    return direct_valve_force(damper_packed, state[GAP], vx)


class SimulatedValve:
    """A :class:`~firmware_sim.hal.ValveDriver`: the firmware's PID on the simulated valve."""

    def __init__(self, valve_cfg: ValveConfig, pid: PidConfig, damper: DamperConfig,
                 period: float) -> None:
        self.n_sub = sub_steps(period, valve_cfg.dt)
        tuned = ValveParams.from_config(valve_cfg)        # the gains are tuned at valve.dt
        valve = dataclasses.replace(tuned, dt=period / self.n_sub)
        self._valve = valve
        self._gains = resolve_gains(tuned, pid)
        self.loop = pack_valve_loop(valve, self._gains)
        self.damper = load_direct_model(damper).packed
        self.limits = ValveLimits(damper.gap_min, damper.gap_max, valve.force_limit)
        self.state = initial_state(self.loop, damper.gap_max)
        # Load the compiled kernel at power-up, not in the first control period.
        valve_pid_run(self.state.copy(), self.loop, damper.gap_max, 0.0, 1, self.damper)

    def gains(self) -> tuple[float, float, float]:
        return (self._gains.kp, self._gains.ki, self._gains.kd)

    def set_gains(self, kp: float, ki: float, kd: float) -> None:
        self._gains = dataclasses.replace(self._gains, kp=kp, ki=ki, kd=kd)
        self.loop = pack_valve_loop(self._valve, self._gains)

    def run_period(self, gap_ref: float, vx: float) -> ValveReading:
        f_valve = valve_pid_run(self.state, self.loop, gap_ref, vx, self.n_sub, self.damper)
        return ValveReading(float(self.state[GAP]), float(self.state[FORCE]), f_valve)
