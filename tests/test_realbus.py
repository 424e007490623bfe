"""The part of the test bench on a real bus that decides its time base: the frame log's stamps
(deterministic, no bus)."""

from __future__ import annotations

import pytest

from hil.bench.observers import FrameLog, observe
from hil.contract.codec import Codec, load_database
from hil.contract.enums import Clock, Command, Scenario
from hil.runtime.clock import LockstepClock, RealTimeClock
from hil.testing.realbus import BenchClock, LogPort

TICK = 1e-3
WAIT = 1e-3     # the plant's answer wait past a tick (bench.realtime_wait)


@pytest.fixture
def codec():
    return Codec(load_database())


def _frame(codec, name, k, sent):
    """``name`` with TICK ``k`` (every other signal 0), sent at ``sent``."""
    msg = codec.encode(name, {**{s.name: 0 for s in codec.message(name).signals}, "TICK": k})
    msg.timestamp = sent
    return msg


def _tap(port, msg):
    """``msg`` to the log as the bench's tap gives it: with the timestamp it came with."""
    port(msg, msg.timestamp)


def _state(codec, k, sent):
    return _frame(codec, "PLANT_STATE", k, sent)


def test_real_time_log_is_on_the_plant_schedule_and_ends_with_the_run(codec):
    clock = BenchClock(RealTimeClock(), 0.0)
    port = LogPort(codec, clock, TICK, end=4 * TICK, wait=0.0)
    _tap(port, _state(codec, 0, 50.0))        # before start(): not the run's
    clock.start()
    epoch = 1000.0
    # tick 1 is the least late: it defines the schedule; tick 0 came 0.3 ms late
    for k, late in ((0, 3e-4), (1, 0.0), (2, 1e-4), (3, 2e-4)):
        _tap(port, _state(codec, k, epoch + k * TICK + late))
    _tap(port, _state(codec, 5, epoch + 5 * TICK))   # after the run's end: cut
    log = FrameLog(codec)
    port.flush(log)
    t = [f.t for f in log.frames]
    assert t == pytest.approx([3e-4, TICK, 2 * TICK + 1e-4, 3 * TICK + 2e-4], abs=1e-9)
    assert [f.wall for f in log.frames][0] == epoch + 3e-4    # the sender's stamp is kept


def test_lockstep_log_stamps_each_frame_with_the_plant_time_it_came_at(codec):
    clock = BenchClock(LockstepClock(), 0.0)
    clock.start()
    port = LogPort(codec, clock, TICK, end=1.0, wait=WAIT)
    _tap(port, _state(codec, 7, 0.0))
    status = _frame(codec, "ECU_STATUS", 7, 123.0)         # a wall stamp: not the bench's time
    _tap(port, status)
    log = FrameLog(codec)
    port.flush(log)
    assert [f.t for f in log.frames] == [7 * TICK, 7 * TICK]


def _start(codec, sent):
    msg = codec.encode("BENCH_CONTROL", {"COMMAND": Command.START, "SCENARIO": Scenario.ACTIVE2,
                                         "CLOCK": Clock.REALTIME})
    msg.timestamp = sent
    return msg


@pytest.mark.parametrize("in_flight", [False, True], ids=["before START", "after START"])
def test_an_ecu_status_before_the_runs_first_plant_state_is_not_the_runs(codec, in_flight):
    """The ECU runs on between a session's runs (SAFE plant_timeout in real time, its timer
    answering on the previous run's last TICK): such a frame, on the bus before this run's START
    or in flight at it, answers none of this run's ticks — a `hil test --rt` re-run of a run as
    long read it as a second answer to its last tick, at the valve's open GAP."""
    clock = BenchClock(RealTimeClock(), 0.0)
    port = LogPort(codec, clock, TICK, end=4 * TICK, wait=0.0)
    clock.start()
    epoch = 1000.0
    leftover = _frame(codec, "ECU_STATUS", 3, epoch - (1e-4 if in_flight else 3e-4))
    frames = [leftover, _start(codec, epoch - 2e-4)]
    for k in range(4):
        frames += [_state(codec, k, epoch + k * TICK),
                   _frame(codec, "ECU_STATUS", k, epoch + k * TICK + 2e-4)]
    for msg in sorted(frames, key=lambda m: m.timestamp):
        _tap(port, msg)
    log = FrameLog(codec)
    port.flush(log)
    assert log.frames[0].name == "BENCH_CONTROL"
    answers = [f for f in log.frames if f.name == "ECU_STATUS"]
    assert [int(f.values["TICK"]) for f in answers] == [0, 1, 2, 3]
    assert [f.t for f in answers] == pytest.approx([k * TICK + 2e-4 for k in range(4)], abs=1e-9)


def _answered_run(codec, last_late, answer_after):
    """A real-time run of 4 ticks, each answered 0.3 ms after its PLANT_STATE but the last, whose
    PLANT_STATE comes ``last_late`` after its deadline and its answer ``answer_after`` that: the
    frame log's latency observer."""
    clock = BenchClock(RealTimeClock(), 0.0)
    port = LogPort(codec, clock, TICK, end=4 * TICK, wait=WAIT)
    clock.start()
    epoch = 1000.0
    for k in range(4):
        sent = epoch + k * TICK + (last_late if k == 3 else 0.0)
        _tap(port, _state(codec, k, sent))
        _tap(port, _frame(codec, "ECU_STATUS", k, sent + (answer_after if k == 3 else 3e-4)))
    log = FrameLog(codec)
    port.flush(log)
    return observe(log, end=4 * TICK).latency


@pytest.mark.parametrize(("last_late", "answer_after"), [
    (0.7e-3, 0.4e-3),     # the last tick ran late, its answer on time: after the run's end
    (0.0, 1.8e-3),        # a late answer to the last tick, within the plant's wait
    (1.5e-3, 0.9e-3),     # the last tick later than the next deadline: its wait from there
])
def test_real_time_log_keeps_the_answer_the_plant_would_take_for_its_last_tick(
        codec, last_late, answer_after):
    lat = _answered_run(codec, last_late, answer_after)
    assert (lat["unanswered"], lat["answered"]) == (0, 4)
    assert lat["answers_s"][3] == pytest.approx(answer_after, abs=1e-9)


@pytest.mark.parametrize(("last_late", "answer_after"), [(0.0, 2.1e-3), (1.5e-3, 1.1e-3)])
def test_real_time_log_ends_with_the_plants_wait_for_its_last_tick(codec, last_late, answer_after):
    """An answer later than the plant would wait for it is unanswered, as for any other tick."""
    lat = _answered_run(codec, last_late, answer_after)
    assert (lat["unanswered"], lat["answered"]) == (1, 3)


def test_lockstep_log_ends_with_the_run(codec):
    """Lockstep stays exact: the log ends at the run's end, whatever the wait."""
    clock = BenchClock(LockstepClock(), 0.0)
    clock.start()
    port = LogPort(codec, clock, TICK, end=4 * TICK, wait=WAIT)
    for k in range(6):      # plant time moves with each PLANT_STATE: 4 and 5 are past the end
        _tap(port, _state(codec, k, 0.0))
    log = FrameLog(codec)
    port.flush(log)
    assert [f.t for f in log.frames] == pytest.approx([k * TICK for k in range(5)])
