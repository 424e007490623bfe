"""The ECU's UDS server against ISO 14229-1:2020 (codes, timing, state machines) and the
description (hil/contract/diagnostics.yaml): every negative response code it gives, sessions with
P2/P2* and S3, SecurityAccess with its delay, response pending, ECUReset, calibration, and the
fault memory. Answers are checked as bytes (the standard's layout) and through udsoncan's client
parsing. ECU-D statements of docs/ecu_interface.md."""

from __future__ import annotations

import struct
import time

import pytest
import udsoncan
from diag_helpers import DESC, Code, S, Wire, nrc
from test_ecu import TICK, gap_cmd

from firmware_sim.defects import Defects
from firmware_sim.dtc import CLEARED, CONFIRMED, PENDING, TEST_FAILED, TEST_FAILED_THIS_CYCLE
from hil.contract.enums import EcuState
from hil.runtime.node import INIT, READY

R = udsoncan.Request
DTC_TIMEOUT = DESC.dtc("command_timeout").code


def test_session_control_answers_p2_and_p2_star_and_relocks():
    """ECU-D02: 50 03 + P2 (ms) + P2* (10 ms); default -> extended -> default."""
    w = Wire()
    assert w.raw(bytes.fromhex("1003")) == [bytes.fromhex("5003") + struct.pack(">HH", 50, 200)]
    w.unlock()
    assert w.ecu.uds.unlocked
    assert w.raw(bytes.fromhex("1001")) == [bytes.fromhex("5001") + struct.pack(">HH", 50, 200)]
    assert not w.ecu.uds.unlocked
    # suppressPosRspMsgIndicationBit: no answer, the session changes all the same
    assert w.raw(bytes.fromhex("1083")) == [] and w.ecu.uds.session == 0x03


def test_s3_timeout_returns_to_default_and_tester_present_keeps_the_session():
    """ECU-D03: S3server 5000 ms without a request ends the extended session; TesterPresent
    (physical, or functional with suppressPosRsp as testers send it) restarts it."""
    w = Wire()
    w.extended()
    for _ in range(4):                                   # 12 s in extended, kept alive
        w.wait(3.0)
        assert w.raw(bytes.fromhex("3E80"), functional=True) == []
    assert w.raw(bytes.fromhex("3E00")) == [bytes.fromhex("7E00")]
    w.wait(DESC.s3 - 0.01)
    assert nrc(w.one(R(S.SecurityAccess, 1))) is None    # still extended at S3 - 10 ms
    w.wait(DESC.s3 + 0.01)
    assert w.ecu.uds.session == DESC.sessions["default"]
    assert nrc(w.one(R(S.SecurityAccess, 1))) == Code.ServiceNotSupportedInActiveSession


#: (request hex, setup, NRC): every negative response code of the description's services.
NRC_CASES = [
    ("99", "default", Code.ServiceNotSupported),
    ("2300", "default", Code.ServiceNotSupported),                 # ReadMemoryByAddress: not served
    ("2701", "default", Code.ServiceNotSupportedInActiveSession),
    ("2E020100 08", "default", Code.ServiceNotSupportedInActiveSession),
    ("31010301", "default", Code.ServiceNotSupportedInActiveSession),
    ("8502", "default", Code.ServiceNotSupportedInActiveSession),
    ("10", "default", Code.IncorrectMessageLengthOrInvalidFormat),
    ("1002", "default", Code.SubFunctionNotSupported),
    ("100300", "default", Code.IncorrectMessageLengthOrInvalidFormat),
    ("1102", "default", Code.SubFunctionNotSupported),
    ("110100", "default", Code.IncorrectMessageLengthOrInvalidFormat),
    ("14FFFF", "default", Code.IncorrectMessageLengthOrInvalidFormat),
    ("14123456", "default", Code.RequestOutOfRange),
    ("1903FF", "default", Code.SubFunctionNotSupported),
    ("1902", "default", Code.IncorrectMessageLengthOrInvalidFormat),
    ("1904123456 01", "default", Code.RequestOutOfRange),           # unknown DTC
    ("1904500187 02", "default", Code.RequestOutOfRange),           # unknown record
    ("1906500187 07", "default", Code.RequestOutOfRange),
    ("22F1", "default", Code.IncorrectMessageLengthOrInvalidFormat),
    ("22F18700", "default", Code.IncorrectMessageLengthOrInvalidFormat),
    ("221234", "default", Code.RequestOutOfRange),
    ("3E01", "default", Code.SubFunctionNotSupported),
    ("3E0000", "default", Code.IncorrectMessageLengthOrInvalidFormat),
    ("2703", "extended", Code.SubFunctionNotSupported),
    ("270100", "extended", Code.IncorrectMessageLengthOrInvalidFormat),
    ("2702000000", "extended", Code.IncorrectMessageLengthOrInvalidFormat),
    ("270200000000", "extended", Code.RequestSequenceError),        # a key before any seed
    ("2E0201", "extended", Code.IncorrectMessageLengthOrInvalidFormat),
    ("2E02010008", "extended", Code.SecurityAccessDenied),          # locked
    ("2E123400", "extended", Code.RequestOutOfRange),
    ("2EF187 41", "unlocked", Code.RequestOutOfRange),              # read only
    ("2E020100", "unlocked", Code.IncorrectMessageLengthOrInvalidFormat),
    ("2E02010000", "unlocked", Code.RequestOutOfRange),             # watchdog 0: out of range
    ("2E02010065", "unlocked", Code.RequestOutOfRange),             # watchdog 101
    ("3104", "extended", Code.SubFunctionNotSupported),
    ("310103", "extended", Code.IncorrectMessageLengthOrInvalidFormat),
    ("31011234", "extended", Code.RequestOutOfRange),
    ("31010301", "extended", Code.SecurityAccessDenied),
    ("3101030100", "unlocked", Code.IncorrectMessageLengthOrInvalidFormat),
    ("31030301", "unlocked", Code.RequestSequenceError),            # results before a start
    ("31020301", "unlocked", Code.RequestSequenceError),
    ("8503", "extended", Code.SubFunctionNotSupported),
    ("850100", "extended", Code.IncorrectMessageLengthOrInvalidFormat),
]


def _setup(w: Wire, setup: str) -> None:
    if setup in ("extended", "unlocked"):
        w.extended()
    if setup == "unlocked":
        w.unlock()


@pytest.mark.parametrize(("request_hex", "setup", "code"), NRC_CASES,
                         ids=[f"{c[0].replace(' ', '')}-{c[1]}" for c in NRC_CASES])
def test_every_malformed_unknown_locked_or_out_of_range_request_gets_its_nrc(request_hex, setup, code):
    """ECU-D04: 7F SID NRC, the standard's code for each case (ISO 14229-1:2020 Figure 5 order)."""
    w = Wire()
    _setup(w, setup)
    payload = bytes.fromhex(request_hex.replace(" ", ""))
    assert w.raw(payload) == [bytes((0x7F, payload[0], code))]


def test_every_nrc_of_the_description_is_tested():
    """The description's NRCs per service are those the cases above (and the tests below: 0x14,
    0x21, 0x22, 0x35..0x37, 0x78) produce."""
    tested = {(int(c[0][:2], 16), c[2]) for c in NRC_CASES}
    tested |= {(0x22, Code.ResponseTooLong), (0x11, Code.ConditionsNotCorrect),
               (0x31, Code.ConditionsNotCorrect), (0x27, Code.InvalidKey),
               (0x27, Code.ExceedNumberOfAttempts), (0x27, Code.RequiredTimeDelayNotExpired),
               (0x31, Code.RequestCorrectlyReceived_ResponsePending)}
    described = {(s.id, c) for s in DESC.services.values() for c in s.nrcs}
    assert described <= tested, described - tested


def test_functional_requests_get_no_not_supported_nor_out_of_range_answers():
    """ECU-D04: a functional request is answered with no NRC 0x11, 0x12, 0x31, 0x7E, 0x7F
    (ISO 14229-1:2020 7.5); other NRCs and positive answers are sent."""
    w = Wire()
    for hexreq in ("99", "1002", "221234", "2701"):
        assert w.raw(bytes.fromhex(hexreq), functional=True) == [], hexreq
    assert w.raw(bytes.fromhex("22F1"), functional=True) == [bytes.fromhex("7F2213")]
    assert w.raw(bytes.fromhex("3E00"), functional=True) == [bytes.fromhex("7E00")]


def test_response_too_long():
    """ECU-D04: an answer beyond ISO-TP's 4095 bytes: NRC 0x14."""
    w = Wire()
    payload = bytes.fromhex("22") + bytes.fromhex("F187") * 230       # 230 x 18 bytes > 4095
    w.tester.layers[DESC.request_physical].send(payload)
    deadline = time.monotonic() + 5.0                # ISO-TP's STmin runs on the wall clock
    while not w.answers and time.monotonic() < deadline:
        w.tester.layers[DESC.request_physical].process()
        w.wait(TICK)
        time.sleep(0.001)
    assert [a for _, a in w.answers] == [bytes.fromhex("7F2214")]


def test_security_seed_key_and_the_delay_after_repeated_bad_keys():
    """ECU-D06..D08: seed/key with the documented algorithm; each bad key NRC 0x35 and a new
    seed needed (0x24); the max_attempts-th bad key 0x36, then requestSeed 0x37 for the delay;
    after it a good key unlocks; an unlocked ECU's seed is 0."""
    w = Wire()
    w.extended()
    seeds = set()
    for attempt in range(1, DESC.max_attempts + 1):
        seed = w.one(R(S.SecurityAccess, 1))
        assert seed.positive and len(seed.data) == 1 + DESC.seed_bytes
        seeds.add(seed.data[1:])
        bad = (DESC.key(int.from_bytes(seed.data[1:], "big")) ^ 1).to_bytes(4, "big")
        want = Code.InvalidKey if attempt < DESC.max_attempts else Code.ExceedNumberOfAttempts
        assert nrc(w.one(R(S.SecurityAccess, 2, data=bad))) == want
        if attempt == 1:                                   # the seed was used up
            assert nrc(w.one(R(S.SecurityAccess, 2, data=bad))) == Code.RequestSequenceError
    assert len(seeds) == DESC.max_attempts and bytes(4) not in seeds
    waited = 0.0
    while waited < DESC.security_delay - 0.01 - 1e-9:          # kept in extended meanwhile
        step = min(1.0, DESC.security_delay - 0.01 - waited)
        w.wait(step)
        waited += step
        assert w.raw(bytes.fromhex("3E80")) == []
    assert nrc(w.one(R(S.SecurityAccess, 1))) == Code.RequiredTimeDelayNotExpired
    w.wait(0.02)
    w.unlock()
    assert w.raw(bytes.fromhex("2701")) == [bytes.fromhex("6701") + bytes(DESC.seed_bytes)]


def test_key_algorithm_as_documented():
    """ECU-D06: key = rotl32(seed ^ key_xor, key_rotate) ^ key_add (docs/diagnostics.md)."""
    seed = 0x12345678
    x = seed ^ DESC.key_xor
    x = ((x << DESC.key_rotate) | (x >> (32 - DESC.key_rotate))) & 0xFFFFFFFF
    assert DESC.key(seed) == x ^ DESC.key_add
    assert DESC.key(seed) != DESC.key(seed + 1)


def test_routine_longer_than_p2_answers_response_pending_then_its_result():
    """ECU-D15: start answered NRC 0x78 within P2, other requests 0x21 meanwhile, the final
    positive answer with the result after the sweep (within P2* of the 0x78), results readable."""
    w = Wire()
    w.extended()
    w.unlock()
    t0 = w.t
    assert w.raw(bytes.fromhex("31010301")) == [bytes.fromhex("7F3178")]
    assert w.answers[-1][0] - t0 <= DESC.p2
    assert w.raw(bytes.fromhex("22F187")) == [bytes.fromhex("7F2221")]
    routine = DESC.routine("valve_self_test")
    w.wait(routine.duration + 0.01)
    t_final, final = w.answers[-1]
    assert final[:4] == bytes.fromhex("71010301")
    assert routine.result.decode(final[4:])["status"] == 1        # passed
    assert routine.duration - TICK <= t_final - t0 <= DESC.p2_star
    assert DESC.p2 < t_final - t0                                   # longer than P2: 0x78 needed
    got = w.raw(bytes.fromhex("31030301"))
    assert got[0][:4] == bytes.fromhex("71030301")
    assert routine.result.decode(got[0][4:])["steps_done"] == len(routine.steps)


def test_routine_refused_during_a_run_and_reset_refused_during_a_run():
    """ECU-D16, ECU-D05: conditionsNotCorrect (0x22) while the bench runs."""
    w = Wire()
    w.extended()
    w.unlock()
    w.start_run()
    assert w.raw(bytes.fromhex("31010301")) == [bytes.fromhex("7F3122")]
    assert w.raw(bytes.fromhex("1101")) == [bytes.fromhex("7F1122")]


def test_calibration_written_unlocked_in_extended_kept_across_ecu_reset():
    """ECU-D09, ECU-D10, ECU-D05: the watchdog and the PID gains written, read back, in effect,
    and kept across an ECUReset that goes through INIT (no answer there) back to READY."""
    w = Wire()
    w.extended()
    w.unlock()
    assert w.raw(bytes.fromhex("2E0201") + struct.pack(">H", 8)) == [bytes.fromhex("6E0201")]
    gains = struct.pack(">fff", 1000.0, 2.0e6, 5.0)
    assert w.raw(bytes.fromhex("2E0200") + gains) == [bytes.fromhex("6E0200")]
    assert w.ecu.valve.gains() == (1000.0, 2.0e6, 5.0)
    assert w.raw(bytes.fromhex("1101")) == [bytes.fromhex("5101")]
    assert w.ecu.ecu_state == EcuState.INIT and w.ecu.state == INIT
    assert w.raw(bytes.fromhex("22F187")) == []                      # INIT: no server
    w.wait(DESC.init_time + 2 * TICK)
    assert w.ecu.ecu_state == EcuState.READY and w.ecu.state == READY
    assert w.ecu.uds.session == DESC.sessions["default"] and not w.ecu.uds.unlocked
    assert w.raw(bytes.fromhex("220201")) == [bytes.fromhex("620201") + struct.pack(">H", 8)]
    assert w.raw(bytes.fromhex("220200")) == [bytes.fromhex("620200") + gains]
    # the new watchdog: SAFE after 8 PLANT_STATEs without a command, not after 5
    w.start_run()
    w.run(range(3))
    w.run(range(3, 11), command=lambda k: None)
    assert w.ecu.ecu_state == EcuState.ACTIVE
    w.run(range(11, 12), command=lambda k: None)
    assert w.ecu.ecu_state == EcuState.SAFE


def test_identification_and_live_values():
    """ECU-D11, ECU-D12: part number, software version (= HEARTBEAT_ECU's VERSION), serial;
    GAP, GAP_REF, state, TICK read back as the ECU has them."""
    from hil.runtime.node import version_parts

    w = Wire()
    got = w.one(R(S.ReadDataByIdentifier, data=bytes.fromhex("F187F189F18C")))
    values = got.service_data.values
    assert values[0xF187]["text"] == DESC.part_number and values[0xF18C]["text"] == DESC.serial
    assert (values[0xF189]["major"], values[0xF189]["minor"]) == version_parts()
    w.start_run()
    w.run(range(5), lambda k: gap_cmd(k, 123e-6))
    live = w.one(R(S.ReadDataByIdentifier, data=bytes.fromhex("0100010101020104"))).service_data.values
    assert live[0x0101]["value"] == pytest.approx(123e-6, abs=1e-10)
    assert live[0x0100]["value"] == pytest.approx(123e-6, abs=1e-10)
    assert live[0x0102] == {"state": int(EcuState.ACTIVE), "fault": 0} and live[0x0104]["value"] == 4


def _status(w: Wire, code: int = DTC_TIMEOUT) -> int:
    got = w.one(R(S.ReadDTCInformation, 4, data=code.to_bytes(3, "big") + b"\x01"))
    assert got.positive
    return got.data[4]


def test_command_silence_sets_its_dtc_pending_then_confirmed_with_a_snapshot():
    """ECU-D20..D25: GAP_CMD silent: SAFE (command_timeout); the DTC is pending at its first
    failed period and confirmed after confirm_periods; snapshot at the first failure (TICK, GAP,
    GAP_REF, VX, state safe); occurrence counter 1; number and list by status mask."""
    w = Wire()
    w.start_run()
    w.run(range(10))
    assert _status(w) & ~CLEARED == 0 and _status(w) & TEST_FAILED == 0
    n = DESC.confirm_periods
    safe_at = 10 + w.ecu.watchdog_limit            # the first PLANT_STATE that finds it SAFE
    w.run(range(10, safe_at + 1), command=lambda k: None)
    st = _status(w)
    assert st & (TEST_FAILED | PENDING | TEST_FAILED_THIS_CYCLE) and not st & CONFIRMED
    w.run(range(safe_at + 1, safe_at + n), command=lambda k: None)
    assert _status(w) & CONFIRMED
    w.run(range(safe_at + n, safe_at + n + 5))      # commands back: the test passes
    st = _status(w)
    assert not st & TEST_FAILED and st & CONFIRMED and st & PENDING
    snap = w.one(R(S.ReadDTCInformation, 4, data=DTC_TIMEOUT.to_bytes(3, "big") + b"\x01"))
    record = snap.service_data.dtcs[0].snapshots[0]
    assert record.record_number == 1
    assert snap.data[5:7] == bytes((1, len(DESC.snapshot_dids)))
    values = {s.did: s.data for s in snap.service_data.dtcs[0].snapshots}
    assert values[0x0104]["value"] == safe_at and values[0x0102]["state"] == int(EcuState.SAFE)
    ext = w.raw(bytes.fromhex("1906") + DTC_TIMEOUT.to_bytes(3, "big") + b"\x01")[0]
    assert ext[:4] == bytes.fromhex("5906") + DTC_TIMEOUT.to_bytes(3, "big")[:2]
    assert ext[-2:] == bytes((1, 1))                # record 1, one occurrence
    count = w.raw(bytes.fromhex("190108"))[0]       # confirmed
    assert count == bytes.fromhex("5901") + bytes((DESC.dtc_availability, 1)) + struct.pack(">H", 1)
    listed = w.one(R(S.ReadDTCInformation, 2, data=b"\x08")).service_data.dtcs
    assert [d.id for d in listed] == [DTC_TIMEOUT]


def test_clear_clears_and_control_dtc_setting_freezes():
    """ECU-D26, ECU-D27: ClearDiagnosticInformation (all, or one DTC) resets status (0x50),
    snapshot and counter; ControlDTCSetting off freezes the status until on or default session."""
    w = Wire()
    w.start_run()
    w.run(range(3))
    w.run(range(3, 30), command=lambda k: None)
    assert _status(w) & CONFIRMED
    assert w.raw(bytes.fromhex("14") + DTC_TIMEOUT.to_bytes(3, "big")) == [b"\x54"]
    assert _status(w) == CLEARED
    assert w.raw(bytes.fromhex("1904") + DTC_TIMEOUT.to_bytes(3, "big") + b"\x01") == [
        bytes.fromhex("5904") + DTC_TIMEOUT.to_bytes(3, "big") + bytes((CLEARED,))]
    w.extended()
    assert w.raw(bytes.fromhex("8502")) == [bytes.fromhex("C502")]
    w.run(range(30, 60), command=lambda k: None)
    assert _status(w) == CLEARED                    # frozen while off
    assert w.raw(bytes.fromhex("8501")) == [bytes.fromhex("C501")]
    w.run(range(60, 62), command=lambda k: None)
    assert _status(w) & TEST_FAILED
    assert w.raw(bytes.fromhex("14FFFFFF")) == [b"\x54"]
    assert all(r.status == CLEARED for r in w.ecu.dtcs.records.values())


def test_operation_cycle_ends_pending_when_the_test_passed_through_a_cycle():
    """ECU-D22: STOP ends the cycle; a cycle that ran the test without failing clears pending,
    confirmed stays; START clears testFailedThisOperationCycle."""
    from test_ecu import START

    from hil.contract.enums import Command

    w = Wire()
    w.start_run()
    w.run(range(3))
    w.run(range(3, 30), command=lambda k: None)
    w.run(range(30, 35))
    stop = {**START, "COMMAND": Command.STOP}
    w.ecu.on_frame("BENCH_CONTROL", stop, w.t)
    assert _status(w) & PENDING                     # failed this cycle: still pending
    w.ecu.state = READY                             # a new run on the same ECU (no restart)
    w.ecu.on_frame("BENCH_CONTROL", START, w.t)
    assert not _status(w) & TEST_FAILED_THIS_CYCLE
    w.run(range(35, 60))
    w.ecu.on_frame("BENCH_CONTROL", stop, w.t)
    st = _status(w)
    assert not st & PENDING and st & CONFIRMED


@pytest.mark.parametrize(("defect", "check"), [
    ("dtc_never_confirmed", "confirmed"), ("clear_not_clearing", "clear"),
    ("security_bypassed", "locked"), ("wrong_nrc", "nrc"), ("late_response", "p2")])
def test_each_seeded_diagnostic_defect_breaks_what_it_names(defect, check):
    """The seeded defects (firmware_sim.defects) each break one ECU-D statement, seen here as the
    acceptance suite sees it; the clean ECU keeps it."""
    for defects, broken in ((Defects(), False), (Defects.from_names([defect]), True)):
        w = Wire(defects)
        if check in ("confirmed", "clear"):
            w.start_run()
            w.run(range(3))
            w.run(range(3, 30), command=lambda k: None)
            if check == "clear":
                w.raw(bytes.fromhex("14FFFFFF"))
                ok = _status(w) == CLEARED
            else:
                ok = bool(_status(w) & CONFIRMED)
        elif check == "locked":
            w.extended()
            ok = w.raw(bytes.fromhex("2E0201") + struct.pack(">H", 8)) == [bytes.fromhex("7F2E33")]
        elif check == "nrc":
            ok = w.raw(bytes.fromhex("221234")) == [bytes.fromhex("7F2231")]
        else:
            t0 = w.t
            w.raw(bytes.fromhex("3E00"), wait=2 * DESC.p2)
            ok = w.answers and w.answers[0][0] - t0 <= DESC.p2
        assert ok != broken, (defect, defects)


def test_the_server_serves_exactly_the_described_services():
    w = Wire()
    assert {cls.request_id() for cls in w.ecu.uds.handlers} == set(DESC.services)


def test_e2e_and_tracking_monitors():
    """ECU-D28: more than e2e_error_threshold E2E errors of GAP_CMD in one 100 ms window fail
    its monitor (as many pass); a GAP off its reference for tracking_periods periods fails
    gap_tracking."""
    from firmware_sim.dtc import TEST_FAILED
    from firmware_sim.ecu import E2E_WINDOW

    w = Wire()
    errors = {"n": 0}
    w.ecu.receive_stats = lambda: {"per_message": {"GAP_CMD": {"crc_errors": errors["n"]}}}
    w.start_run()
    w.run(range(int(E2E_WINDOW / TICK) + 2))
    errors["n"] = DESC.e2e_error_threshold                 # at the threshold: passes
    w.run(range(200, 200 + int(E2E_WINDOW / TICK) + 1))
    code = DESC.dtc("e2e_gap_cmd").code
    assert not _status(w, code) & TEST_FAILED and not _status(w, code) & 0x10
    errors["n"] += DESC.e2e_error_threshold + 1            # above it in the next window
    w.run(range(400, 400 + int(E2E_WINDOW / TICK) + 1))
    assert _status(w, code) & TEST_FAILED
    # tracking: the valve stuck at the open position while the command asks for 100 µm
    tracking = DESC.dtc("gap_tracking").code
    w.ecu.valve.run_period = lambda ref, vx: w.ecu.reading._replace(gap=w.ecu.gap_open)
    w.run(range(600, 600 + DESC.tracking_periods - 1))
    assert not _status(w, tracking) & TEST_FAILED
    w.run(range(700, 702))
    assert _status(w, tracking) & TEST_FAILED
