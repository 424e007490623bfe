"""Every figure shades each injected fault's window: checked on the matplotlib objects (the
axes' patches), not on pixels."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.patches import Polygon, Rectangle

from hil import Bench, Step
from hil.bench.faults import FaultEvent
from hil.report.bench import signals_figure
from hil.testing.figures import ecu_state_figure, result_figure


def spans(ax) -> list[float]:
    """The x extent [data] of each axvspan of ``ax`` (a Rectangle, or a Polygon before mpl 3.9),
    sorted and flat: [start, end, start, end, ...]."""
    out = []
    for p in ax.patches:
        if isinstance(p, Rectangle):
            out.append((p.get_x(), p.get_x() + p.get_width()))
        elif isinstance(p, Polygon):
            x = p.get_xy()[:, 0]
            out.append((float(x.min()), float(x.max())))
    return [x for span in sorted(out) for x in span]


@pytest.fixture(scope="module")
def two_faults(cfg):
    """A timed fault and one ended by a frame count, in lockstep."""
    bench = Bench(cfg)
    bench.stimulate(gap_ref=Step(at=0.01, before=2e-4, after=2.5e-4))
    bench.inject("stop", 0.03, "GAP_CMD", duration=0.01)
    bench.inject("counter", 0.06, "GAP_CMD", count=4, mode="freeze")
    return bench.run(0.09)


def test_test_bench_figure_shades_each_fault(two_faults):
    r = two_faults
    windows = sorted(r.fault_window(label) for label in {e.label for e in r.events})
    assert windows[0] == pytest.approx((0.03, 0.04))
    assert windows[1][0] == pytest.approx(0.06) and windows[1][1] > 0.06   # ended by its count
    fig = result_figure(r, "two faults")
    try:
        main_axes = [ax for ax in fig.axes if ax.get_xlabel() or ax.get_ylabel() == "gap [µm]"]
        assert len(main_axes) == 2
        for ax in main_axes:
            assert spans(ax) == pytest.approx([x for w in windows for x in w])
    finally:
        plt.close(fig)


def test_ecu_state_figure_shades_a_fault_that_never_ended():
    t = np.arange(0.0, 0.1, 1e-3)
    state, fault = np.zeros_like(t), np.zeros_like(t)
    events = [FaultEvent(0.02, "start", "stop GAP_CMD", "stop"),
              FaultEvent(0.03, "end", "stop GAP_CMD", "stop"),
              FaultEvent(0.07, "start", "crc GAP_CMD", "crc")]
    fig = ecu_state_figure(t, state, fault, events)
    try:
        assert spans(fig.axes[0]) == pytest.approx([0.02, 0.03, 0.07, float(t[-1])])
    finally:
        plt.close(fig)


def test_hil_run_signals_figure_shades_each_fault_window():
    t = np.arange(0.0, 0.5, 1e-3)
    sig = {k: np.zeros_like(t) for k in ("ys", "yr", "gap_ref", "gap", "c_opt")} | {"t": t}
    windows = [{"label": "stop GAP_CMD", "kind": "stop", "start_s": 0.2, "end_s": 0.22, "ended": True},
               {"label": "drop GAP_CMD", "kind": "drop", "start_s": 0.3, "end_s": 0.5, "ended": False},
               {"label": "crc GAP_CMD", "kind": "crc", "start_s": None, "end_s": None, "ended": False}]
    fig = signals_figure(sig, {"case": "active2", "clock": "lockstep", "faults": windows})
    try:
        assert len(fig.axes) == 3
        for ax in fig.axes:
            assert spans(ax) == pytest.approx([0.2, 0.22, 0.3, float(t[-1])])
    finally:
        plt.close(fig)
