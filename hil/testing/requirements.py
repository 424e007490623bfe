"""The ECU requirements `hil test` checks, by the ids of docs/ecu_interface.md (ECU-xxx), each in
a line; the document states them whole (tests/test_ecu_interface.py keeps the two the same)."""

from __future__ import annotations

REQUIREMENTS: dict[str, str] = {
    "ECU-T01": "answers every PLANT_STATE with exactly one ECU_STATUS echoing its TICK; answers stop: FAIL",
    "ECU-T02": "ECU_STATUS k is on the bus within one tick of PLANT_STATE k (lateness charged here only)",
    "ECU-T03": "HEARTBEAT_ECU every 100 ms (GenMsgCycleTime), STATE init/ready -> running -> stopped",
    "ECU-T04": "sends nothing but its DBC frames, ECU_STATUS once per tick",
    "ECU-S01": "in INIT nothing is answered: no ECU_STATUS with STATE init",
    "ECU-S02": "READY at the end of power-up: the run's first PLANT_STATE is answered",
    "ECU-S03": "READY -> ACTIVE at the first valid GAP_CMD",
    "ECU-S04": "READY: STATE ready, FAULT per ECU-F01, the valve fully open",
    "ECU-S05": "SAFE: (a) watchdog after N PLANT_STATEs, from READY too; (b) invalid command, in SAFE "
               "too; (c) plant silent, real time only",
    "ECU-S06": "in SAFE the valve is fully open (GAP >= 98 % of gap_max) and FAULT is the reason",
    "ECU-S07": "SAFE -> ACTIVE at the next valid GAP_CMD (FAIL if SAFE was never entered)",
    "ECU-S08": "BENCH_CONTROL stop: heartbeat STATE stopped",
    "ECU-C01": "the newest valid GAP_CMD applied: GAP_CMD k - 1 in the period of PLANT_STATE k",
    "ECU-C02": "GAP_REF at gap_min or gap_max is valid",
    "ECU-C03": "GAP_CMD with a stale TICK is ignored: the watchdog takes the ECU SAFE",
    "ECU-C04": "GAP_REF outside the valve's range or an unknown MODE: invalid, SAFE at once",
    "ECU-C05": "C_OPT is not used by the ECU",
    "ECU-M01": "open: the valve fully open, GAP_REF neither used nor checked",
    "ECU-M02": "active: a GAP_REF step settles within the 2 % band in pid.settling_time (2 ms)",
    "ECU-M03": "hold keeps the GAP_REF that entered it; after SAFE a hold latches anew",
    "ECU-F01": "FAULT precedence: the SAFE reason, else out_of_range, else force_limit, else none",
    "ECU-F02": "command_timeout on a watchdog SAFE, cleared by the next valid GAP_CMD",
    "ECU-F03": "command_invalid on an invalid GAP_CMD, cleared by the next valid one",
    "ECU-F04": "plant_timeout only by the wall-time watchdog: never in lockstep",
    "ECU-F05": "|F_PZT| never exceeds valve.force_limit",
    "ECU-F06": "out_of_range while |VX| >= 4 m/s (the limit included), control goes on",
    "ECU-E01": "its frames carry the E2E profile 11 CRC under the DBC's DataID",
    "ECU-E02": "its counter advances by one per frame of each message",
    "ECU-E03": "GAP_CMD with a bad CRC is dropped: the ECU goes SAFE as on silence",
    "ECU-E04": "a frame of the wrong length is dropped and counted",
    "ECU-E05": "GAP_CMD with a frozen counter is not new: the ECU goes SAFE as on silence",
    "ECU-E06": "counter gaps counted lost (LOST_FRAMES); a run's start forgets the last counters",
    "ECU-E07": "a scaled signal beyond its DBC range is replaced by its limit and used",
    "ECU-E08": "more than 3 cycle times without a frame is a timeout: the next one resynchronizes",
    "ECU-E09": "HEARTBEAT_ECU.E2E_ERRORS counts the frames dropped by E03, E04, E05",
    "ECU-B01": "a babbling node on another id: every PLANT_STATE still answered, no SAFE",
}
