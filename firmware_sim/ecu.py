"""Emulated piezo-driver ECU, structured like its firmware.

RX handlers store what arrived; the control task runs one bus period of the valve loop (PID +
valve 1-DOF at the fine step, :mod:`firmware_sim.valve_loop`) and the TX handler sends
ECU_STATUS answering the plant tick the period belongs to.

The control task is released by each PLANT_STATE (so the valve advances in the plant's time, one
period per plant tick, in real time and in lockstep alike). For PLANT_STATE j it tracks the
GAP_REF of the command answering tick j - ``bench.answer_ticks`` — the bench's fixed pipeline,
which keeps the bench deterministic — or, if that one is missing, the latest command it has
(counted in ``stale_commands``). A real ECU simply applies the latest command. Watchdogs:

* command: after ``safe_after_cycles`` PLANT_STATE frames with no valid GAP_CMD, the ECU enters
  SAFE (FAULT = command timeout): the valve is driven fully open;
* plant (real-time clock only): no frame at all for ``safe_after_cycles`` periods of wall time ->
  SAFE (FAULT = plant timeout), the timer releases the task with the valve fully open.

State machine: INIT -(first tick)-> READY -(valid GAP_CMD)-> ACTIVE -(watchdog)-> SAFE
-(valid GAP_CMD)-> ACTIVE. SAFE is the valve fully open: the smallest damping, never a stiff
suspension the car did not ask for.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from firmware_sim.autotune import resolve_gains
from firmware_sim.valve_loop import FORCE, GAP, ValveParams, initial_state, pack_valve_loop, valve_pid_run
from hil.config import Config, sub_steps
from hil.contract.enums import EcuFault, EcuState
from hil.plant.damper import DamperParams
from hil.plant.direct import direct_valve_force, load_direct_model
from hil.runtime.node import READY, RUNNING, STOPPED, Node

CMD_RING = 64
# ECU_STATUS.STATE and .FAULT, by their DBC labels.
ST_INIT, ST_READY, ST_ACTIVE, ST_SAFE = EcuState.INIT, EcuState.READY, EcuState.ACTIVE, EcuState.SAFE
FAULT_NONE, FAULT_CMD_TIMEOUT, FAULT_PLANT_TIMEOUT, FAULT_FORCE_LIMIT = (
    EcuFault.NONE, EcuFault.COMMAND_TIMEOUT, EcuFault.PLANT_TIMEOUT, EcuFault.FORCE_LIMIT)


class EcuNode(Node):
    name = "ECU"
    rx = ("GAP_CMD", "PLANT_STATE", "BENCH_CONTROL")

    def __init__(self, cfg: Config, clock: str = "realtime") -> None:
        bench = cfg["bench"]
        super().__init__(bench["tick"])
        self.n_sub = sub_steps(bench["tick"], cfg["valve"]["dt"])
        valve = dataclasses.replace(ValveParams.from_config(cfg), dt=bench["tick"] / self.n_sub)
        self.coeffs = pack_valve_loop(valve, resolve_gains(cfg))
        self.force_limit = valve.force_limit
        self.damper = load_direct_model(cfg).packed
        self.gap_open = DamperParams.from_config(cfg).gap_max
        self.safe_after = bench["safe_after_cycles"]
        self.wall_watchdog = clock == "realtime"
        self.valve = initial_state(self.coeffs, self.gap_open)
        self.ecu_state = ST_INIT
        self.fault = FAULT_NONE
        self.vx = 0.0
        self.answer_ticks = bench["answer_ticks"]
        # Ring of received commands by plant tick: preallocated, no allocation in the handlers.
        self.cmd_tick = np.full(CMD_RING, -1, dtype=np.int64)
        self.cmd_gap = np.zeros(CMD_RING)
        self.latest_cmd = -1
        self.stale_commands = 0
        self.plant_tick = 0
        self.frames_since_cmd = 0
        self.last_rx = math.inf
        self.f_pzt = 0.0
        self.periods = 0
        # Load the compiled kernels at power-up, not in the first control period.
        valve_pid_run(self.valve.copy(), self.coeffs, self.gap_open, 0.0, 1, self.damper)
        direct_valve_force(self.damper, self.gap_open, 0.0)

    # --- RX handlers -------------------------------------------------------------------------
    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        self.last_rx = now
        if name == "PLANT_STATE":
            self.vx = values["VX"]
            self.plant_tick = int(values["TICK"])
            self.frames_since_cmd += 1
            if self.frames_since_cmd > self.safe_after and self.ecu_state != ST_SAFE:
                self._enter_safe(FAULT_CMD_TIMEOUT)
            gap_ref = self.gap_open if self.ecu_state == ST_SAFE else self._command_for(self.plant_tick)
            self._control_task(gap_ref, self.plant_tick)
        elif name == "GAP_CMD":
            self.frames_since_cmd = 0
            self.ecu_state, self.fault = ST_ACTIVE, FAULT_NONE
            tick = int(values["TICK"])
            slot = tick % CMD_RING
            self.cmd_tick[slot], self.cmd_gap[slot] = tick, values["GAP_REF"]
            self.latest_cmd = max(self.latest_cmd, tick)
        elif name == "BENCH_CONTROL":
            self.bench_control(values)

    def _command_for(self, plant_tick: int) -> float:
        want = plant_tick - self.answer_ticks
        if want < 0 or self.latest_cmd < 0:
            return self.gap_open
        slot = want % CMD_RING
        if self.cmd_tick[slot] == want:
            return self.cmd_gap[slot]
        self.stale_commands += 1
        return self.cmd_gap[self.latest_cmd % CMD_RING]

    # --- timer tick --------------------------------------------------------------------------
    def on_tick(self, now: float) -> None:
        if self.ecu_state == ST_INIT:
            self.ecu_state = ST_READY
            if self.state != RUNNING:
                self.state = READY
            return
        if (self.wall_watchdog and self.ecu_state == ST_ACTIVE
                and now - self.last_rx > self.safe_after * self.period):
            self._enter_safe(FAULT_PLANT_TIMEOUT)
        if self.ecu_state == ST_SAFE and self.fault == FAULT_PLANT_TIMEOUT:
            self._control_task(self.gap_open, self.plant_tick)

    # --- control task and TX -----------------------------------------------------------------
    def _enter_safe(self, fault: int) -> None:
        self.ecu_state, self.fault = ST_SAFE, fault

    def _control_task(self, gap_ref: float, tick: int) -> None:
        valve_pid_run(self.valve, self.coeffs, gap_ref, self.vx, self.n_sub, self.damper)
        self.f_pzt = self.valve[FORCE]
        self.periods += 1
        if abs(self.f_pzt) >= self.force_limit and self.fault == FAULT_NONE:
            self.fault = FAULT_FORCE_LIMIT
        gap = self.valve[GAP]
        self.send("ECU_STATUS", {
            "STATE": self.ecu_state, "FAULT": self.fault, "TICK": tick, "GAP": gap,
            "F_VALVE": direct_valve_force(self.damper, gap, self.vx), "F_PZT": self.f_pzt})

    def finished(self) -> bool:
        return self.state == STOPPED

