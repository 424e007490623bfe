"""The ECU's diagnostics (docs/diagnostics.md, ECU-D) judged on the bench: one run whose tester
(:meth:`hil.Bench.diagnose`) sends a script of UDS requests at bench times while the timeline
stops GAP_CMD for 20 ms, each answer judged against ISO 14229-1 and the description
(hil/contract/diagnostics.yaml). Runs against the emulated ECU or a real one (its ids and DIDs
those of the description).
"""

from __future__ import annotations

import struct

import pytest
import udsoncan

from firmware_sim.dtc import (
    CONFIRMED,
    FAILED_SINCE_CLEAR,
    PENDING,
    TEST_FAILED,
    TEST_FAILED_THIS_CYCLE,
)
from hil.contract.diagnostics import load_description
from hil.contract.enums import EcuState

DESC = load_description()
Code = udsoncan.Response.Code
GAP_REF = 150e-6
FAULT_AT, FAULT_FOR = 0.10, 0.02          # GAP_CMD silent: SAFE, command_timeout
FROZEN_AT = 0.26
RUN = 0.36
TIMEOUT = DESC.dtc("command_timeout").code.to_bytes(3, "big")
#: (label, request hex, NRC): malformed, unknown, wrong-session and out-of-range requests.
MALFORMED = [
    ("unknown_sid", "99", Code.ServiceNotSupported),
    ("not_in_default", "2701", Code.ServiceNotSupportedInActiveSession),
    ("short_rdbi", "22F1", Code.IncorrectMessageLengthOrInvalidFormat),
    ("unknown_did", "221234", Code.RequestOutOfRange),
    ("bad_session", "1002", Code.SubFunctionNotSupported),
    ("unknown_dtc_group", "14123456", Code.RequestOutOfRange),
    ("reset_in_a_run", "1101", Code.ConditionsNotCorrect),
]


def _key(before) -> bytes:
    seed = before[-1].final
    if seed is None or seed[0] != 0x67:
        return bytes.fromhex("2702") + bytes(DESC.seed_bytes)
    return bytes.fromhex("2702") + DESC.key(int.from_bytes(seed[2:], "big")).to_bytes(DESC.seed_bytes, "big")


@pytest.fixture(scope="module")
def diag_run(bench_factory):
    bench = bench_factory()
    bench.stimulate(gap_ref=GAP_REF)
    bench.inject("stop", message="GAP_CMD", start=FAULT_AT, duration=FAULT_FOR)
    bench.inject("stop", message="GAP_CMD", start=FROZEN_AT, duration=FAULT_FOR)   # DTC setting off
    d = bench.diagnose
    d(0.004, bytes.fromhex("22F187F189F18C"), "identification")
    d(0.006, bytes.fromhex("14FFFFFF"), "clear_first")
    d(0.008, bytes.fromhex("22010101020104"), "live")
    t = 0.02
    for label, hexreq, _ in MALFORMED:
        d(t, bytes.fromhex(hexreq), label)
        t += 0.001
    d(0.012, bytes.fromhex("190A"), "supported")
    d(FAULT_AT + 0.009, bytes.fromhex("1904") + TIMEOUT + b"\x01", "during_fault")
    d(FAULT_AT + FAULT_FOR + 0.010, bytes.fromhex("1904") + TIMEOUT + b"\x01", "after_fault")
    d(FAULT_AT + FAULT_FOR + 0.012, bytes.fromhex("1906") + TIMEOUT + b"\x01", "occurrences")
    d(FAULT_AT + FAULT_FOR + 0.014, bytes.fromhex("190108"), "confirmed_count")
    d(FAULT_AT + FAULT_FOR + 0.016, bytes.fromhex("190202"), "failed_this_cycle")
    d(0.16, bytes.fromhex("14FFFFFF"), "clear")
    d(0.162, bytes.fromhex("1904") + TIMEOUT + b"\x01", "after_clear")
    d(0.17, bytes.fromhex("1003"), "extended")
    d(0.172, bytes.fromhex("2E0201") + struct.pack(">H", 6), "write_locked")
    d(0.174, bytes.fromhex("2701"), "seed")
    d(0.176, _key, "key")
    d(0.178, bytes.fromhex("2E0201") + struct.pack(">H", 6), "write_unlocked")
    d(0.180, bytes.fromhex("220201"), "read_back")
    d(0.182, bytes.fromhex("31010301"), "routine_in_a_run")
    d(0.184, bytes.fromhex("2E0201") + struct.pack(">H", int(DESC.dids[0x0201].ranges[0][1]) + 1),
      "write_out_of_range")
    d(0.186, bytes.fromhex("2E0201") + struct.pack(">H", 5), "write_back")   # the configured N
    d(0.19, bytes.fromhex("1001"), "default")
    d(0.20, bytes.fromhex("1003"), "extended_again")
    for i in range(DESC.max_attempts):
        d(0.21 + 0.004 * i, bytes.fromhex("2701"), f"seed_{i}")
        d(0.212 + 0.004 * i, bytes.fromhex("2702") + bytes(DESC.seed_bytes), f"bad_key_{i}")
    d(0.23, bytes.fromhex("2701"), "seed_in_delay")
    d(0.236, bytes.fromhex("1904") + TIMEOUT + b"\x01", "before_off")
    d(0.24, bytes.fromhex("8502"), "dtc_setting_off")
    d(0.30, bytes.fromhex("1904") + TIMEOUT + b"\x01", "frozen")
    d(0.31, bytes.fromhex("8501"), "dtc_setting_on")
    return bench.run(RUN)


def _status(result, label: str) -> int | None:
    final = result.diag(label).final
    return final[5] if final is not None and final[:2] == bytes.fromhex("5904") else None


def test_identification_and_live_values(diag_run, hil):
    import json

    from hil.testing.traceability import IDENTIFICATION_KEY, identification_doc

    ident = diag_run.diag("identification").response()
    values = ident.service_data.values if ident is not None and ident.positive else None
    # for the report's traceability block (hil test): what the device under test said it is
    hil.item.user_properties.append((IDENTIFICATION_KEY, json.dumps(identification_doc(values))))
    hil.check("ECU-D11", 0 if ident is None else int(ident.positive), 1, ">=", unit="positive answers",
              note="ReadDataByIdentifier F187 F189 F18C")
    _, major = diag_run.signal("HEARTBEAT_ECU.VERSION_MAJOR")
    _, minor = diag_run.signal("HEARTBEAT_ECU.VERSION_MINOR")
    same = int(len(major) > 0 and values[0xF189] == {"major": int(major[-1]), "minor": int(minor[-1])})
    hil.check("ECU-D11", same, 1, ">=", unit="software version = HEARTBEAT_ECU's VERSION",
              note=f"part {values[0xF187]['text']}, serial {values[0xF18C]['text']}")
    live = diag_run.diag("live").response()
    assert live is not None and live.positive, diag_run.diag("live").as_dict()
    v = live.service_data.values
    hil.check("ECU-D12", abs(v[0x0101]["value"] - GAP_REF), 1e-9, unit="m", note="GAP_REF applied")
    hil.check("ECU-D12", int(v[0x0102]["state"] == EcuState.ACTIVE), 1, ">=", unit="STATE active")


def test_every_answer_within_p2(diag_run, hil):
    sent = [e for e in diag_run.diagnostics if e.sent is not None and e.latency is not None]
    worst = max(e.latency for e in sent)
    hil.check("ECU-D13", worst, DESC.p2, unit="s", note=f"worst of {len(sent)} answers")
    silent = [e.label for e in diag_run.diagnostics if e.sent is not None and not e.answers]
    hil.check("ECU-D13", len(silent), 0, unit="requests without an answer", note=", ".join(silent))


@pytest.mark.parametrize(("label", "hexreq", "code"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_requests_get_their_negative_response(diag_run, hil, label, hexreq, code):
    ex = diag_run.diag(label)
    ident = "ECU-D05" if label == "reset_in_a_run" else "ECU-D04"
    got = ex.nrc
    hil.check(ident, 0 if got is None else got, code, "==", unit="NRC",
              note=f"{hexreq}: answered {ex.final.hex() if ex.final else 'nothing'}")


def test_a_command_silence_sets_its_dtc_pending_then_confirmed_with_a_snapshot(diag_run, hil):
    during, after = _status(diag_run, "during_fault"), _status(diag_run, "after_fault")
    kept = TEST_FAILED_THIS_CYCLE | PENDING | FAILED_SINCE_CLEAR
    hil.check("ECU-D21", 0 if after is None else after & kept, kept, "==", unit="status bits",
              note=f"after the silence: 0x{after or 0:02X} (testFailedThisOperationCycle, "
                   "pendingDTC, testFailedSinceLastClear)")
    # On a bus the requests drift later in bench time (each waits for its answer while the
    # plant runs on): testFailed is judged only when the request left inside the silence.
    ex = diag_run.diag("during_fault")
    safe_from = FAULT_AT + (diag_run.cfg.bench.safe_after_cycles + 2) * diag_run.cfg.bench.tick
    if ex.sent is not None and safe_from <= ex.sent < FAULT_AT + FAULT_FOR:
        hil.check("ECU-D21", 0 if during is None else during & TEST_FAILED, TEST_FAILED, "==",
                  unit="testFailed", note=f"{ex.sent * 1e3:.0f} ms, in the silence: 0x{during or 0:02X}")
    hil.check("ECU-D23", 0 if after is None else after & CONFIRMED, CONFIRMED, "==", unit="status bits",
              note=f"after the silence: 0x{after or 0:02X}")
    snap = diag_run.diag("after_fault").response()
    records = {s.did: s.data for s in snap.service_data.dtcs[0].snapshots} if snap and snap.positive else {}
    tick = records.get(0x0104, {}).get("value")
    tick_s = diag_run.cfg.bench.tick
    lo, hi = round(FAULT_AT / tick_s), round((FAULT_AT + FAULT_FOR) / tick_s)
    hil.check("ECU-D24", int(tick is not None and lo <= tick <= hi), 1, ">=",
              unit="snapshot TICK inside the silence", note=f"TICK {tick}, silence {lo}..{hi}")
    state = records.get(0x0102, {}).get("state")
    hil.check("ECU-D24", int(state == EcuState.SAFE), 1, ">=", unit="snapshot STATE safe")
    ext = diag_run.diag("occurrences").final
    hil.check("ECU-D25", ext[-1] if ext and ext[:2] == bytes.fromhex("5906") else -1, 1, "==",
              unit="occurrences")


def test_clear_clears(diag_run, hil):
    """2 ms after the clear confirmedDTC is cleared (a fault still there fails the test again at
    once, but cannot confirm it in 2 ms: pending and testFailed may be set again)."""
    st = _status(diag_run, "after_clear")
    hil.check("ECU-D26", -1 if st is None else st & CONFIRMED, 0, "==", unit="confirmedDTC after the clear",
              note=f"status 0x{st or 0:02X} 2 ms after ClearDiagnosticInformation 0xFFFFFF")
    if st is not None and not st & TEST_FAILED:        # the fault is gone: nothing of it is left
        answer = diag_run.diag("after_clear").final or b""
        hil.check("ECU-D26", len(answer), 6, "==", unit="bytes (no snapshot record)", note=answer.hex())


def test_session_security_and_calibration(diag_run, hil):
    ext = diag_run.diag("extended").final or b""
    hil.check("ECU-D02", int(ext == bytes.fromhex("5003") + struct.pack(
        ">HH", round(DESC.p2 * 1e3), round(DESC.p2_star * 100))), 1, ">=",
        unit="session answer with P2, P2*", note=ext.hex())
    locked = diag_run.diag("write_locked").nrc
    hil.check("ECU-D09", locked or 0, Code.SecurityAccessDenied, "==", unit="NRC",
              note="WriteDataByIdentifier while locked")
    seed = diag_run.diag("seed").final or b""
    hil.check("ECU-D06", int(len(seed) == 2 + DESC.seed_bytes and seed[2:] != bytes(DESC.seed_bytes)),
              1, ">=", unit="non-zero seed while locked", note=seed.hex())
    hil.check("ECU-D06", int((diag_run.diag("key").final or b"") == bytes.fromhex("6702")), 1, ">=",
              unit="key accepted")
    hil.check("ECU-D09", int((diag_run.diag("write_unlocked").final or b"") == bytes.fromhex("6E0201")),
              1, ">=", unit="write unlocked")
    back = diag_run.diag("read_back").final or b""
    hil.check("ECU-D10", int(back == bytes.fromhex("620201") + struct.pack(">H", 6)), 1, ">=",
              unit="value read back", note=back.hex())
    hil.check("ECU-D09", diag_run.diag("write_out_of_range").nrc or 0, Code.RequestOutOfRange, "==",
              unit="NRC", note="watchdog beyond its range")
    hil.check("ECU-D16", diag_run.diag("routine_in_a_run").nrc or 0, Code.ConditionsNotCorrect, "==",
              unit="NRC", note="valve self-test during a run")


def test_security_delay_after_repeated_bad_keys(diag_run, hil):
    codes = [diag_run.diag(f"bad_key_{i}").nrc for i in range(DESC.max_attempts)]
    want = [Code.InvalidKey] * (DESC.max_attempts - 1) + [Code.ExceedNumberOfAttempts]
    hil.check("ECU-D07", sum(1 for c, w in zip(codes, want, strict=True) if c != w), 0,
              unit="wrong NRCs", note=f"bad keys answered {[hex(c or 0) for c in codes]}")
    hil.check("ECU-D08", diag_run.diag("seed_in_delay").nrc or 0, Code.RequiredTimeDelayNotExpired,
              "==", unit="NRC", note="requestSeed in the delay")


def test_control_dtc_setting_freezes_the_status(diag_run, hil):
    """ControlDTCSetting off, then 20 ms of GAP_CMD silence: the status is what it was."""
    off = diag_run.diag("dtc_setting_off").final or b""
    before, st = _status(diag_run, "before_off"), _status(diag_run, "frozen")
    hil.check("ECU-D27", int(off == bytes.fromhex("C502") and st is not None and st == before), 1,
              ">=", unit="status frozen while off",
              note=f"0x{before or 0:02X} before, 0x{st or 0:02X} after a silence")


def test_dtcs_and_their_monitors(diag_run, hil):
    """The DTCs are the description's; of the run's faults, the silence, only command_timeout's
    test failed (testFailedThisOperationCycle)."""
    supported = diag_run.diag("supported").response()
    codes = sorted(d.id for d in supported.service_data.dtcs) if supported and supported.positive else []
    hil.check("ECU-D20", len(set(codes) ^ {d.code for d in DESC.dtcs}), 0, unit="DTCs unlike the "
              "description", note=f"{len(codes)} reported")
    failed = diag_run.diag("failed_this_cycle").response()
    now = [d.id for d in failed.service_data.dtcs] if failed and failed.positive else []
    hil.check("ECU-D28", int(now == [DESC.dtc("command_timeout").code]), 1, ">=",
              unit="failed this cycle: command_timeout alone", note=", ".join(f"0x{c:06X}" for c in now))


FD_LENGTHS = frozenset((*range(1, 9), 12, 16, 20, 24, 32, 48, 64))


def test_diagnostic_frames_are_iso_tp_on_the_dbc_ids(diag_run, hil):
    from hil.contract.codec import PDU

    frames = [f for f in diag_run.log.frames if f.name == DESC.response]
    bad = [f for f in frames if f.values is None or len(f.values[PDU]) not in FD_LENGTHS
           or f.values["N_PCI_TYPE"] > 3]
    hil.check("ECU-D01", len(bad), 0, unit="malformed DIAG_RESP frames", note=f"{len(frames)} frames")
