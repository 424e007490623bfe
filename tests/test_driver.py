"""The runtime group on the wall clock: it sleeps in select() on its buses, wakes for a frame from
outside the group (or polls a bus without a file descriptor), and a paused runtime neither runs
nor keeps the group awake.

The nodes are the scheduler tests' (a gated pinger, an echo); every bound is derived from the
scenario (the answer wait, the tick), not from a run.
"""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest
from test_scheduler import DB, Echo, Pinger

from hil.config import load
from hil.contract.codec import Codec
from hil.runtime.clock import LockstepClock, RealTimeClock
from hil.runtime.driver import POLL, RuntimeGroup
from hil.runtime.node import Runtime
from hil.transport.connect import embedded_bus, open_bus
from hil.transport.inprocess import InProcessBus

#: The pinger's answer wait: a group that did not wake for the answer would tick this late.
LONG_WAIT = 50e-3
_channels = itertools.count()


@pytest.fixture(params=["udp_loopback", "inprocess"])
def ports(request):
    """A factory of ports on one bus: the embedded bus (a socket to wait on) or the in-process
    bus (none: the group polls it); ``selectable`` says which."""
    opened = []
    if request.param == "inprocess":
        channel = f"driver-{next(_channels)}"

        def port():
            opened.append(InProcessBus(channel))
            return opened[-1]
        port.selectable = False
        yield port
    else:
        cfg_bus = load().bus
        with embedded_bus() as bus:
            def port():
                opened.append(open_bus(bus.spec, cfg_bus))
                return opened[-1]
            port.selectable = True
            yield port
    for bus in opened:
        bus.shutdown()


def test_group_wakes_for_a_frame_from_outside_it(ports):
    """Lockstep: the pinger ticks as soon as the answer from a node outside the group (in a
    thread of its own) is in — not at the end of its answer wait."""
    n = 60
    ping = Runtime(Pinger(n), ports(), Codec(DB), LockstepClock(), answer_wait=LONG_WAIT,
                   tick_gated=True)
    ping.trace_sends("PLANT_STATE")
    echo = Runtime(Echo(), ports(), Codec(DB), LockstepClock())
    outside = threading.Thread(target=echo.run, kwargs={"max_seconds": 30.0})
    outside.start()
    try:
        group = RuntimeGroup(ping.clock, [ping])
        group.run(until=ping.done, max_time=ping.clock.now() + 2 * n * LONG_WAIT)
    finally:
        echo.stop()
        outside.join()
    _, sent = ping.sent("PLANT_STATE")
    assert len(sent) == n
    assert np.median(np.diff(sent)) < LONG_WAIT / 5


def test_a_paused_runtime_does_not_run_loses_what_came_and_does_not_wake_the_group(ports):
    """Real time, 1 kHz: the echo paused from tick 100 to 200 answers none of those ticks (their
    frames are dropped when it resumes) and answers the others; meanwhile its port fills, yet
    the group wakes only for the pinger's deadlines — once a tick, plus a poll every
    :data:`~hil.runtime.driver.POLL` on a bus it cannot select() on — instead of spinning on a
    port it does not read (thousands of wake-ups a tick)."""
    n, pause, resume = 300, 100, 200
    clock = RealTimeClock()
    ping = Runtime(Pinger(n), ports(), Codec(DB), clock)
    echo = Runtime(Echo(), ports(), Codec(DB), clock)
    group = RuntimeGroup(clock, [ping, echo])
    wakes: list[float] = []          # the wall time of each wake-up while the echo is paused

    def faults(now: float) -> None:
        i = ping.node.i
        if pause <= i < resume and echo not in group.paused:
            group.pause(echo)
        elif i >= resume and echo in group.paused:
            group.resume(echo)
        if echo in group.paused:
            wakes.append(time.perf_counter())

    group.before_instant = faults
    group.run(until=ping.done, max_time=clock.now() + 30.0)
    answered = ping.node.answered
    margin = 10          # catch-up ticks may cross an edge within one instant
    assert not answered & set(range(pause + margin, resume))
    for lo, hi in ((0, pause), (resume + margin, n - margin)):
        assert len(answered & set(range(lo, hi))) >= 0.9 * (hi - lo)
    polls = 0 if ports.selectable else (wakes[-1] - wakes[0]) / POLL
    assert len(wakes) <= 2 * (resume - pause) + 10 + polls
