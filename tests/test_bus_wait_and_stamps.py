"""The embedded bus's send lock and receive times: a wait for the lock (one global frame order)
sleeps in the kernel, ends the moment the holder unlocks and is bounded by LOCK_WAIT against a
holder that stopped; a received frame keeps the kernel's receive time, and the bus log uses it."""

from __future__ import annotations

import fcntl
import os
import signal
import statistics
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import can
import pytest

from hil.bench.busrecorder import BusLog
from hil.config import load
from hil.transport.connect import embedded_bus, open_bus
from hil.transport.multicast import LOCK_WAIT, lock_path


@pytest.fixture()
def pair():
    with embedded_bus() as hub:
        a, b = (open_bus(hub.spec, load().bus) for _ in range(2))
        try:
            yield hub.spec, a, b
        finally:
            a.shutdown()
            b.shutdown()


@contextmanager
def held(spec: str, seconds: float) -> Iterator[None]:
    """Another member holds the send lock (a second open file of it) for ``seconds``."""
    group, port = spec.split(":")[1:]
    fd = os.open(lock_path(group, int(port)), os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    timer = threading.Timer(seconds, fcntl.flock, (fd, fcntl.LOCK_UN))
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def drain(bus: can.BusABC) -> list[can.Message]:
    return list(iter(lambda: bus.recv(0.2), None))


def timed_send(bus: can.BusABC) -> tuple[float, float]:
    """``(wall, CPU of this thread)`` seconds one send took."""
    t0, c0 = time.perf_counter(), time.thread_time()
    bus.send(can.Message(arbitration_id=2, data=b"\x01", is_extended_id=False))
    return time.perf_counter() - t0, time.thread_time() - c0


def test_a_send_waits_for_the_holder_asleep_and_goes_out_in_order(pair):
    """Short holds, as a holder's sendto is: the waiter must sleep through them, not spin."""
    spec, a, b = pair
    hold = 300e-6
    walls, cpus = [], []
    for _ in range(21):
        with held(spec, hold):
            wall, cpu = timed_send(a)
        walls.append(wall)
        cpus.append(cpu)
    assert a.unordered == 0 and len(drain(b)) == 21
    wall, cpu = statistics.median(walls), statistics.median(cpus)
    assert hold * 0.8 <= wall < LOCK_WAIT        # woken by the unlock, not by the bound
    assert cpu < wall / 3                          # a spinning wait costs its whole wall time
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)


def test_a_stopped_holder_delays_a_send_by_the_lock_wait_asleep(pair):
    spec, a, b = pair
    with held(spec, 10.0):
        wall, cpu = timed_send(a)
    assert a.unordered == 1 and b.recv(1.0).arbitration_id == 2
    assert LOCK_WAIT * 0.9 <= wall < 0.5
    assert cpu < wall / 2
    # The lock given up on is not kept: the next send takes it at once.
    assert timed_send(a)[0] < LOCK_WAIT and a.unordered == 1


def test_a_send_from_another_thread_is_bounded_too(pair):
    """send_periodic's thread cannot be woken by SIGALRM (delivered to the main thread): it polls."""
    spec, a, _ = pair
    out: list[tuple[float, float]] = []
    with held(spec, 10.0):
        t = threading.Thread(target=lambda: out.append(timed_send(a)))
        t.start()
        t.join(5.0)
    assert a.unordered == 1 and LOCK_WAIT * 0.9 <= out[0][0] < 0.5


def test_a_sigalrm_handler_of_the_application_is_left_alone(pair):
    spec, a, _ = pair
    calls: list[int] = []

    def mine(signum, frame):
        calls.append(signum)

    previous = signal.signal(signal.SIGALRM, mine)
    try:
        with held(spec, 10.0):
            wall, _ = timed_send(a)
        assert signal.getsignal(signal.SIGALRM) is mine and not calls
    finally:
        signal.signal(signal.SIGALRM, previous)
    assert a.unordered == 1 and wall < 0.5


def test_a_frame_read_late_keeps_its_receive_time(pair):
    """The kernel's receive time (SO_TIMESTAMPNS), not the read's: a batch keeps each frame's time."""
    _, a, b = pair
    sent = []
    for i in range(3):
        sent.append(time.time())
        a.send(can.Message(arbitration_id=i, data=b"\x01", is_extended_id=False))
        time.sleep(0.02)
    read = time.time()
    got = drain(b)
    assert [m.arbitration_id for m in got] == [0, 1, 2]
    for m, t in zip(got, sent, strict=True):
        assert t <= m.timestamp < t + 0.01 < read     # 20 ms apart, read after all of them


def test_the_bus_log_puts_a_received_frame_at_its_receive_time(tmp_path):
    log = BusLog(tmp_path / "bus.asc")
    try:
        time.sleep(0.05)
        early = can.Message(timestamp=log.epoch + 0.01, arbitration_id=1, is_extended_id=False)
        assert log.log(early, is_rx=True) == pytest.approx(0.01)
        # On another clock (an adapter's uptime): the time it was read.
        other = can.Message(timestamp=12.5, arbitration_id=1, is_extended_id=False)
        assert log.log(other, is_rx=True) >= 0.05
        # Sent frames are logged now; the log never goes back in time.
        tx = log.log(can.Message(timestamp=log.epoch, arbitration_id=2, is_extended_id=False), False)
        assert tx >= 0.05 and log.log(early, is_rx=True) == tx
    finally:
        log.close()


def test_a_blocked_sigalrm_falls_back_to_polling(pair):
    """The timer's signal could not end a blocking wait: the wait polls, still bounded."""
    spec, a, _ = pair
    signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGALRM])
    try:
        with held(spec, 10.0):
            wall, _ = timed_send(a)
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGALRM])
    assert a.unordered == 1 and LOCK_WAIT * 0.9 <= wall < 0.5
