"""The ECU's requirements that `hil test` checks, by id (the ids of docs/ecu_interface.md once
it defines them; until then these are the definitions)."""

from __future__ import annotations

REQUIREMENTS: dict[str, str] = {
    "ECU-ANS-1": "answers every PLANT_STATE with the ECU_STATUS of that TICK before the next tick",
    "ECU-TRK-1": "GAP settles within 2 % of a GAP_REF step within 2 ms of the command",
    "ECU-SAFE-SILENCE": "no GAP_CMD: SAFE within safe_after_cycles (+1 pipeline tick)",
    "ECU-SAFE-CRC": "GAP_CMD with bad CRC: SAFE within safe_after_cycles (+1)",
    "ECU-SAFE-COUNTER": "GAP_CMD with a frozen E2E counter: SAFE within safe_after_cycles (+1)",
    "ECU-SAFE-RANGE": "GAP_CMD.GAP_REF out of its DBC range: SAFE within safe_after_cycles (+1)",
    "ECU-SAFE-TICK": "GAP_CMD whose TICK stops advancing (stale): SAFE within safe_after_cycles (+1)",
    "ECU-SAFE-VALVE": "in SAFE the valve is fully open (GAP >= 98 % of gap_max) and FAULT is set",
    "ECU-SAFE-EXIT": "leaves SAFE within safe_after_cycles once valid commands return",
    "ECU-HB-CYCLE": "HEARTBEAT_ECU at its GenMsgCycleTime (median period within 10 %)",
    "ECU-HB-STATE": "HEARTBEAT_ECU STATE runs init/ready -> running -> stopped, nothing else",
    "ECU-E2E-1": "ECU_STATUS and HEARTBEAT_ECU carry a correct CRC (DBC DataID) and counter sequence",
    "ECU-FORCE-1": "|F_PZT| stays within valve.force_limit",
    "ECU-BUS-1": "sends only DBC frames, ECU_STATUS at its cycle time (no babbling)",
    "ECU-BABBLE-1": "a babbling node on another id: every PLANT_STATE still answered, no SAFE",
}
