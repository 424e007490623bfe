"""Checks every test of the acceptance suite makes on its run before its own."""

from __future__ import annotations


def answering(result, hil) -> None:
    """FAIL ECU-T01 at once, naming it, when the ECU stopped answering: no ECU_STATUS at all for
    the last N + 1 PLANT_STATE ticks of the run (N = bench.safe_after_cycles; an ECU late by design
    misses a tick or two at the end, ECU-T02). Its other requirements are then not judged: each
    test of a run says so first, and the table names the one cause."""
    tick = result.cfg.bench.tick
    ticks = round(result.duration / tick)       # the run's PLANT_STATE ticks, 0 .. ticks - 1
    # every ECU_STATUS on the bus, its E2E failed or not: an ECU whose answers the bench refuses
    # (ECU-E01) is answering, and judged by what it answers
    _, answered = result.signal("ECU_STATUS.TICK", valid_only=False)
    last = max((int(k) for k in answered if k < ticks), default=None)
    silent = ticks - 1 - (-1 if last is None else last)
    if silent > result.cfg.bench.safe_after_cycles:
        _, asked = result.signal("PLANT_STATE.TICK")
        since = "no answer at all" if last is None else f"no answer after tick {last}"
        cut = (f"; the run ended after {asked.size} of its {ticks} ticks (lockstep: its expired "
               "answer waits)") if asked.size < ticks else ""
        hil.check("ECU-T01", silent, 0, unit="ticks unanswered at the run's end",
                  note=f"the ECU stopped answering: {since}{cut}")
