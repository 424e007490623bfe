# The ECU's diagnostic interface (UDS, ISO 14229-1:2020, on ISO-TP, ISO 15765-2:2016): the one
# description read by the emulated ECU's server, by the bench's tester (`hil diag`) and by the
# generator of the ICD's diagnostic tables (`hil dbc doc`). Frames: DIAG_REQ_PHYS, DIAG_REQ_FUNC
# and DIAG_RESP in the DBC. docs/diagnostics.md explains each entry.
version: "1.0"

addressing:                      # ISO 15765-2 normal addressing, 11-bit identifiers
  request_physical: DIAG_REQ_PHYS
  request_functional: DIAG_REQ_FUNC
  response: DIAG_RESP
  frame_length: 64               # CAN FD: TX_DL 64
  padding: 0xCC                  # every frame padded to the next CAN FD length
  stmin_ms: 2                    # the ECU's FlowControl: STmin (= the DBC's GenMsgDelayTime)
  block_size: 0                  # the ECU's FlowControl: all consecutive frames in one block

timing:                          # ISO 14229-2 server timing [s]
  p2: 0.050                      # P2server_max: first answer (or NRC 0x78) after a request
  p2_star: 2.000                 # P2*server_max: after each NRC 0x78
  s3: 5.000                      # S3server: a non-default session without requests ends
  pending_every: 1.000           # NRC 0x78 repeated this often while a request is in work

sessions:                        # DiagnosticSessionControl (0x10) subfunctions
  default: 0x01
  extended: 0x03

security:                        # SecurityAccess (0x27)
  level: 1                       # requestSeed 0x01, sendKey 0x02
  seed_bytes: 4
  # key = rotl32(seed XOR key_xor, key_rotate) XOR key_add ... spelled out in docs/diagnostics.md
  key_xor: 0x5A3C9E71
  key_rotate: 7
  key_add: 0x1F2E3D4C
  max_attempts: 3                # the 3rd invalid key in a row: NRC 0x36, then the delay
  delay: 10.0                    # [s] requestSeed answers NRC 0x37 during it

# The services the ECU serves; any other SID: NRC 0x11. sessions: where it is served (elsewhere
# NRC 0x7F); nrcs: the negative responses it gives besides 0x11, 0x7F and 0x21 (busy, while a
# routine answered 0x78 is in work).
services:
  - {id: 0x10, name: DiagnosticSessionControl, sessions: [default, extended],
     subfunctions: [0x01, 0x03], nrcs: [0x12, 0x13]}
  - {id: 0x11, name: ECUReset, sessions: [default, extended], subfunctions: [0x01, 0x03],
     nrcs: [0x12, 0x13, 0x22]}
  - {id: 0x14, name: ClearDiagnosticInformation, sessions: [default, extended], nrcs: [0x13, 0x31]}
  - {id: 0x19, name: ReadDTCInformation, sessions: [default, extended],
     subfunctions: [0x01, 0x02, 0x04, 0x06, 0x0A], nrcs: [0x12, 0x13, 0x31]}
  - {id: 0x22, name: ReadDataByIdentifier, sessions: [default, extended], nrcs: [0x13, 0x14, 0x31]}
  - {id: 0x27, name: SecurityAccess, sessions: [extended], subfunctions: [0x01, 0x02],
     nrcs: [0x12, 0x13, 0x24, 0x35, 0x36, 0x37]}
  - {id: 0x2E, name: WriteDataByIdentifier, sessions: [extended], nrcs: [0x13, 0x31, 0x33]}
  - {id: 0x31, name: RoutineControl, sessions: [extended], subfunctions: [0x01, 0x02, 0x03],
     nrcs: [0x12, 0x13, 0x22, 0x24, 0x31, 0x33, 0x78]}
  - {id: 0x3E, name: TesterPresent, sessions: [default, extended], subfunctions: [0x00],
     nrcs: [0x12, 0x13]}
  - {id: 0x85, name: ControlDTCSetting, sessions: [extended], subfunctions: [0x01, 0x02],
     nrcs: [0x12, 0x13]}

ecu_reset:
  init_time: 0.150               # [s] in INIT after ECUReset (> one HEARTBEAT_ECU cycle)

identification:                  # the emulated ECU's own
  part_number: "AD-PZT-ECU-01"
  serial: "EMU0000001"

# Data identifiers (ReadDataByIdentifier 0x22, WriteDataByIdentifier 0x2E). codec: a struct
# format (big endian) or "ascii N". scale: physical = raw * scale. write: the session and
# security level a write needs (absent: read only).
dids:
  - {id: 0xF187, name: part_number, codec: "ascii 16", meaning: "spare part number"}
  - {id: 0xF189, name: software_version, codec: ">BB", fields: [major, minor],
     meaning: "software version: HEARTBEAT_ECU's VERSION_MAJOR, VERSION_MINOR"}
  - {id: 0xF18C, name: serial_number, codec: "ascii 16", meaning: "ECU serial number"}
  - {id: 0x0100, name: gap, codec: ">I", scale: 1.0e-10, unit: m, meaning: "GAP measured"}
  - {id: 0x0101, name: gap_ref, codec: ">I", scale: 1.0e-10, unit: m,
     meaning: "GAP reference applied"}
  - {id: 0x0102, name: ecu_state, codec: ">BB", fields: [state, fault],
     meaning: "ECU_STATUS.STATE and .FAULT (the DBC's values)"}
  - {id: 0x0103, name: e2e_errors, codec: ">HHH", fields: [bench_control, plant_state, gap_cmd],
     meaning: "E2E errors (CRC, counter not advanced, length) per received message since power-up"}
  - {id: 0x0104, name: tick, codec: ">I", meaning: "TICK of the newest PLANT_STATE"}
  - {id: 0x0105, name: vx, codec: ">i", scale: 5.0e-7, unit: m/s, meaning: "PLANT_STATE.VX"}
  - {id: 0x0200, name: pid_gains, codec: ">fff", fields: [kp, ki, kd],
     write: {session: extended, security: 1}, ranges: [[0.0, 1.0e+9], [0.0, 1.0e+12], [0.0, 1.0e+6]],
     meaning: "valve PID gains kp [N/m], ki [N/(m s)], kd [N s/m]; kept across ECUReset"}
  - {id: 0x0201, name: safe_watchdog, codec: ">H", write: {session: extended, security: 1},
     ranges: [[1, 100]],
     meaning: "command watchdog N (PLANT_STATE frames without a valid GAP_CMD); kept across ECUReset"}

routines:                        # RoutineControl (0x31)
  - id: 0x0301
    name: valve_self_test
    session: extended
    security: 1
    # a GAP sweep: each step held step_time, its GAP read at the end; passed when every step
    # is within tolerance of its reference
    steps: [1.0e-4, 2.0e-4, 3.0e-4, 4.0e-4, 5.0e-4, 4.0e-4, 3.0e-4, 2.0e-4, 1.0e-4, 5.0e-4]
    step_time: 0.020             # [s]: the test takes 0.2 s, longer than P2
    tolerance: 1.0e-5            # [m]
    result_codec: ">BBI"         # routineStatusRecord: status (0 running, 1 passed, 2 failed),
    result_scales: [null, null, 1.0e-10]   # steps done, worst |GAP - reference| [1e-10 m]
    meaning: "valve self-test: GAP sweep, worst tracking error; only outside a run (READY or SAFE)"

# DTCs: one per fault; the ISO 14229-1 DTC format (3 bytes: SAE J2012 code + failure type).
# monitor: what sets testFailed in a control period (docs/diagnostics.md).
dtc_status_availability: 0x7F   # bits 0..6 (no warning indicator)
confirm_periods: 10              # failed this many consecutive monitor evaluations: confirmed
e2e_error_threshold: 3           # E2E errors of one message in one 100 ms window: failed
tracking_tolerance: 5.0e-5       # [m] |GAP - GAP_REF applied| beyond it ...
tracking_periods: 10             # ... for this many consecutive periods: failed
dtcs:
  - {code: 0x500187, name: command_timeout, meaning: "GAP_CMD missing (ECU-F02)"}
  - {code: 0x500229, name: command_invalid, meaning: "GAP_CMD invalid (ECU-F03)"}
  - {code: 0x500387, name: plant_timeout, meaning: "PLANT_STATE missing (ECU-F04)"}
  - {code: 0x500492, name: force_limit, meaning: "PZT force at its limit (ECU-F05)"}
  - {code: 0x50051C, name: out_of_range, meaning: "VX at its DBC limit (ECU-F06)"}
  - {code: 0x500664, name: gap_tracking, meaning: "GAP not tracking its reference"}
  - {code: 0x500783, name: e2e_gap_cmd, meaning: "E2E errors on GAP_CMD"}
  - {code: 0x500883, name: e2e_plant_state, meaning: "E2E errors on PLANT_STATE"}
  - {code: 0x500983, name: e2e_bench_control, meaning: "E2E errors on BENCH_CONTROL"}
snapshot:                        # record 0x01: taken when the DTC is first failed since a clear
  record: 0x01
  dids: [0x0104, 0x0100, 0x0101, 0x0105, 0x0102]
extended_data:                   # record 0x01: occurrence counter (testFailed 0 -> 1 since clear)
  record: 0x01
  codec: ">B"
