"""Start and end bench processes from tests: every process is ended by the test, by its pid."""

from __future__ import annotations

import json
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import can

from hil.runtime.process import terminate

HIL = [sys.executable, "-m", "hil"]


def hil_json(*args: str, timeout: float = 240.0) -> tuple[int, dict | None, str]:
    """Run ``hil ARGS --json``; returns (exit code, parsed stdout or None, stderr)."""
    proc = subprocess.Popen([*HIL, *args, "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        end(proc)
    try:
        doc = json.loads(out) if out.strip() else None
    except ValueError:
        raise AssertionError(f"stdout is not one JSON document:\n{out[:2000]}") from None
    return proc.returncode, doc, err


def end(proc: subprocess.Popen, grace: float = 5.0) -> None:
    """End a process started by a test: SIGTERM by pid, then SIGKILL."""
    terminate(proc, grace)


@contextmanager
def hub():
    """A fresh embedded bus for nodes started by hand; yields its ``--bus`` spec."""
    from hil.transport.connect import embedded_bus
    with embedded_bus() as bus:
        yield bus.spec


@contextmanager
def node(name: str, *args: str, log: Path):
    """One node process (``hil plant|controller|ecu``), its output to ``log``."""
    with open(log, "w") as fh:
        proc = subprocess.Popen([*HIL, name, *args], stdout=fh, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        end(proc)


def frames_so_far(folder: Path, log: str = "bus.asc") -> int:
    """Frames a running ``hil run`` has logged into ``folder`` so far (its live frame record,
    flushed each control period); 0 before the record exists."""
    from hil.bench.busrecorder import read_record, record_path

    record = record_path(folder / log)
    if not record.exists():
        return 0
    return sum(1 for item in read_record(record) if isinstance(item, can.Message))
