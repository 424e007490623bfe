"""The real-time policy of every bench process, in one place: SCHED_FIFO priorities and CPUs.

With ``--rt`` a node runs SCHED_FIFO at ``base + PRIORITY_OFFSET[node]`` (``base`` is
``--rt-priority``, :data:`BASE_PRIORITY` by default: above every normal task, far below the
kernel's threads). The ECU is highest, then the plant, then the controller: the ECU answers each
PLANT_STATE first, the plant takes the answer before the controller computes the command it needs
only a tick later. A refusal (no root or CAP_SYS_NICE, a container) is a warning and the process
goes on SCHED_OTHER; what was granted is returned for the report. The same rule serves
``hil run``'s nodes, ``hil test``'s bench thread and emulated ECU (each on a CPU of its own:
:func:`rt_cpus`), the machine watch beside them, and ``hil bench latency``'s floor.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator

#: The base SCHED_FIFO priority of ``--rt`` (``--rt-priority``'s default).
BASE_PRIORITY = 10
#: Each node's priority above the base.
PRIORITY_OFFSET = {"ecu": 2, "plant": 1, "controller": 0}

Warn = Callable[[str], None]


def _quiet(text: str) -> None:
    """No warning wanted."""


def priority(node: str, base: int = BASE_PRIORITY) -> int:
    """The SCHED_FIFO priority of ``node`` with ``--rt`` at ``base``."""
    return base + PRIORITY_OFFSET[node]


def parse_cpus(text: str) -> set[int]:
    """The CPUs of ``--cpu`` (``"1"``, ``"0,1"``); ``ValueError`` for anything else."""
    try:
        cpus = {int(c) for c in text.split(",") if c.strip()}
    except ValueError:
        raise ValueError(f"--cpu {text!r}: expected CPU numbers, e.g. 1 or 0,1") from None
    if not cpus:
        raise ValueError(f"--cpu {text!r}: no CPU given")
    return cpus


def rt_cpus() -> tuple[int, int] | None:
    """With ``--rt`` on a machine of two CPUs or more: the ECU's CPU and the bench's (the first
    and the last this process may use), so that neither preempts the other; None on one CPU."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return (cpus[0], cpus[-1]) if len(cpus) >= 2 else None


def apply(node: str, rt: bool, cpus: set[int] | None = None, base: int = BASE_PRIORITY,
          warn: Warn = _quiet) -> dict:
    """This process as ``node`` with ``rt`` (SCHED_FIFO at :func:`priority`) on ``cpus`` (None:
    any); returns what was granted: ``policy``, ``priority``, ``cpus``, ``refused`` (the reason,
    if SCHED_FIFO was refused). A refusal is ``warn``-ed and the process goes on as it was."""
    doc: dict = {"requested": rt, "policy": "SCHED_OTHER", "priority": 0}
    if cpus is not None:
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, AttributeError) as exc:
            warn(f"CPU affinity {sorted(cpus)} refused ({exc}); running on any CPU")
    if hasattr(os, "sched_getaffinity"):
        doc["cpus"] = sorted(os.sched_getaffinity(0))
    if rt:
        prio = priority(node, base)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            doc.update(policy="SCHED_FIFO", priority=prio)
        except (OSError, AttributeError) as exc:
            warn(f"--rt: SCHED_FIFO priority {prio} refused ({exc}); "
                 "running SCHED_OTHER (needs root or CAP_SYS_NICE, and RT runtime)")
            doc["refused"] = str(exc)
    return doc


def drop(doc: dict) -> None:
    """Back to SCHED_OTHER after :func:`apply` (the end-of-run work is no business of a FIFO
    task)."""
    if doc.get("policy") == "SCHED_FIFO":
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@contextlib.contextmanager
def fifo(node: str, requested: bool, warn: Warn = _quiet) -> Iterator[None]:
    """With ``requested``, the calling thread runs as ``node`` SCHED_FIFO on the bench's CPU of
    :func:`rt_cpus` for the block (``hil test --rt``'s bench thread, as the plant: measured at
    load 5.5 on 2 CPUs, the plant's worst lateness over 6 runs was 0.3-3 ms sharing both CPUs
    with the ECU, 0.1-1 ms apart from it), then SCHED_OTHER on every CPU again."""
    cpus = rt_cpus() if requested else None
    every = os.sched_getaffinity(0) if cpus else None
    doc = apply(node, requested, {cpus[1]} if cpus else None, warn=warn) if requested else {}
    try:
        yield
    finally:
        drop(doc)
        if every:
            os.sched_setaffinity(0, every)
