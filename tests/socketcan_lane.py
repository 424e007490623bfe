"""The SocketCAN lane: tests marked ``socketcan`` run where SocketCAN is.

A test marked ``socketcan`` needs a SocketCAN interface ``vcan0`` (CAN FD MTU), Debian's
can-utils and ``ip``. Where this kernel has SocketCAN the tests run here, as any other. Where it
has none (``CONFIG_CAN`` unset), they are not skipped: the session runs all of them at once in a
QEMU guest that has it (``tools/vcan-guest``, the same checkout and virtual environment, seen
read-write), and each reports here the outcome it had there, with its own report text. A guest
that cannot start fails every one of them, naming why.

In the guest (``HIL_LANE_REPORT`` set) this plugin writes each test's reports to that file for
the host session to read back.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.transport.connect import socketcan_available

MARK = "socketcan"
GUEST = Path(__file__).resolve().parents[1] / "tools" / "vcan-guest"
REPORT_ENV = "HIL_LANE_REPORT"
#: The guest's own time limit for the whole lane [s]; the lane's tests are budgeted to ~15 min.
LANE_TIMEOUT_S = float(os.environ.get("HIL_LANE_TIMEOUT", "2700"))
#: A short lockstep run on the embedded bus: every kernel and the PID's tuning, compiled and cached.
WARM_UP = [sys.executable, "-m", "hil", "run", "--clock", "lockstep", "--duration", "0.05",
           "--out", "runs/socketcan-lane-warm-up", "--no-figures", "--no-mf4", "-q"]


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{MARK}: needs SocketCAN (vcan0); run in a QEMU guest where this kernel has none")
    if os.environ.get(REPORT_ENV):
        config.pluginmanager.register(GuestRecorder(Path(os.environ[REPORT_ENV])), "lane-recorder")


def native() -> bool:
    """True where the tests marked socketcan run in this process's kernel."""
    return socketcan_available() or bool(os.environ.get(REPORT_ENV))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if native():
        return
    delegated = [item for item in items if item.get_closest_marker(MARK)]
    if delegated:
        config.stash[LANE] = Lane(config, delegated)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> bool | None:
    lane = item.config.stash.get(LANE, None)
    if lane is None or item.nodeid not in lane.nodeids:
        return None
    lane.report(item)
    return True


def pytest_terminal_summary(terminalreporter, exitstatus, config: pytest.Config) -> None:
    lane = config.stash.get(LANE, None)
    if lane is not None and lane.wall_s is not None:
        terminalreporter.write_line(
            f"SocketCAN lane: {len(lane.nodeids)} tests in a QEMU guest with vcan0, "
            f"{lane.wall_s:.0f} s wall (guest exit {lane.rc}); its output: {lane.log}")
        startup = lane.root / "runs" / "socketcan-lane-startup.json"
        if startup.exists():
            terminalreporter.write_line(f"SocketCAN lane: CPU to READY in the guest [s]: "
                                        f"{startup.read_text()}")


class Lane:
    """The guest run of every delegated test, started on the first one's turn."""

    def __init__(self, config: pytest.Config, items: list[pytest.Item]) -> None:
        self.config = config
        self.nodeids = [item.nodeid for item in items]
        self.root = Path(str(config.rootpath))
        self.log = self.root / "runs" / "socketcan-lane.log"
        self.results: dict[str, dict] | None = None
        self.failure: str | None = None
        self.wall_s: float | None = None
        self.rc: int | None = None

    def run(self) -> None:
        report = self.root / "runs" / "socketcan-lane.json"
        report.parent.mkdir(parents=True, exist_ok=True)
        report.unlink(missing_ok=True)
        (self.root / "runs" / "socketcan-lane-startup.json").unlink(missing_ok=True)
        # -v: each test's name and outcome in the log as it ends; its files in the checkout.
        basetemp = self.root / "runs" / "socketcan-lane-tmp"
        cmd = [str(GUEST), "--", "env", f"{REPORT_ENV}={report}", sys.executable, "-m", "pytest",
               "-v", "-rs", "--color=no", "-p", "no:cacheprovider", f"--basetemp={basetemp}",
               "-m", MARK, *self.nodeids]
        # Kernels compiled for a generic x86-64 are cached under a key the guest's CPU shares:
        # compiled here once (the host is an order of magnitude faster), loaded there.
        env = {**os.environ, "HIL_GUEST_TIMEOUT": f"{LANE_TIMEOUT_S:.0f}", "NUMBA_CPU_NAME": "generic"}
        t0 = time.monotonic()
        with self.log.open("w") as log:
            log.write("$ " + shlex.join(WARM_UP) + "\n")
            log.flush()
            subprocess.run(WARM_UP, cwd=self.root, env=env, stdout=log, stderr=subprocess.STDOUT,
                           stdin=subprocess.DEVNULL, timeout=900)
            log.write(f"(warm-up: {time.monotonic() - t0:.0f} s)\n$ " + shlex.join(cmd) + "\n")
            log.flush()
            try:
                self.rc = subprocess.run(cmd, cwd=self.root, env=env, stdout=log,
                                         stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL).returncode
            except OSError as exc:
                self.rc = 125
                log.write(f"cannot start {GUEST}: {exc}\n")
            log.write(f"(lane: {time.monotonic() - t0:.0f} s in all, guest exit {self.rc})\n")
        self.wall_s = time.monotonic() - t0
        try:
            self.results = json.loads(report.read_text())
        except (OSError, ValueError):
            self.results = {}
        if not self.results:
            tail = "".join(self.log.read_text().splitlines(keepends=True)[-25:])
            self.failure = (f"the SocketCAN guest ran no test (exit {self.rc}, "
                            f"{self.wall_s:.0f} s); the end of {self.log}:\n{tail}")

    def report(self, item: pytest.Item) -> None:
        if self.results is None:
            self.run()
        ihook = item.ihook
        ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
        phases = (self.results or {}).get(item.nodeid)
        if phases is None:
            why = self.failure or f"the guest reported nothing for it (exit {self.rc}); see {self.log}"
            phases = {"setup": {"outcome": "failed", "longrepr": why, "duration": 0.0}}
        for when in ("setup", "call", "teardown"):
            if when in phases:
                ph = phases[when]
                longrepr = ph["longrepr"]
                if ph["outcome"] == "skipped" and longrepr:
                    longrepr = (str(item.path), item.location[1] or 0, longrepr)
                ihook.pytest_runtest_logreport(report=pytest.TestReport(
                    nodeid=item.nodeid, location=item.location, keywords={MARK: 1},
                    outcome=ph["outcome"], longrepr=longrepr, when=when,
                    duration=ph["duration"],
                    sections=[("socketcan lane", f"in the guest; its output: {self.log}")]))
        ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)


LANE = pytest.StashKey[Lane]()


class GuestRecorder:
    """In the guest: every test's phase reports, to the file the host reads back."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.results: dict[str, dict] = {}

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        if report.skipped and isinstance(report.longrepr, tuple):
            text = report.longrepr[2]
        else:
            text = None if report.passed else str(report.longrepr)
        self.results.setdefault(report.nodeid, {})[report.when] = {
            "outcome": report.outcome, "longrepr": text, "duration": report.duration}

    def pytest_sessionfinish(self, session: pytest.Session) -> None:
        self.path.write_text(json.dumps(self.results))
