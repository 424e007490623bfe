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


def test_an_error_frame_is_no_foreign_traffic():
    from hil.bench.foreign import ForeignTraffic

    codec = Codec(load_database())
    foreign = ForeignTraffic(codec)
    for bits in (0x004, codec.message("GAP_CMD").frame_id):
        assert foreign.frame(error_frame(bits), None) is None
    assert foreign.frame(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False),
                         None) == "unknown_ids"


@pytest.mark.slow
def test_error_frames_on_the_bus_fail_a_run_naming_them(tmp_path):
    """Error frames sent into a running lockstep run on the embedded bus: the runner counts them by
    class, the run completes and fails on them, its metrics saying which."""
    import json
    import subprocess
    import time

    from bench_helpers import HIL, end, frames_so_far, hub

    from hil.transport.connect import open_bus

    out = tmp_path / "run"
    with hub() as spec:
        proc = subprocess.Popen([*HIL, "run", "--bus", spec, "--clock", "lockstep", "--duration",
                                 "2.0", "--out", str(out), "--no-figures", "--no-mf4",
                                 "--no-compare", "--json"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            end_at = time.monotonic() + 120
            while frames_so_far(out) < 300:
                assert proc.poll() is None and time.monotonic() < end_at, proc.communicate()[1]
                time.sleep(0.1)
            with open_bus(spec, load().bus) as bus:
                for bits in (0x004, 0x004, 0x080):
                    bus.send(error_frame(bits))
            stdout, stderr = proc.communicate(timeout=120)
        finally:
            end(proc)
    m = json.loads(stdout)
    assert m["exit_reason"] == "completed" and proc.returncode == 1
    assert m["error_frames"] == {"controller": 2, "bus_error": 1}
    assert "error frames: measured 3" in m["verdict"]["reason"]
    assert m["foreign"]["unknown_ids"]["count"] == 0
