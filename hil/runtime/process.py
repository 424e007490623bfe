"""Child processes of the bench: ended by their pid, politely first."""

from __future__ import annotations

import os
import signal
import subprocess


def terminate(proc: subprocess.Popen, grace: float = 5.0) -> None:
    """SIGTERM ``proc`` by its pid, wait up to ``grace`` seconds, then SIGKILL it."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
