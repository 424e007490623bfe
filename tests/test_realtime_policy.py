"""The real-time policy (hil.runtime.realtime): one rule for every bench process."""

from __future__ import annotations

import os

import pytest

from hil.runtime import realtime


def test_the_ecu_runs_above_the_plant_above_the_controller():
    p = {n: realtime.priority(n) for n in ("ecu", "plant", "controller")}
    assert p == {"ecu": realtime.BASE_PRIORITY + 2, "plant": realtime.BASE_PRIORITY + 1,
                 "controller": realtime.BASE_PRIORITY}
    assert realtime.priority("ecu", base=20) == 22


@pytest.mark.parametrize("text, cpus", [("1", {1}), ("0,1", {0, 1}), (" 0 , 1 ,", {0, 1})])
def test_cpus_parse(text, cpus):
    assert realtime.parse_cpus(text) == cpus


@pytest.mark.parametrize("text, says", [("a", "expected CPU numbers"), (",", "no CPU given")])
def test_bad_cpus_are_refused_with_the_option(text, says):
    with pytest.raises(ValueError, match=says) as exc:
        realtime.parse_cpus(text)
    assert "--cpu" in str(exc.value)


def test_without_rt_nothing_changes_and_the_report_says_so():
    before = os.sched_getscheduler(0)
    doc = realtime.apply("plant", False)
    assert (doc["requested"], doc["policy"], doc["priority"]) == (False, "SCHED_OTHER", 0)
    assert doc["cpus"] == sorted(os.sched_getaffinity(0))
    assert os.sched_getscheduler(0) == before


def test_rt_is_granted_at_the_node_s_priority_or_refused_with_a_warning():
    said = []
    doc = realtime.apply("ecu", True, warn=said.append)
    try:
        if doc["policy"] == "SCHED_FIFO":
            assert doc["priority"] == realtime.priority("ecu") and not said
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            assert os.sched_getparam(0).sched_priority == realtime.priority("ecu")
        else:
            assert "refused" in doc and len(said) == 1 and "SCHED_FIFO" in said[0]
    finally:
        realtime.drop(doc)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_fifo_gives_the_thread_back_every_cpu():
    every, cpus = os.sched_getaffinity(0), realtime.rt_cpus()
    with realtime.fifo("plant", True):
        assert os.sched_getaffinity(0) == ({cpus[1]} if cpus else every)   # the bench's CPU
    assert os.sched_getaffinity(0) == every and os.sched_getscheduler(0) == os.SCHED_OTHER
