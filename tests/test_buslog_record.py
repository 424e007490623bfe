"""The runner's bus log: a binary frame record while the run goes, written as ASC / BLF by
python-can's own writers at the end — the same log python-can writes from the same frames."""

from __future__ import annotations

import time

import can
import pytest

from hil.bench.busrecorder import BusLog, convert_record, read_record, record_path


def _frames(epoch: float) -> list[tuple[can.Message, bool]]:
    """One frame of every kind the bus log must keep, each with its direction."""
    kinds = [
        dict(arbitration_id=0x100, data=bytes(range(8))),
        dict(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\x01\x02"),
        dict(arbitration_id=0x110, is_fd=True, bitrate_switch=True, data=bytes(range(16))),
        dict(arbitration_id=0x120, is_fd=True, error_state_indicator=True, data=bytes(range(64))),
        dict(arbitration_id=0x7F0, is_remote_frame=True, dlc=4),
        dict(arbitration_id=0x0, is_error_frame=True),
        dict(arbitration_id=0x10, data=b""),
    ]
    return [(can.Message(timestamp=epoch + 0.001 * (i + 1), **kw), i % 2 == 0)
            for i, kw in enumerate(kinds)]


@pytest.mark.parametrize("suffix", ["asc", "blf"])
def test_the_log_from_the_record_is_the_one_python_can_writes(tmp_path, suffix):
    log = BusLog(tmp_path / f"bus.{suffix}")
    frames = _frames(log.epoch)
    time.sleep(0.02)                     # every frame's own receive time lies in the past
    for msg, is_rx in frames:
        log.log(msg, is_rx)
    log.mark("hil fault start: drop GAP_CMD")
    log.flush()
    assert record_path(log.path).exists() and not log.path.exists()   # the live record only
    log.close()
    assert not record_path(log.path).exists()
    # the reference: python-can's writer given the same frames as the runner logged them
    ref = tmp_path / f"ref.{suffix}"
    with can.Logger(str(ref)) as writer:
        for msg, _ in frames:
            writer.on_message_received(msg)
    got, want = list(can.LogReader(str(log.path))), list(can.LogReader(str(ref)))
    assert len(got) == len(frames) == len(want)
    for a, b in zip(got, want, strict=True):
        assert a.equals(b, timestamp_delta=1e-6)
        assert (a.is_rx, a.dlc, a.is_remote_frame, a.is_error_frame) == (b.is_rx, b.dlc,
                                                                         b.is_remote_frame,
                                                                         b.is_error_frame)
    if suffix == "asc":
        assert "hil fault start: drop GAP_CMD" in log.path.read_text()


def test_a_record_cut_short_converts_up_to_its_last_whole_frame(tmp_path):
    """A runner killed mid-write leaves its record: every frame written whole is recovered."""
    log = BusLog(tmp_path / "bus.asc")
    frames = _frames(log.epoch)
    for msg, is_rx in frames:
        log.log(msg, is_rx)
    log.flush()
    record = record_path(log.path)
    whole = record.read_bytes()
    record.write_bytes(whole[:-3])        # the last frame (no data) is cut in its header
    items = list(read_record(record))
    assert len(items) == len(frames) - 1
    assert convert_record(record, tmp_path / "recovered.asc") == len(frames) - 1
    recovered = list(can.LogReader(str(tmp_path / "recovered.asc")))
    assert [m.arbitration_id for m in recovered] == [m.arbitration_id for m, _ in frames[:-1]]
    # on the wall clock, as logged: the epoch of the bench times is in the record's header
    assert [m.timestamp for m in items] == pytest.approx([m.timestamp for m, _ in frames[:-1]],
                                                         abs=1e-6)
    log.file.close()


def test_hil_bus_recover_writes_the_log_and_refuses_what_is_not_a_record(tmp_path, capsys):
    from hil.cli import main

    log = BusLog(tmp_path / "bus.asc")
    frames = _frames(log.epoch)
    for msg, is_rx in frames:
        log.log(msg, is_rx)
    log.flush()
    log.file.close()                      # as a SIGKILL leaves it: the record, no bus.asc
    record = record_path(log.path)
    assert main(["bus", "recover", str(record)]) == 0
    assert "7 frames" in capsys.readouterr().err
    assert [m.arbitration_id for m in can.LogReader(str(log.path))] == [
        m.arbitration_id for m, _ in frames]
    assert main(["bus", "recover", str(tmp_path / "missing.asc.frames")]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "other.asc.frames").write_bytes(b"not a record at all, longer than a header")
    assert main(["bus", "recover", str(tmp_path / "other.asc.frames")]) == 2
    assert "not a frame record" in capsys.readouterr().err
