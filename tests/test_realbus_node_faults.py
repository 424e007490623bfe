"""Node faults on a bus: the bench's stimulus (the controller) paused and killed by the runner on
the embedded bus in lockstep, against the emulated ECU in a process of its own — the same
marks, reactions and ECU states as in virtual time, now through the runtime group on the wall
clock (an ECU process per module: it takes seconds to start)."""

from __future__ import annotations

import numpy as np
import pytest

from hil import Bench
from hil.testing import realbus
from hil.testing.bench import BenchError
from hil.transport.connect import embedded_bus

START, LENGTH, END = 0.03, 0.02, 0.08
#: The ECU goes SAFE after its command timeout; the README's acceptance limit for it.
SAFE_WITHIN = 6e-3
#: Bench times are k * tick in floating point (36 * 1e-3 = 0.036000000000000004): compare with it.
EPS = 1e-9


@pytest.fixture(scope="module")
def bus_spec():
    with embedded_bus() as bus:
        try:
            yield bus.spec
        finally:
            realbus.close_all()


def _bench(cfg, spec: str) -> Bench:
    bench = Bench(cfg, bus=spec, clock="lockstep")
    bench.stimulate(gap_ref=2e-4)
    return bench


@pytest.mark.slow
def test_paused_stimulus_on_a_bus_takes_the_ecu_safe_and_the_run_resumes(cfg, bus_spec):
    bench = _bench(cfg, bus_spec)
    fault = bench.inject("node_pause", START, duration=LENGTH, node="controller")
    r = bench.run(END)
    start, end = r.fault_window(fault.label)
    assert (start, end) == (START, START + LENGTH)                  # both edges marked
    assert r.observations.pace["answer_timeouts"] == 0              # the plant was not held up
    assert r.observations.reactions[0]["safe_after_s"] <= SAFE_WITHIN + EPS
    t, _ = r.signal("GAP_CMD.GAP_REF")
    k = np.rint(t / cfg.bench.tick)
    # Paused at tick 30, it answers no PLANT_STATE from 30 on; resumed at 50, it answers 50.
    assert not np.any((k >= START / cfg.bench.tick) & (k < (START + LENGTH) / cfg.bench.tick))
    assert np.any(k == round((START + LENGTH) / cfg.bench.tick))   # ... and at once again
    entry = r.observations.ecu["safe_entries"][0]
    assert start < entry["t"] <= start + SAFE_WITHIN + EPS
    assert entry["left_t"] <= end + 2 * cfg.bench.tick


@pytest.mark.slow
def test_killed_stimulus_on_a_bus_leaves_the_ecu_safe_to_the_end(cfg, bus_spec):
    bench = _bench(cfg, bus_spec)
    fault = bench.inject("node_kill", START, node="controller")
    r = bench.run(END)
    start, end = r.fault_window(fault.label)
    assert start == START and end == END                              # it never ends
    assert r.observations.pace["answer_timeouts"] == 0
    t, _ = r.signal("GAP_CMD.GAP_REF")
    k = np.rint(t / cfg.bench.tick)
    assert t.size and not np.any(k >= START / cfg.bench.tick)       # killed at tick 30: no answer
    entry = r.observations.ecu["safe_entries"][0]
    assert start < entry["t"] <= start + SAFE_WITHIN + EPS
    assert "left_t" not in entry                                      # no command came back


def test_pausing_the_plant_on_a_bus_is_refused(cfg):
    bench = Bench(cfg, bus="udp_loopback:239.74.163.9", clock="lockstep")
    bench.inject("node_pause", START, duration=LENGTH, node="plant")
    with pytest.raises(BenchError, match="not the plant on a bus"):
        bench.run(END)
