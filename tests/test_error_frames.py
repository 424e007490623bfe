"""CAN error frames: counted by class by every receiver, in the run's metrics and its verdict."""

from __future__ import annotations

import can
import pytest

from hil.bench.verdicts import judge_run
from hil.config import load
from hil.contract import errorframes
from hil.contract.codec import Codec, Receiver, load_database


def error_frame(bits: int) -> can.Message:
    return can.Message(arbitration_id=bits, is_error_frame=True, data=bytes(8), is_extended_id=False)


def test_classes_follow_linux_can_error_h():
    assert errorframes.classes(error_frame(0x004)) == ["controller"]
    assert errorframes.classes(error_frame(0x020 | 0x080)) == ["no_ack", "bus_error"]
    assert errorframes.classes(error_frame(0x040)) == ["bus_off"]
    assert errorframes.classes(error_frame(0x400)) == ["unknown"]
    assert errorframes.classes(error_frame(0)) == ["unknown"]


def test_receiver_counts_error_frames_by_class_not_as_frames():
    codec = Codec(load_database())
    rx = Receiver(codec, ["GAP_CMD"])
    gap_id = codec.message("GAP_CMD").frame_id
    for bits in (0x004, 0x004, 0x080, gap_id):    # one whose class bits equal a DBC id
        assert rx.update(error_frame(bits), 0.0) is None
    stats = rx.stats()
    assert stats["error_frames"]["controller"] == 2 + bool(gap_id & 0x004)
    assert sum(stats["error_frames"].values()) >= 4
    assert stats["malformed"] == stats["unknown"] == stats["received"] == 0


@pytest.mark.parametrize("errors, passed", [({}, True), ({"bus_error": 1}, False)])
def test_an_error_frame_fails_the_run_by_name(errors, passed):
    limits = load().verdict
    metrics = {"exit_reason": "completed", "late_fraction": 0.0, "answer_timeouts": 0, "ticks": 10,
               "frames_lost": 0, "e2e_errors": 0, "ecu_safe_entries": 0, "error_frames": errors}
    verdict = judge_run(metrics, limits)
    assert verdict.passed is passed
    if not passed:
        assert "error frames: measured 1" in verdict.reason()
        assert [c.note for c in verdict.failures] == ["bus_error 1"]
