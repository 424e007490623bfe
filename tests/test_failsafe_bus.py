"""A failing bus (issue 12, items 6 and 2 of its brief): recv, send or shutdown raising OSError or
can.CanError, in a node process and in the runner. Each ends with one line naming the node and
the bus, exit 1, no traceback; the node still writes its report, the runner its metrics.json and
the bus log.

The failure is injected deterministically by a python-can ``BusABC`` wrapper around the real bus,
given to the code under test where it opens its bus (``open_bus``); the node and the runner run in
this process so that the wrapper reaches them.
"""

from __future__ import annotations

import gc
import json
import signal

import can
import pytest

from hil import cli
from hil.transport.connect import embedded_bus

OPS = ("recv", "send", "shutdown")
ERRORS = {"OSError": lambda: OSError(5, "Input/output error"),
          "CanError": lambda: can.CanError("adapter unplugged")}


class FailingBus(can.BusABC):
    """``bus`` whose ``op`` raises ``error()`` once it has worked ``after`` times (for recv: once
    ``after`` frames came through); everything else is the wrapped bus's."""

    def __init__(self, bus: can.BusABC, op: str, error, after: int = 0) -> None:
        self.bus, self.op, self.error, self.after = bus, op, error, after
        self.worked = 0
        self.raised = 0
        super().__init__(channel=bus.channel_info)

    def _check(self, op: str) -> None:
        if op == self.op and self.worked >= self.after:
            self.raised += 1
            raise self.error()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check("send")
        self.bus.send(msg, timeout)
        self.worked += self.op == "send"

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._check("recv")
        msg = self.bus.recv(timeout)
        self.worked += self.op == "recv" and msg is not None
        return msg, True

    def shutdown(self) -> None:
        try:
            self._check("shutdown")
        finally:
            self.bus.shutdown()
            super().shutdown()


@pytest.fixture()
def restore_process():
    """A node run in this process sets a SIGTERM handler and freezes the collector: undone."""
    handler = signal.getsignal(signal.SIGTERM)
    yield
    signal.signal(signal.SIGTERM, handler)
    gc.unfreeze()


def _wrapping(monkeypatch, module: str, op: str, error, after: int) -> list[FailingBus]:
    """Make ``module.open_bus`` hand out :class:`FailingBus` wrappers; returns them as made."""
    import importlib

    mod = importlib.import_module(module)
    real, made = mod.open_bus, []

    def open_failing(*args, **kwargs):
        made.append(FailingBus(real(*args, **kwargs), op, error, after))
        return made[-1]

    monkeypatch.setattr(mod, "open_bus", open_failing)
    return made


def _one_line(err: str, *words: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if all(w in line for w in words)]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("error", ERRORS)
@pytest.mark.parametrize("op", OPS)
def test_a_node_whose_bus_fails_says_so_in_one_line_and_reports(op, error, tmp_path, monkeypatch,
                                                                 capsys, restore_process):
    made = _wrapping(monkeypatch, "hil.commands.nodes", op, ERRORS[error], after=0)
    report = tmp_path / "ecu.json"
    with embedded_bus() as bus:
        code = cli.main(["ecu", "--bus", bus.spec, "--clock", "lockstep", "--report", str(report),
                         "--max-seconds", "0.3"])
    err = capsys.readouterr().err
    assert made and made[0].raised >= 1          # the failure was injected, where asked
    assert code == 1
    line = _one_line(err, "failed")
    assert line.startswith("hil ecu: the bus " + bus.spec) and error in line
    assert ("on shutdown" in line) == (op == "shutdown")
    doc = json.loads(report.read_text())         # the node's measurements are not lost
    assert doc["node"] == "ECU" and doc["bus_failure"] in line


RUN = ["run", "--clock", "lockstep", "--case", "active2", "--no-figures", "--no-mf4", "--no-compare"]


@pytest.mark.slow
@pytest.mark.parametrize(("op", "error", "after", "duration"), [
    # mid-run: the start-up takes a few hundred frames, a tick four or more (the runner reads all)
    ("recv", "OSError", 2000, 1.0),
    ("recv", "CanError", 2000, 1.0),
    # the 6th BENCH_CONTROL: cyclic on the wall clock, so the run must last longer than 0.5 s of
    # wall time however fast lockstep goes
    ("send", "CanError", 5, 3.0),
    ("send", "OSError", 5, 3.0),
    ("shutdown", "OSError", 0, 1.0),      # after a run that completed
    ("shutdown", "CanError", 0, 1.0),
])
def test_the_runner_whose_bus_fails_ends_the_run_in_one_line_and_keeps_its_results(
        op, error, after, duration, tmp_path, monkeypatch, capsys, cfg):
    made = _wrapping(monkeypatch, "hil.bench.session", op, ERRORS[error], after)
    code = cli.main([*RUN, "--duration", f"{duration:g}", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert made and made[0].raised == 1           # failed once, never used again
    assert code == 1
    line = _one_line(err, "the bus udp_loopback:", f"failed on {'receive' if op == 'recv' else op}")
    assert error in line
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["verdict"]["verdict"] == "FAIL" and m["exit_reason"] in line
    if op == "shutdown":       # every tick ran; the bus failed as it was closed
        assert m["exit_reason"].startswith("completed, but")
        assert m["ticks_recorded"] == round(duration / cfg.bench.tick)
    else:
        assert 0 < m["simulated_s"] < duration
    frames = list(can.ASCReader(str(tmp_path / "bus.asc")))
    assert len(frames) == m["frames_logged"] > after
