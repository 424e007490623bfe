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

Diagnostics (docs/diagnostics.md): the UDS server (:mod:`firmware_sim.uds`) runs in the RX
handler of the diagnostic frames and in the tick; the fault memory (:mod:`firmware_sim.dtc`) is
fed by the monitors at the end of each control period (one evaluation per period; the E2E
monitors once per ``E2E_WINDOW``). An ECUReset goes back to INIT for the description's
``init_time``; the calibration (PID gains, the command watchdog) and the fault memory stay.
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
from firmware_sim.dtc import DtcMemory
from firmware_sim.hal import ValveDriver, ValveReading
from firmware_sim.uds import ROUTINE_FAILED, ROUTINE_PASSED, ROUTINE_RUNNING, UdsServer
from hil.contract.codec import PDU, load_database
from hil.contract.diagnostics import Did, Routine, load_description
from hil.contract.enums import Clock, Command, EcuFault, EcuState, Mode
from hil.runtime.node import INIT, READY, RUNNING, STOPPED, Node, version_parts

MODES = frozenset(int(m) for m in Mode)
#: The E2E monitors' window [s]: failed when a message had more than the description's
#: ``e2e_error_threshold`` E2E errors in one window (HEARTBEAT_ECU's cycle).
E2E_WINDOW = 0.1
#: E2E monitor of each received message: (DTC name, message).
E2E_MONITORS = (("e2e_gap_cmd", "GAP_CMD"), ("e2e_plant_state", "PLANT_STATE"),
                ("e2e_bench_control", "BENCH_CONTROL"))
#: The faults whose DTC mirrors the SAFE reason.
SAFE_DTCS = {EcuFault.COMMAND_TIMEOUT: "command_timeout", EcuFault.COMMAND_INVALID: "command_invalid",
             EcuFault.PLANT_TIMEOUT: "plant_timeout"}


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
    rx = ("GAP_CMD", "PLANT_STATE", "BENCH_CONTROL", "DIAG_REQ_PHYS", "DIAG_REQ_FUNC")
    # PLANT_STATE releases the control task; a GAP_CMD is only validated and stored for it, so
    # it is handled at the next PLANT_STATE or timer tick (in bus order, at its receive time).
    # A diagnostic frame waits for the next wake-up too (a tick at the latest: 1 ms, far inside
    # P2), so that a tester costs the control loop no wake-up of its own.
    wakes = ("PLANT_STATE", "BENCH_CONTROL")
    DIAG_RX = ("DIAG_REQ_PHYS", "DIAG_REQ_FUNC")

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
        # --- diagnostics
        self.diag = load_description()
        self.init_until = -math.inf
        self.dtcs = DtcMemory({d.name: d.code for d in self.diag.dtcs}, self.diag.confirm_periods,
                              never_confirm=defects.dtc_never_confirmed,
                              keep_on_clear=defects.clear_not_clearing)
        db = load_database()
        ids = {n: db.get_message_by_name(n).frame_id for n in (*self.DIAG_RX, self.diag.response)}
        self.uds = UdsServer(self.diag, self, self.dtcs,
                             lambda data: self.send(self.diag.response, {PDU: data}), ids, defects)
        self.tracking_run = 0
        self.next_e2e = -math.inf
        self.e2e_seen: dict[str, int] = {}
        self.routine: Routine | None = None
        self.routine_state: dict[str, Any] | None = None
        self.routine_ticks = 0

    # --- RX handlers -------------------------------------------------------------------------
    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        if self.crashed:
            return
        if name in self.DIAG_RX:
            if self.ecu_state != EcuState.INIT:                     # ECU-D01: no server in INIT
                self.uds.frame(name, values[PDU], now)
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
        between the runs of a session and sees each one's start). A run is the fault memory's
        operation cycle (ECU-D22)."""
        if values["COMMAND"] == Command.START:
            self.plant_watchdog = int(values["CLOCK"]) == Clock.REALTIME
        before = self.state
        super().bench_control(values)
        if self.state == RUNNING and before != RUNNING:
            self.dtcs.start_cycle()
            self.next_e2e = -math.inf
            if self.routine_state is not None and self.routine_state["status"] == ROUTINE_RUNNING:
                self.stop_routine()                                 # a run takes the valve back
        elif values["COMMAND"] == Command.STOP and before == RUNNING:
            self.dtcs.end_cycle()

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
            if now < self.init_until:                               # ECU-D05: after ECUReset
                return
            self.ecu_state = EcuState.READY                         # ECU-S02
            if self.state != RUNNING:
                self.state = READY
            return
        self.uds.tick(now)
        if self.routine_state is not None and self.routine_state["status"] == ROUTINE_RUNNING:
            self._routine_period()
        if self.state == RUNNING and now >= self.next_e2e:
            self._e2e_monitors(now)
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
        self._monitors()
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

    # --- fault monitors (ECU-D20..D27) ------------------------------------------------------
    def _snapshot(self) -> dict[int, Any]:
        return {did: self.did_values(self.diag.dids[did]) for did in self.diag.snapshot_dids}

    def _monitors(self) -> None:
        """One evaluation of every period monitor, at the end of a control period."""
        report, snap = self.dtcs.report, self._snapshot
        for reason, name in SAFE_DTCS.items():
            report(name, self.ecu_state == EcuState.SAFE and self.safe_reason == reason, snap)
        report("force_limit", abs(self.reading.f_pzt) >= self.valve.limits.force_limit, snap)
        report("out_of_range", self.vx_at_limit, snap)
        tracking = self.ecu_state == EcuState.ACTIVE and self.mode != Mode.OPEN
        off = tracking and abs(self.reading.gap - self.applied_ref) > self.diag.tracking_tolerance
        self.tracking_run = self.tracking_run + 1 if off else 0
        if tracking:
            report("gap_tracking", self.tracking_run >= self.diag.tracking_periods, snap)

    def _e2e_errors(self) -> dict[str, int]:
        per = self.receive_stats().get("per_message", {})
        return {m: sum(per.get(m, {}).get(k, 0) for k in ("crc_errors", "repeated", "malformed"))
                for _, m in E2E_MONITORS}

    def _e2e_monitors(self, now: float) -> None:
        errors = self._e2e_errors()
        if self.next_e2e > -math.inf:
            for name, message in E2E_MONITORS:
                grew = errors[message] - self.e2e_seen.get(message, 0)
                self.dtcs.report(name, grew > self.diag.e2e_error_threshold, self._snapshot)
        self.e2e_seen = errors
        self.next_e2e = now + E2E_WINDOW

    # --- what the UDS server asks of the ECU (firmware_sim.uds.EcuServices) ---------------
    def did_values(self, did: Did) -> dict[str, Any]:
        name = did.name
        if name == "part_number":
            return {"text": self.diag.part_number}
        if name == "serial_number":
            return {"text": self.diag.serial}
        if name == "software_version":
            major, minor = version_parts()
            return {"major": major, "minor": minor}
        if name == "gap":
            return {"value": self.reading.gap}
        if name == "gap_ref":
            return {"value": self.applied_ref}
        if name == "ecu_state":
            return {"state": int(self.ecu_state), "fault": int(self.fault)}
        if name == "e2e_errors":
            e = self._e2e_errors()
            return {"bench_control": min(e["BENCH_CONTROL"], 0xFFFF),
                    "plant_state": min(e["PLANT_STATE"], 0xFFFF), "gap_cmd": min(e["GAP_CMD"], 0xFFFF)}
        if name == "tick":
            return {"value": max(self.plant_tick, 0)}
        if name == "vx":
            return {"value": self.vx}
        if name == "pid_gains":
            return dict(zip(("kp", "ki", "kd"), self.valve.gains(), strict=True))
        if name == "safe_watchdog":
            return {"value": self.p.safe_after_cycles}
        raise KeyError(name)

    def write_calibration(self, did: Did, values: dict[str, Any]) -> None:
        if did.name == "pid_gains":
            self.valve.set_gains(values["kp"], values["ki"], values["kd"])
        elif did.name == "safe_watchdog":
            n = int(values["value"])
            self.p = self.p._replace(safe_after_cycles=n)
            self.watchdog_limit = n * (LATE_SAFE_FACTOR if self.defects.late_safe else 1)
        else:
            raise KeyError(did.name)

    def can_reset(self) -> bool:
        return self.state != RUNNING

    def restart(self, now: float) -> None:
        """ECUReset: back to INIT for ``init_time``, the volatile state lost (ECU-D05)."""
        self.ecu_state, self.safe_reason, self.fault = EcuState.INIT, EcuFault.NONE, EcuFault.NONE
        self.state = INIT
        self.init_until = now + self.diag.init_time
        self.has_command, self.mode = False, Mode.OPEN
        self.gap_ref = self.hold_ref = self.applied_ref = self.gap_open
        self.frames_since_cmd, self.plant_tick, self.tracking_run = 0, -1, 0
        self.routine, self.routine_state = None, None

    def can_run_routine(self) -> bool:
        return self.state != RUNNING and self.ecu_state in (EcuState.READY, EcuState.SAFE)

    def start_routine(self, routine: Routine) -> None:
        self.routine, self.routine_ticks = routine, 0
        self.routine_state = {"status": ROUTINE_RUNNING, "steps_done": 0, "worst_error": 0.0}

    def stop_routine(self) -> None:
        if self.routine_state is not None and self.routine_state["status"] == ROUTINE_RUNNING:
            self.routine_state["status"] = ROUTINE_FAILED

    def routine_result(self) -> dict[str, Any] | None:
        return None if self.routine_state is None else dict(self.routine_state)

    def _routine_period(self) -> None:
        """One period of the valve self-test: the GAP sweep, each step's GAP at its end."""
        r, st = self.routine, self.routine_state
        per_step = max(1, round(r.step_time / self.period))
        ref = r.steps[st["steps_done"]]
        self.applied_ref = ref
        self.reading = self.valve.run_period(ref, 0.0)
        self.routine_ticks += 1
        if self.routine_ticks % per_step == 0:
            error = abs(self.reading.gap - ref)
            st["worst_error"] = max(st["worst_error"], error)
            st["steps_done"] += 1
            if st["steps_done"] == len(r.steps):
                st["status"] = ROUTINE_PASSED if st["worst_error"] <= r.tolerance else ROUTINE_FAILED
