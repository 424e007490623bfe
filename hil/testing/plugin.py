"""The pytest plugin (entry point ``pytest11: hil``): a ``bench`` per test, requirement checks.

Options: ``--hil-ecu emulated|external``, ``--hil-bus SPEC``, ``--hil-clock lockstep|realtime``,
``--hil-defect NAME`` (the emulated ECU with a seeded defect), ``--hil-rt`` (SCHED_FIFO on a bus),
``--hil-attempts N`` (real time: runs tried until one the bench can judge), ``--hil-config FILE``,
``--hil-no-figures``.

Fixtures:

* ``bench``: a fresh :class:`hil.Bench` configured from those options;
* ``bench_factory``: makes more of them (``bench_factory()``), e.g. for a module-scoped run;
  every run a bench makes records the attempts it took in the test that runs it (the user
  property ``hil_attempts``: a module-scoped run in the first test that uses it);
* ``hil``: the :class:`Checker` of this test: ``hil.check("ECU-SAFE-1", measured, limit, "<=",
  unit="s")`` records the requirement (measured, limit, verdict — in the JUnit XML as properties)
  and fails the test with "measured X, limit <= Y" when it is not met; ``hil.figure(result)``
  attaches the run's figure to the report (and, with ``--hil-log-dir``, writes its bus log).
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hil.bench.verdicts import Check
from hil.testing.bench import RT_ATTEMPTS, Bench, BenchError

RECORD_KEY = "hil_requirement"
ATTEMPTS_KEY = "hil_attempts"
FIGURES_ATTR = "_hil_figures"
_CURRENT: list[pytest.Item] = []     # the test running now (its setup, call and teardown)


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("hil", "HIL bench")
    g.addoption("--hil-ecu", default="emulated", choices=("emulated", "external"),
                help="the ECU under test (default: emulated)")
    g.addoption("--hil-bus", default=None, metavar="SPEC", help="bus spec as in `hil run --bus`")
    g.addoption("--hil-clock", default="lockstep", choices=("lockstep", "virtual", "realtime"),
                help="bench clock (default: lockstep)")
    g.addoption("--hil-defect", default=None, metavar="NAME",
                help="seeded defect of the emulated ECU (proof that the tests can fail)")
    g.addoption("--hil-rt", action="store_true",
                help="on a bus: the bench's thread and the emulated ECU SCHED_FIFO (as hil run --rt)")
    g.addoption("--hil-attempts", type=int, default=RT_ATTEMPTS, metavar="N",
                help="real time: a run the bench could not judge (its own late ticks, the machine "
                     f"stalled) is run again, up to N runs (default {RT_ATTEMPTS}); a FAIL never is")
    g.addoption("--hil-config", default=None, metavar="FILE", help="configuration YAML")
    g.addoption("--hil-log-dir", default=None, metavar="DIR",
                help="write each figured run's bus log (ASC with fault events) here")
    g.addoption("--hil-no-figures", action="store_true",
                help="draw no figures (a run whose report nobody reads: `hil test --defects`)")


@pytest.fixture(scope="session")
def bench_factory(request: pytest.FixtureRequest) -> Callable[..., Bench]:
    from hil.config import load

    opt = request.config.getoption
    cfg = load(opt("--hil-config"))

    def make(**kw: Any) -> Bench:
        args = {"ecu": opt("--hil-ecu"), "bus": opt("--hil-bus"), "clock": opt("--hil-clock"),
                "defect": opt("--hil-defect"), "rt": opt("--hil-rt"),
                "attempts": opt("--hil-attempts"), **kw}
        try:
            bench = Bench(cfg, **args)
        except BenchError as exc:
            pytest.skip(f"bench unavailable: {exc}")
        bench.on_run = _record_attempts
        return bench
    return make


def _record_attempts(attempts: int) -> None:
    if _CURRENT:
        _CURRENT[-1].user_properties.append((ATTEMPTS_KEY, attempts))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Any:
    _CURRENT.append(item)
    try:
        yield
    finally:
        _CURRENT.remove(item)


@pytest.fixture
def bench(bench_factory: Callable[..., Bench]) -> Bench:
    return bench_factory()


class Checker:
    """Requirement checks and figures of one test."""

    def __init__(self, item: pytest.Item) -> None:
        self.item = item

    def check(self, requirement: str, measured: float | None, limit: float, op: str = "<=",
              unit: str = "", note: str = "") -> Check:
        """Record ``measured op limit`` for ``requirement``; fail the test if it is not met."""
        c = Check(requirement, None if measured is None else float(measured), float(limit), op,
                  unit, note)
        self.item.user_properties.append((RECORD_KEY, json.dumps(c.as_dict())))
        if not c.passed:
            pytest.fail(c.describe() + (f" ({note})" if note else ""), pytrace=False)
        return c

    def figure(self, result: Any, title: str = "") -> None:
        """Attach the figure of ``result`` (a :class:`hil.Result`) to this test's report."""
        if self.item.config.getoption("--hil-no-figures"):
            return
        from hil.testing.figures import result_png

        png = result_png(result, title or self.item.name)
        log_dir = self.item.config.getoption("--hil-log-dir")
        if log_dir:
            n = len(getattr(self.item, FIGURES_ATTR, []))
            safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in self.item.name)
            result.save(Path(log_dir) / f"{safe}{f'-{n}' if n else ''}")
        figures = getattr(self.item, FIGURES_ATTR, [])
        figures.append(base64.b64encode(png).decode("ascii"))
        setattr(self.item, FIGURES_ATTR, figures)


@pytest.fixture
def hil(request: pytest.FixtureRequest) -> Checker:
    return Checker(request.node)


def records(report: pytest.TestReport) -> tuple[list[dict], list[str]]:
    """The requirement checks and figures (base64 PNG) a test report carries."""
    reqs = [json.loads(v) for k, v in report.user_properties if k == RECORD_KEY]
    return reqs, list(getattr(report, "hil_figures", []))


def attempts(report: pytest.TestReport) -> list[int]:
    """The attempts each run of the test took (its setup's runs included), in order."""
    return [int(v) for k, v in report.user_properties if k == ATTEMPTS_KEY]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Any:
    """Figures ride on the report (``report.hil_figures``), not in user_properties: junitxml
    writes every user property, and a PNG there would bloat the XML."""
    outcome = yield
    report = outcome.get_result()
    report.hil_figures = list(getattr(item, FIGURES_ATTR, []))
    if call.excinfo is not None and call.excinfo.errisinstance(BenchError):
        report.longrepr = f"hil bench: {call.excinfo.value}"   # one line, no traceback


def pytest_sessionfinish(session: pytest.Session) -> None:
    """The ECU processes and buses a bus-mode bench kept for the session end here."""
    from hil.testing.realbus import close_all

    close_all()
