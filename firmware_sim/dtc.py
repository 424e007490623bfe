"""The ECU's fault memory: one DTC per fault, its ISO 14229-1 status byte, snapshot and occurrence
counter (docs/diagnostics.md, ECU-D20..D27).

Monitors report once per evaluation (:meth:`DtcMemory.report`); the memory keeps the status
bits by the standard's rules (ISO 14229-1:2020 D.2, the status bit definitions):

- failed: testFailed, testFailedThisOperationCycle, testFailedSinceLastClear and pendingDTC set;
  testNotCompletedThisOperationCycle and testNotCompletedSinceLastClear cleared;
- passed: testFailed cleared, the two testNotCompleted bits cleared;
- confirmation rule: ``confirm_periods`` consecutive failed evaluations set confirmedDTC, which
  stays until a clear (no aging);
- operation cycle (BENCH_CONTROL START to STOP): at its start testFailedThisOperationCycle is
  cleared and testNotCompletedThisOperationCycle set; at its end pendingDTC is cleared where the
  test completed this cycle without failing;
- snapshot record: taken at the first failed evaluation since the last clear;
- occurrence counter: testFailed 0 -> 1 transitions since the last clear (saturating at 255);
- ClearDiagnosticInformation: status 0x50 (the two testNotCompleted bits), no snapshot, counter 0;
- ControlDTCSetting off: reports are ignored, the status frozen.

It is kept across an ECUReset (the fault memory is non-volatile).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

TEST_FAILED = 0x01
TEST_FAILED_THIS_CYCLE = 0x02
PENDING = 0x04
CONFIRMED = 0x08
NOT_COMPLETED_SINCE_CLEAR = 0x10
FAILED_SINCE_CLEAR = 0x20
NOT_COMPLETED_THIS_CYCLE = 0x40
WARNING_INDICATOR = 0x80
#: The status after a clear (and at first power-up).
CLEARED = NOT_COMPLETED_SINCE_CLEAR | NOT_COMPLETED_THIS_CYCLE
STATUS_BITS = {TEST_FAILED: "testFailed", TEST_FAILED_THIS_CYCLE: "testFailedThisOperationCycle",
               PENDING: "pendingDTC", CONFIRMED: "confirmedDTC",
               NOT_COMPLETED_SINCE_CLEAR: "testNotCompletedSinceLastClear",
               FAILED_SINCE_CLEAR: "testFailedSinceLastClear",
               NOT_COMPLETED_THIS_CYCLE: "testNotCompletedThisOperationCycle",
               WARNING_INDICATOR: "warningIndicatorRequested"}


def status_names(status: int) -> list[str]:
    """The names of the bits set in ``status``."""
    return [name for bit, name in STATUS_BITS.items() if status & bit]


@dataclass
class DtcRecord:
    code: int
    name: str
    status: int = CLEARED
    snapshot: dict[int, Any] | None = None     # DID -> value, at the first failure since clear
    occurrences: int = 0
    failed_run: int = 0                        # consecutive failed evaluations


@dataclass
class DtcMemory:
    """The DTCs by fault name. ``confirm_periods``: the confirmation rule; ``never_confirm``:
    the seeded defect that never sets confirmedDTC; ``keep_on_clear``: the seeded defect whose
    clear clears nothing."""

    codes: dict[str, int]
    confirm_periods: int
    never_confirm: bool = False
    keep_on_clear: bool = False
    enabled: bool = True                       # ControlDTCSetting
    records: dict[str, DtcRecord] = field(init=False)

    def __post_init__(self) -> None:
        self.records = {name: DtcRecord(code, name) for name, code in self.codes.items()}

    def by_code(self, code: int) -> DtcRecord | None:
        return next((r for r in self.records.values() if r.code == code), None)

    def report(self, name: str, failed: bool, snapshot: Callable[[], dict[int, Any]]) -> None:
        """One evaluation of the monitor of ``name``; ``snapshot()`` gives the snapshot record's
        values when one is taken."""
        if not self.enabled:
            return
        r = self.records[name]
        if failed:
            if not r.status & TEST_FAILED:
                r.occurrences = min(r.occurrences + 1, 255)
            if r.snapshot is None:
                r.snapshot = snapshot()
            r.failed_run += 1
            r.status |= TEST_FAILED | TEST_FAILED_THIS_CYCLE | FAILED_SINCE_CLEAR | PENDING
            if r.failed_run >= self.confirm_periods and not self.never_confirm:
                r.status |= CONFIRMED
        else:
            r.failed_run = 0
            r.status &= ~TEST_FAILED
        r.status &= ~(NOT_COMPLETED_THIS_CYCLE | NOT_COMPLETED_SINCE_CLEAR)

    def start_cycle(self) -> None:
        """An operation cycle begins (BENCH_CONTROL START)."""
        for r in self.records.values():
            r.status = (r.status & ~TEST_FAILED_THIS_CYCLE) | NOT_COMPLETED_THIS_CYCLE

    def end_cycle(self) -> None:
        """The operation cycle ends (BENCH_CONTROL STOP)."""
        for r in self.records.values():
            if not r.status & (TEST_FAILED_THIS_CYCLE | NOT_COMPLETED_THIS_CYCLE):
                r.status &= ~PENDING

    def clear(self, code: int | None = None) -> None:
        """ClearDiagnosticInformation of one DTC, or of all (``None``)."""
        if self.keep_on_clear:
            return
        for r in self.records.values():
            if code is None or r.code == code:
                r.status, r.snapshot, r.occurrences, r.failed_run = CLEARED, None, 0, 0

    def matching(self, mask: int, availability: int) -> list[DtcRecord]:
        """The DTCs whose status ANDed with ``mask`` (and the availability mask) is not 0."""
        return [r for r in self.records.values() if r.status & mask & availability]
