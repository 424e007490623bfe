"""Bus access: specs, SocketCAN detection, the embedded bus (udp_loopback) across processes,
what a hostile or stalled peer can do to it, and python-can's own tools on it."""

from __future__ import annotations

import contextlib
import fcntl
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import msgpack
import psutil
import pytest
from can.interfaces.udp_multicast.utils import pack_message
from datagrams import inject, record

from hil.config import load
from hil.contract.codec import Codec, load_database
from hil.transport.connect import (
    BusUnavailable,
    embedded_bus,
    open_bus,
    parse_spec,
    socketcan_available,
)
from hil.transport.multicast import LOOPBACK, RCVBUF, lock_path

sys.path.insert(0, str(Path(__file__).parent))
from bus_helpers import run_bench  # noqa: E402

DBC = Path(__file__).resolve().parents[1] / "hil" / "contract" / "active_damper.dbc"
CFG_BUS = load().bus
# The entry point: `python -m hil.cli` would load hil.cli twice (__main__ and hil.cli).
HIL = str(Path(sys.executable).parent / "hil")


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
    """End a process we started, by its pid."""
    if proc.poll() is None:
        os.kill(proc.pid, sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        return proc.wait()


@pytest.fixture()
def spec():
    with embedded_bus() as bus:
        yield bus.spec


def members(spec: str, n: int, **kwargs) -> list[can.BusABC]:
    return [open_bus(spec, CFG_BUS, **kwargs) for _ in range(n)]


def drain(bus: can.BusABC, timeout: float = 0.2) -> list[can.Message]:
    return list(iter(lambda: bus.recv(timeout), None))


def test_parse_spec():
    assert parse_spec("vcan0") == ("socketcan", "vcan0")
    assert parse_spec("can12") == ("socketcan", "can12")
    assert parse_spec("pcan:PCAN_USBBUS1") == ("pcan", "PCAN_USBBUS1")
    assert parse_spec("udp_loopback:239.74.163.2:43113") == ("udp_loopback", "239.74.163.2:43113")
    assert parse_spec("udp_multicast:239.74.163.2") == ("udp_multicast", "239.74.163.2")
    for bad in ("nonsense", "bogus:x", "kvaser:"):
        with pytest.raises(ValueError):
            parse_spec(bad)


@pytest.mark.skipif(socketcan_available(), reason="SocketCAN present: the missing-SocketCAN path")
def test_vcan0_without_socketcan_fails_clearly():
    with pytest.raises(BusUnavailable, match=r"no SocketCAN on this machine \(CONFIG_CAN unset"):
        open_bus("vcan0", CFG_BUS)


@pytest.mark.socketcan
@pytest.mark.slow
def test_vcan0_round_trip(vcan):
    codec = Codec(load_database())
    with open_bus(vcan, CFG_BUS) as a, open_bus(vcan, CFG_BUS) as b:
        a.send(codec.encode("GAP_CMD", codec.initial_values("GAP_CMD")))
        assert codec.decode(b.recv(1.0))[0] == "GAP_CMD"


def test_python_can_interface_spec():
    codec = Codec(load_database())
    with open_bus("virtual:hil-test", CFG_BUS) as a, open_bus("virtual:hil-test", CFG_BUS) as b:
        a.send(codec.encode("ECU_STATUS", codec.initial_values("ECU_STATUS")))
        msg = b.recv(1.0)
        assert msg.is_fd and codec.decode(msg)[0] == "ECU_STATUS"


def test_three_processes_lose_nothing_in_order(spec):
    ticks = 3000                                   # 3 s at 1 kHz
    reports = run_bench(spec, ticks)
    expected = {"plant": ("GAP_CMD", "ECU_STATUS"), "controller": ("PLANT_STATE", "ECU_STATUS"),
                "ecu": ("PLANT_STATE", "GAP_CMD")}
    for role, names in expected.items():
        r = reports[role]
        assert r["frames"] == dict.fromkeys(names, ticks), role
        assert r["out_of_order"] == 0
        assert (r["stats"]["lost"], r["stats"]["crc_errors"], r["stats"]["repeated"]) == (0, 0, 0)
        assert (r["bus"]["dropped"], r["bus"]["rejected"]) == (0, 0), role


def test_every_frame_flag_is_carried(spec):
    a, b = members(spec, 2)
    frames = [
        can.Message(arbitration_id=0x123, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, dlc=4, is_remote_frame=True, is_extended_id=True),
        can.Message(arbitration_id=0, is_error_frame=True, data=bytes(8), is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False),
    ]
    try:
        for m in frames:
            a.send(m)
        got = drain(b)
    finally:
        a.shutdown()
        b.shutdown()
    assert len(got) == len(frames)
    for sent, rx in zip(frames, got, strict=True):
        assert sent.equals(rx, timestamp_delta=None, check_channel=False, check_direction=False)


def test_send_periodic_is_supported(spec):
    a, b = members(spec, 2)
    try:
        task = a.send_periodic(can.Message(arbitration_id=5, data=b"\x07", is_extended_id=False), 0.01)
        time.sleep(0.3)
        task.stop()
        got = drain(b)
    finally:
        a.shutdown()
        b.shutdown()
    assert len(got) >= 5 and all(m.arbitration_id == 5 for m in got)


def test_kernel_filters_and_own_frames_never_wake_a_member(spec):
    """A member with receive ids is not woken for other ids; no member gets its own frames."""
    a, = members(spec, 1)
    b, = members(spec, 1, receive_ids=[0x110])
    try:
        for arb_id in (0x100, 0x120, 0x700, 0x10):
            a.send(can.Message(arbitration_id=arb_id, data=bytes(8), is_extended_id=False))
        time.sleep(0.05)
        assert select.select([b], [], [], 0.05)[0] == []        # nothing queued for b
        assert select.select([a], [], [], 0.05)[0] == []        # a's own frames did not return
        a.send(can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False))
        assert [m.arbitration_id for m in drain(b)] == [0x110]
    finally:
        a.shutdown()
        b.shutdown()


def test_the_bus_serves_nothing(spec):
    """issue 12.1: no server — nothing listens; an HTTP request to the bus's port is refused."""
    before = {c.laddr for c in psutil.Process().net_connections("tcp")}
    bus, = members(spec, 1)
    try:
        listening = [c for c in psutil.Process().net_connections("all")
                     if c.status == psutil.CONN_LISTEN or (c.type == socket.SOCK_STREAM
                                                           and c.laddr not in before)]
        assert listening == []
        port = int(spec.rsplit(":", 1)[1])
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection((LOOPBACK, port), timeout=5).sendall(
                b"GET /../../../../../../etc/passwd HTTP/1.1\r\n\r\n")
    finally:
        bus.shutdown()


def test_a_stalled_member_stalls_no_one(spec):
    """issue 12.2: a member that stops reading loses its own frames (counted), the others none."""
    a, b, stalled = members(spec, 3)
    n = 4 * RCVBUF // 1024          # well past what the stalled member's buffer holds
    got = 0
    try:
        for k in range(n):
            a.send(can.Message(arbitration_id=1, data=k.to_bytes(4, "little"), is_extended_id=False))
            if k % 100 == 99:
                got += len(drain(b, 0.0))
        got += len(drain(b, 0.1))
        queued = len(drain(stalled, 0.1))          # it resumes reading: what the kernel kept ...
        a.send(can.Message(arbitration_id=1, data=b"end!", is_extended_id=False))
        assert stalled.recv(1.0) is not None       # ... and, with the next frame, the count
    finally:
        a.shutdown()
        b.shutdown()
        stalled.shutdown()
    assert got == n
    assert 0 < queued < n and stalled.dropped == n - queued


def test_a_member_stopped_in_mid_send_delays_a_send_by_at_most_the_lock_wait(spec):
    a, b = members(spec, 2)
    group, port = spec.split(":")[1:]
    fd = os.open(lock_path(group, int(port)), os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)         # a member holding the send lock, stopped
        t0 = time.perf_counter()
        a.send(can.Message(arbitration_id=2, data=b"\x01", is_extended_id=False))
        waited = time.perf_counter() - t0
        fcntl.flock(fd, fcntl.LOCK_UN)
        got = drain(b)
    finally:
        os.close(fd)
        a.shutdown()
        b.shutdown()
    assert a.unordered == 1 and [m.arbitration_id for m in got] == [2]
    assert waited < 0.5                         # the lock wait is 20 ms; 0.5 s would be a stall


def test_a_sub_millisecond_receive_timeout_is_kept(spec):
    """A node waiting 0.3 ms for its next tick must not sleep a whole millisecond (a socket
    timeout is a poll() rounded up to whole ms): judged against a 1 ms select() on this machine,
    now, by medians."""
    (bus,) = members(spec, 1)
    waits, ref = [], []
    try:
        for _ in range(60):
            t0 = time.perf_counter()
            assert bus.recv(timeout=0.3e-3) is None
            t1 = time.perf_counter()
            select.select([], [], [], 1e-3)
            t2 = time.perf_counter()
            waits.append(t1 - t0)
            ref.append(t2 - t1)
    finally:
        bus.shutdown()
    waits.sort()
    ref.sort()
    assert waits[len(waits) // 2] >= 0.3e-3
    assert waits[len(waits) // 2] < 0.8 * ref[len(ref) // 2]


@pytest.mark.parametrize("payload", [
    b"\xdd\xff\xff\xff\xff" + bytes(5),                 # a msgpack header claiming a 4 G array
    b"\xc6\xff\xff\xff\xff",                            # ... a 4 GB binary
    bytes(60000),                                       # a datagram far over MAX_DATAGRAM
    record(dlc=100, data=bytes(100)),                  # a CAN frame longer than 64 bytes
    record(dlc=8, data=bytes(4)),                      # DLC != length
    record(is_fd=False, dlc=12, data=bytes(12)),       # classic CAN over 8 bytes
    record(arbitration_id=0x800),                      # standard id out of range
    record(unknown_key=1),                             # not a python-can record
    msgpack.packb([1, 2, 3]),
])
def test_hostile_datagrams_are_refused_and_counted(spec, payload):
    """issue 12.3: bounded before allocation; invalid CAN frames refused, never raised."""
    b, = members(spec, 1)
    rss = psutil.Process().memory_info().rss
    try:
        inject(spec, payload)
        inject(spec, record())                         # a good frame behind it still arrives
        got = drain(b)
        rejected = b.rejected
    finally:
        b.shutdown()
    assert [m.arbitration_id for m in got] == [3] and rejected == 1
    assert psutil.Process().memory_info().rss - rss < 50 * 2**20


def test_the_bus_is_python_can_udp_multicast_on_the_wire(spec):
    """A stock udp_multicast record is a frame here, and ours unpacks with python-can's code."""
    b, = members(spec, 1)
    msg = can.Message(arbitration_id=0x42, data=b"\x01\x02\x03", is_extended_id=False)
    try:
        inject(spec, pack_message(msg))
        got = drain(b)
    finally:
        b.shutdown()
    assert len(got) == 1 and got[0].equals(msg, timestamp_delta=None, check_channel=False,
                                           check_direction=False)


def _netns() -> list[str] | None:
    """A command prefix running in a fresh network namespace with only the loopback up."""
    unshare = shutil.which("unshare")
    if unshare is None or os.geteuid() != 0:
        return None
    ok = subprocess.run([unshare, "-n", "true"], capture_output=True).returncode == 0
    return [unshare, "-n", "sh", "-c"] if ok else None


@pytest.mark.skipif(_netns() is None, reason="needs root and unshare for a network namespace")
def test_no_network_route_embedded_works_stock_fails_clearly():
    probe = ("from hil.config import load\n"
             "from hil.transport.connect import BusUnavailable, embedded_bus, open_bus\n"
             "import can\n"
             "spec = embedded_bus().spec\n"
             "a, b = open_bus(spec, load().bus), open_bus(spec, load().bus)\n"
             "a.send(can.Message(arbitration_id=1, data=b'1', is_extended_id=False))\n"
             "print('embedded', b.recv(1.0) is not None)\n"
             "try:\n    open_bus('udp_multicast:239.74.163.2', load().bus)\n"
             "except BusUnavailable as e:\n    print('stock', e)\n")
    script = f"ip link set lo up && {sys.executable} -c \"{probe}\""
    out = subprocess.run([*_netns(), script], capture_output=True, text=True, timeout=60)
    assert "embedded True" in out.stdout, out.stderr
    assert "stock python-can's udp_multicast needs a route" in out.stdout, out.stdout + out.stderr


def udp_backlog(pid: int) -> int:
    """Bytes waiting in the receive queues of process ``pid``'s UDP sockets (/proc/net/udp)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    backlog = 0
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[9] in inodes:
            backlog += int(fields[4].split(":")[1], 16)
    return backlog


def test_can_logger_and_cantools_decode_read_our_frames(tmp_path, spec):
    log = tmp_path / "bus.log"
    group, port = spec.split(":")[1:]
    codec = Codec(load_database())
    values = codec.initial_values("PLANT_STATE") | {"TICK": 42, "YS": 0.0123456, "VX": -0.5}
    errors = (tmp_path / "logger.err").open("w")
    # Ctrl-C reaches the logger even when this test runs in the background of a shell (which
    # starts it with SIGINT ignored, inherited by every child: the logger would never flush).
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "udp_loopback", "-c", group,
                               "--bus-kwargs", f"port={port}", "--fd", "-f", str(log)],
                              stdout=subprocess.PIPE, stderr=errors, text=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert logger.stdout.readline().startswith("Connected to")
        with open_bus(spec, CFG_BUS) as bus:
            for _ in range(5):
                bus.send(codec.encode("PLANT_STATE", values))
            sent = udp_backlog(logger.pid)    # what waited for the logger right after sending
            # Ctrl-C once the logger has read them all (a loaded machine may not have run it yet;
            # a fixed sleep raced with that), then a moment to write the last one
            deadline = time.monotonic() + 60
            while udp_backlog(logger.pid) and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.2)
    finally:
        code = stop(logger, signal.SIGINT)       # the logger flushes and closes its file on Ctrl-C
        logger.stdout.close()
        errors.close()
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "-s", str(DBC)],
                         stdin=log.open(), capture_output=True, text=True, check=True).stdout
    lines = [x for x in out.splitlines() if "PLANT_STATE(" in x]
    assert lines, (f"no PLANT_STATE decoded; the logger wrote {log.read_text()[:400]!r}, exit "
                   f"{code}, {sent} bytes queued for it after the sends; its stderr: "
                   f"{(tmp_path / 'logger.err').read_text()[-600:]!r}")
    line = lines[0]
    assert "TICK: 42" in line and "YS: 0.0123456 m" in line and "VX: -0.5 m/s" in line


def test_runs_get_buses_of_their_own():
    with embedded_bus() as one, embedded_bus() as two:
        assert one.spec != two.spec
        a, = members(one.spec, 1)
        b, = members(two.spec, 1)
        try:
            a.send(can.Message(arbitration_id=1, data=b"1", is_extended_id=False))
            assert drain(b) == []
        finally:
            a.shutdown()
            b.shutdown()


def test_open_bus_bad_group_is_unavailable():
    with pytest.raises(BusUnavailable, match="not an IPv4 multicast group"):
        open_bus("udp_loopback:10.0.0.1:43113", CFG_BUS)
