"""The ECU requirements `hil test` checks, by the ids of docs/ecu_interface.md (ECU-xxx); the one
id that document has no statement for (a babbling node elsewhere on the bus) is defined here."""

from __future__ import annotations

REQUIREMENTS: dict[str, str] = {
    "ECU-T01": "answers every PLANT_STATE with exactly one ECU_STATUS echoing its TICK",
    "ECU-T02": "ECU_STATUS k is on the bus within one tick of PLANT_STATE k",
    "ECU-T03": "HEARTBEAT_ECU every 100 ms (GenMsgCycleTime), STATE init/ready -> running -> stopped",
    "ECU-T04": "sends nothing but its DBC frames, ECU_STATUS once per tick",
    "ECU-M02": "active: a GAP_REF step settles within the 2 % band in pid.settling_time (2 ms)",
    "ECU-S05": "no valid GAP_CMD for N = bench.safe_after_cycles PLANT_STATEs: SAFE (+1 pipeline tick)",
    "ECU-E03": "GAP_CMD with a bad CRC is dropped: the ECU goes SAFE as on silence",
    "ECU-E05": "GAP_CMD with a frozen counter is not new: the ECU goes SAFE as on silence",
    "ECU-C04": "GAP_REF outside the valve's range is invalid: SAFE at once (command_invalid)",
    "ECU-C03": "GAP_CMD with a stale TICK is ignored: the watchdog takes the ECU SAFE",
    "ECU-S06": "in SAFE the valve is fully open (GAP >= 98 % of gap_max) and FAULT is the reason",
    "ECU-S07": "SAFE -> ACTIVE at the next valid GAP_CMD",
    "ECU-E01": "its frames carry the E2E profile 11 CRC under the DBC's DataID",
    "ECU-E02": "its counter advances by one per frame of each message",
    "ECU-F05": "|F_PZT| never exceeds valve.force_limit",
    "ECU-B01": "a babbling node on another id: every PLANT_STATE still answered, no SAFE",
}
