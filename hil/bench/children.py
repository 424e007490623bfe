"""The node processes of a bench run and their supervision: started, watched, ended by pid."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from hil.runtime.process import terminate


@dataclass
class Child:
    """One node process, its output file and the report it writes when it ends."""

    name: str
    proc: subprocess.Popen
    log: Path
    report: Path
    killed_by_fault: bool = False    # a node_kill fault ended it: not a death of the run
    kill_expected: bool = False      # a node_kill fault targets it (the node kills itself)

    def tail(self, lines: int = 5) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def read_report(self) -> dict | None:
        try:
            return json.loads(self.report.read_text())
        except (OSError, ValueError):
            return None


class Children:
    """Starts ``hil plant|controller|ecu`` processes, tells which one died, ends them all."""

    def __init__(self, folder: Path, node_args: list[str]) -> None:
        self.folder = folder
        self.node_args = node_args
        self.all: list[Child] = []

    def spawn(self, name: str, spec: str, config: Path, clock: str, extra: list[str]) -> Child:
        log, report = self.folder / f"{name}.log", self.folder / f"{name}.json"
        cmd = [sys.executable, "-m", "hil", name, "--bus", spec, "--config", str(config),
               "--clock", clock, "--report", str(report), "--parent", str(os.getpid()),
               *self.node_args, *extra]
        with open(log, "w") as fh:
            # A session of its own: Ctrl-C reaches the runner only, which stops the nodes in
            # order; should the runner die, each node notices (--parent) and ends.
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True)
        child = Child(name, proc, log, report)
        self.all.append(child)
        return child

    def pids(self) -> dict[str, int]:
        return {c.name: c.proc.pid for c in self.all}

    def dead(self, finished: bool) -> Child | None:
        """A node that has ended, unless it ended cleanly after the run ``finished``."""
        for c in self.all:
            code = c.proc.poll()
            if code == -signal.SIGKILL and c.kill_expected:
                c.killed_by_fault = True
            if code is not None and not (code == 0 and finished) and not c.killed_by_fault:
                return c
        return None

    def stop(self, grace: float = 3.0) -> None:
        """SIGTERM to every node at once, one grace period for all, then SIGKILL."""
        for c in self.all:
            if c.proc.poll() is None:
                os.kill(c.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace
        for c in self.all:
            terminate(c.proc, max(0.0, deadline - time.monotonic()))

    def reports(self) -> dict[str, dict | None]:
        return {c.name: c.read_report() for c in self.all}
