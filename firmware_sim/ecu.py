"""Emulated piezo-driver ECU, structured like its firmware: the reference implementation of
docs/ecu_interface.md (requirement ids ECU-xxx in the comments).

RX handlers validate and store what arrived; the control task, released by each PLANT_STATE, runs
one bus period of the valve position loop (the injected :class:`~firmware_sim.hal.ValveDriver`)
and the TX handler answers that PLANT_STATE with ECU_STATUS echoing its TICK.

Command selection, as a real ECU does it: the control task applies the newest valid GAP_CMD
received so far (ECU-C01). In lockstep the plant sends PLANT_STATE k only after GAP_CMD k - 1 is
on the bus, so the newest is always GAP_CMD k - 1 and the bench stays deterministic.

State machine (ECU-S01..S08): INIT -(power-up done, first timer tick)-> READY -(valid GAP_CMD)->
ACTIVE -(command timeout, invalid command, plant timeout)-> SAFE -(valid GAP_CMD)-> ACTIVE. SAFE is
the valve fully open: the smallest damping, never a stiff suspension the car did not ask for.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, NamedTuple

from firmware_sim.defects import (
    BABBLE_FRAMES,
    CLEAN,
    LATE_ANSWER_PERIODS,
    LATE_SAFE_FACTOR,
    SLOW_TRACKING_TAU,
    Defects,
)
from firmware_sim.hal import ValveDriver, ValveReading
from hil.contract.codec import load_database
from hil.contract.enums import Clock, Command, EcuFault, EcuState, Mode
from hil.runtime.node import READY, RUNNING, STOPPED, Node, version_parts

MODES = frozenset(int(m) for m in Mode)


class EcuParams(NamedTuple):
    """The ECU's calibration."""

    period: float              # bus tick = PLANT_STATE cycle [s]
    safe_after_cycles: int     # command watchdog, in PLANT_STATE frames; plant watchdog, periods
    plant_watchdog: bool       # wall-time watchdog on PLANT_STATE, until a START says the clock


class CommandRules(NamedTuple):
    """What the contract allows in a GAP_CMD, from the DBC and the valve's range."""

    gap_min: float
    gap_max: float
    tick_window: int           # |GAP_CMD.TICK - newest PLANT_STATE.TICK| allowed
    vx_limit: float            # PLANT_STATE.VX at this magnitude is at its DBC limit

    @classmethod
    def for_valve(cls, driver: ValveDriver, safe_after_cycles: int) -> CommandRules:
        db = load_database()
        half = db.get_message_by_name("GAP_CMD").get_signal_by_name("GAP_REF").scale / 2
        vx = db.get_message_by_name("PLANT_STATE").get_signal_by_name("VX")
        return cls(driver.limits.gap_min - half, driver.limits.gap_open + half, safe_after_cycles,
                   min(abs(vx.minimum), abs(vx.maximum)))


class EcuNode(Node):
    name = "ECU"
    rx = ("GAP_CMD", "PLANT_STATE", "BENCH_CONTROL")
    # PLANT_STATE releases the control task; a GAP_CMD is only validated and stored for it, so
    # it is handled at the next PLANT_STATE or timer tick (in bus order, at its receive time).
    wakes = ("PLANT_STATE", "BENCH_CONTROL")

    def __init__(self, params: EcuParams, valve: ValveDriver, defects: Defects = CLEAN) -> None:
        super().__init__(params.period)
        self.p = params
        self.valve = valve
        self.defects = defects
        self.rx_policy = defects.rx_policy
        self.rules = CommandRules.for_valve(valve, params.safe_after_cycles)
        self.gap_open = valve.limits.gap_open
        self.watchdog_limit = params.safe_after_cycles * (LATE_SAFE_FACTOR if defects.late_safe else 1)
        # ECU-S05 (c): armed in real time only; each BENCH_CONTROL start says which clock runs
        self.plant_watchdog = params.plant_watchdog
        self.crashed = False
        self.ecu_state = EcuState.INIT
        self.safe_reason = EcuFault.NONE
        self.fault = EcuFault.NONE
        # the newest valid command
        self.has_command = False
        self.mode = Mode.OPEN
        self.gap_ref = self.gap_open
        self.hold_ref = self.gap_open
        self.holding = False        # in a hold since its first command (ECU-M03)
        self.applied_ref = self.gap_open
        self.stuck_ref = math.nan
        self.vx = 0.0
        self.vx_at_limit = False
        self.plant_tick = -1
        self.frames_since_cmd = 0
        self.last_rx = math.inf
        self.reading = ValveReading(self.gap_open, 0.0, 0.0)
        self.stale_commands = 0
        self.invalid_commands = 0
        self.periods = 0
        self.pending: deque[tuple[float, dict[str, Any]]] = deque()
        self.next_extra_hb = 0.0

    # --- RX handlers -------------------------------------------------------------------------
    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        if self.crashed:
            return
        self.last_rx = now                       # any accepted frame feeds the plant watchdog
        if name == "PLANT_STATE":
            self._rx_plant_state(values, now)
        elif name == "GAP_CMD":
            self._rx_gap_cmd(values)
        elif name == "BENCH_CONTROL":
            self.bench_control(values)

    def bench_control(self, values: dict[str, Any]) -> None:
        """BENCH_CONTROL as every node takes it; a start also says the bench's clock: the plant
        watchdog (ECU-S05 c) is armed in real time only, in any state (on a bus the ECU runs on
        between the runs of a session and sees each one's start)."""
        if values["COMMAND"] == Command.START:
            self.plant_watchdog = int(values["CLOCK"]) == Clock.REALTIME
        super().bench_control(values)

    def _rx_plant_state(self, values: dict[str, Any], now: float) -> None:
        if self.ecu_state == EcuState.INIT:
            return                                          # ECU-S01: no answer before READY
        if self.defects.crash:
            self.crashed = True                             # stops here: nothing is sent again
            return
        self.vx = values["VX"]
        self.vx_at_limit = abs(self.vx) >= self.rules.vx_limit      # ECU-F06
        self.plant_tick = int(values["TICK"])
        self.frames_since_cmd += 1
        if self.frames_since_cmd > self.watchdog_limit and self.ecu_state != EcuState.SAFE:
            self._enter_safe(EcuFault.COMMAND_TIMEOUT)             # ECU-S05
        self._control_task(self._reference(), self.plant_tick, now)

    def _rx_gap_cmd(self, values: dict[str, Any]) -> None:
        if self.ecu_state == EcuState.INIT:
            return
        tick = int(values["TICK"])
        if abs(tick - self.plant_tick) > self.rules.tick_window:
            self.stale_commands += 1                                # ECU-C03: not valid, ignored
            return
        mode, gap_ref = int(values["MODE"]), float(values["GAP_REF"])
        if mode not in MODES or (mode != Mode.OPEN
                                 and not self.rules.gap_min <= gap_ref <= self.rules.gap_max):
            self.invalid_commands += 1                              # ECU-C04
            self._enter_safe(EcuFault.COMMAND_INVALID)
            return
        if mode == Mode.HOLD and not self.holding:
            self.hold_ref = gap_ref                                 # ECU-M03: latched on entry
        self.holding = mode == Mode.HOLD
        self.has_command, self.mode, self.gap_ref = True, Mode(mode), gap_ref
        self.frames_since_cmd = 0
        if self.ecu_state == EcuState.SAFE and self.defects.stuck_safe:
            return
        if self.ecu_state != EcuState.ACTIVE:                       # ECU-S03, ECU-S07
            self.ecu_state, self.safe_reason = EcuState.ACTIVE, EcuFault.NONE

    def _reference(self) -> float:
        """The GAP reference of this period (ECU-M01..M03, ECU-S06)."""
        if self.ecu_state != EcuState.ACTIVE or self.mode == Mode.OPEN:
            return self.gap_open
        return self.hold_ref if self.mode == Mode.HOLD else self.gap_ref

    # --- timer tick --------------------------------------------------------------------------
    def on_tick(self, now: float) -> None:
        if self.crashed:
            return
        if self.ecu_state == EcuState.INIT:
            self.ecu_state = EcuState.READY                         # ECU-S02
            if self.state != RUNNING:
                self.state = READY
            return
        silent = (self.plant_watchdog
                  and now - self.last_rx > self.p.safe_after_cycles * self.period)
        if silent and self.ecu_state == EcuState.ACTIVE:
            self._enter_safe(EcuFault.PLANT_TIMEOUT)                # ECU-S05
        # The timer stands in for PLANT_STATE only while the bus is silent: once frames are back
        # (the plant resumed, or a new run's START), PLANT_STATE releases the periods again, and a
        # timer period then would be a second answer to its TICK (ECU-T01). SAFE stays until a
        # valid GAP_CMD (ECU-S07).
        if silent and self.ecu_state == EcuState.SAFE and self.safe_reason == EcuFault.PLANT_TIMEOUT:
            self._control_task(self.gap_open, self.plant_tick, now)
        while self.pending and self.pending[0][0] <= now:
            self.send("ECU_STATUS", self.pending.popleft()[1])
        if self.defects.wrong_heartbeat_cycle and now >= self.next_extra_hb:
            self._extra_heartbeat()
            self.next_extra_hb = now + 0.05

    # --- control task and TX -----------------------------------------------------------------
    def _enter_safe(self, reason: EcuFault) -> None:
        if self.defects.never_safe:
            return
        # SAFE ends a hold: the first hold command after it latches its own GAP_REF (ECU-M03)
        self.ecu_state, self.safe_reason, self.holding = EcuState.SAFE, reason, False

    def _control_task(self, gap_ref: float, tick: int, now: float) -> None:
        gap_ref = self._defective_reference(gap_ref)
        self.applied_ref = gap_ref
        self.reading = self.valve.run_period(gap_ref, self.vx)
        self.periods += 1
        self.fault = self._fault_code()
        status = {"STATE": self.ecu_state, "FAULT": self.fault, "TICK": tick,
                  "GAP": self.reading.gap, "F_VALVE": self.reading.f_valve, "F_PZT": self.reading.f_pzt}
        if self.defects.late_answer:
            self.pending.append((now + LATE_ANSWER_PERIODS * self.period, status))
            return
        for _ in range(BABBLE_FRAMES if self.defects.babble else 1):
            self.send("ECU_STATUS", status)

    def _fault_code(self) -> EcuFault:
        """FAULT of this period: the SAFE reason, else out_of_range, else force_limit (ECU-F01)."""
        if self.ecu_state == EcuState.SAFE:
            return self.safe_reason
        if self.vx_at_limit:
            return EcuFault.OUT_OF_RANGE
        if abs(self.reading.f_pzt) >= self.valve.limits.force_limit:
            return EcuFault.FORCE_LIMIT
        return EcuFault.NONE

    def _defective_reference(self, gap_ref: float) -> float:
        if self.defects.gap_stuck:
            if math.isnan(self.stuck_ref) and self.has_command:
                self.stuck_ref = gap_ref
            return gap_ref if math.isnan(self.stuck_ref) else self.stuck_ref
        if self.defects.slow_tracking:
            a = self.period / (self.period + SLOW_TRACKING_TAU)
            return self.applied_ref + a * (gap_ref - self.applied_ref)
        return gap_ref

    def _extra_heartbeat(self) -> None:
        major, minor = version_parts()
        self.send("HEARTBEAT_ECU", {"STATE": self.state, "VERSION_MAJOR": major,
                                    "VERSION_MINOR": minor, "E2E_ERRORS": 0, "LOST_FRAMES": 0,
                                    "LATE_TICKS": 0})

    def finished(self) -> bool:
        return self.state == STOPPED or self.crashed
