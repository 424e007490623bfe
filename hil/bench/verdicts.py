"""Verdicts: a measured value against a stated limit, and a run's validity from many of them.

:class:`Check` is one comparison (measured, limit, PASS/FAIL and a sentence saying which);
:class:`Verdict` is the conjunction, with the one-line reason of the first failures. The same
records serve `hil run` (is this run valid?) and `hil test` (does the ECU meet requirement X?).
"""

from __future__ import annotations

import math
import operator
from dataclasses import asdict, dataclass, field
from typing import Any

from hil.bench.foreign import LABELS, RATED, describe, present
from hil.config_types import VerdictConfig
from hil.contract.enums import EcuFault, label

OPS = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt, "==": operator.eq}


@dataclass(frozen=True)
class Check:
    """``measured op limit``; a missing measurement (None/NaN) fails."""

    name: str
    measured: float | None
    limit: float
    op: str = "<="
    unit: str = ""
    note: str = ""

    @property
    def passed(self) -> bool:
        m = self.measured
        if m is None or (isinstance(m, float) and math.isnan(m)):
            return False
        return bool(OPS[self.op](m, self.limit))

    @property
    def verdict(self) -> str:
        return "PASS" if self.passed else "FAIL"

    def describe(self) -> str:
        """``name: measured 7 frames, limit <= 0 frames``."""
        unit = f" {self.unit}" if self.unit else ""
        m = "not measured" if self.measured is None else f"{_fmt(self.measured)}{unit}"
        return f"{self.name}: measured {m}, limit {self.op} {_fmt(self.limit)}{unit}"

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "verdict": self.verdict}


def _fmt(v: float) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


@dataclass
class Verdict:
    checks: list[Check] = field(default_factory=list)
    #: checks left out, and why (e.g. those the injected faults perturb by design)
    not_judged: list[str] = field(default_factory=list)
    #: what the bus carried that no bench node sent (:func:`hil.bench.foreign.describe`), if any:
    #: the first words of a failed verdict's reason, a note after a passed one's
    foreign: str | None = None

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failures(self) -> list[Check]:
        return [c for c in self.checks if not c.passed]

    def reason(self) -> str:
        """One line: ``valid`` or the failed checks, measured vs limit; with foreign traffic on
        the bus, a failed verdict says so first and a passed one ends with it, as a note."""
        if self.passed:
            note = "" if self.foreign is None else f"; note: {self.foreign}, tolerated"
            return "valid: every limit met" + note
        failed = "invalid: " + "; ".join(c.describe() for c in self.failures)
        return failed if self.foreign is None else f"{self.foreign}; {failed}"

    def as_dict(self) -> dict[str, Any]:
        return {"verdict": "PASS" if self.passed else "FAIL", "reason": self.reason(),
                "checks": [c.as_dict() for c in self.checks], "not_judged": self.not_judged,
                "foreign": self.foreign}


#: Checks a fault on the bus perturbs by design: with faults injected they say nothing of the run.
PERTURBED = ("frames lost", "E2E errors", "expired answer waits", "deviation from the simulation")


def judge_run(metrics: dict[str, Any], limits: VerdictConfig,
              watchdog_ticks: int | None = None) -> Verdict:
    """The validity of a bench run (``hil run``'s metrics) against the ``verdict`` limits.

    A run that did not complete fails on that alone. Without injected faults a SAFE entry is
    unexpected, except the ECU's answer to the bench's own silence: with ``watchdog_ticks`` (real
    time: the ECU's plant watchdog, ``bench.safe_after_cycles`` ticks, ECU-S05 c) the longest
    period of PLANT_STATE is checked against it, and when the bench was silent longer (the
    machine stalled: every process stops), the ECU's plant_timeout SAFE entries are its right
    reaction, not counted — the run fails on the silence, which names the cause.

    With faults (``metrics["faults"]``, ``metrics["fault_reactions"]``) a SAFE entry
    within a fault's window is expected, each fault that withholds valid commands must put the
    ECU in SAFE within the watchdog's cycles and, once over, let it leave SAFE within as many;
    the checks of :data:`PERTURBED` are not judged."""
    checks = [Check("completed", 1.0 if metrics.get("exit_reason") == "completed" else 0.0, 1.0, "==",
                    note=str(metrics.get("exit_reason")))]
    late = metrics.get("late_fraction")
    checks.append(Check("late ticks", None if late is None else 100.0 * late,
                        limits.late_ticks_max_pct, unit="%"))
    foreign = metrics.get("foreign")
    if present(foreign):
        checks += foreign_checks(foreign, limits)
    foreign_text = describe(foreign)
    windows = [w for w in metrics.get("faults") or [] if w.get("start_s") is not None]
    if windows:
        return Verdict(checks + _fault_checks(metrics, windows, limits),
                       [f"{name} (perturbed by the injected faults)" for name in PERTURBED],
                       foreign_text)
    not_judged = []
    if metrics.get("plant") == "external" and metrics.get("answer_timeouts") is None:
        not_judged.append("expired answer waits (an external plant keeps its report)")
    else:
        waits, ticks = metrics.get("answer_timeouts"), metrics.get("ticks")
        checks.append(Check("expired answer waits",
                            None if waits is None or not ticks else 100.0 * waits / ticks,
                            limits.answer_timeouts_max_pct, unit="% of ticks",
                            note=f"{waits} of {ticks} ticks"))
    checks.append(Check("frames lost", metrics.get("frames_lost"), limits.frames_lost_max))
    checks.append(Check("E2E errors", metrics.get("e2e_errors"), limits.e2e_errors_max))
    errors = metrics.get("error_frames") or {}
    checks.append(Check("error frames", sum(errors.values()), limits.error_frames_max,
                        note=", ".join(f"{k} {v}" for k, v in sorted(errors.items()))))
    dev = metrics.get("rms_body_diff_pct")
    if dev is not None:
        checks.append(Check("deviation from the simulation", abs(dev), limits.sim_deviation_max_pct,
                            unit="%"))
    silence = _silence(metrics, watchdog_ticks)
    entries, note = metrics.get("ecu_safe_entries"), ""
    if silence is not None:
        checks.append(silence)
        if not silence.passed and entries is not None:
            timeouts = sum(e["fault"] == label(EcuFault.PLANT_TIMEOUT)
                           for e in (metrics.get("ecu_state") or {}).get("safe_entries", []))
            entries = entries - timeouts
            note = f"{timeouts} plant_timeout entries after the silence not counted"
    checks.append(Check("unexpected SAFE entries", entries, limits.safe_entries_max, note=note))
    return Verdict(checks, not_judged, foreign_text)


#: The names of :func:`foreign_checks` (what a reader of a verdict looks for).
FOREIGN_RATE, FOREIGN_SENDERS = "foreign traffic", "frames from unexpected senders"


def foreign_checks(foreign: dict[str, Any], limits: VerdictConfig) -> list[Check]:
    """The policy on foreign traffic (``foreign``: :meth:`hil.bench.foreign.ForeignTraffic.summary`):
    its peak rate of refused datagrams and frames of ids not in the DBC against
    ``foreign_rate_max_per_s``, its frames of DBC ids from an unexpected sender against
    ``foreign_senders_max``."""
    seen = [k for k in RATED if foreign.get(k, {}).get("count")]
    rated = ", ".join(f"{foreign[k]['count']} {LABELS[k]}" for k in seen)
    # One kind: its own peak (on its frames' times); more: their joint one (refused datagrams
    # counted at the time the runner took them, within its 5 ms batches).
    peak = foreign[seen[0]]["peak_per_s"] if len(seen) == 1 else foreign["rated"]["peak_per_s"]
    return [Check(FOREIGN_RATE, peak, limits.foreign_rate_max_per_s,
                  unit="/s", note=f"peak rate of {rated or 'none'}"),
            Check(FOREIGN_SENDERS, foreign["unexpected_senders"]["count"], limits.foreign_senders_max,
                  unit="frames", note=LABELS["unexpected_senders"])]


def _silence(metrics: dict[str, Any], watchdog_ticks: int | None) -> Check | None:
    """The bench's longest silence (PLANT_STATE's longest period, in ticks) against the ECU's
    plant watchdog; None without a watchdog or a PLANT_STATE cycle measured."""
    ps = (metrics.get("cycle_times") or {}).get("PLANT_STATE") or {}
    longest, cycle = (ps.get("period_ms") or {}).get("max"), ps.get("cycle_ms")
    if watchdog_ticks is None or longest is None or not cycle:
        return None
    return silence_check(longest / cycle, watchdog_ticks,
                         note="the longest PLANT_STATE period against the ECU's plant watchdog")


#: The name of :func:`silence_check` (what a reader of a verdict looks for).
SILENCE = "the bench's longest silence"


def silence_check(silent_ticks: float, watchdog_ticks: int, note: str = "") -> Check:
    """The bench silent for ``silent_ticks`` against the ECU's plant watchdog (ECU-S05 c): one
    check for `hil run` and `hil test` alike."""
    return Check(SILENCE, silent_ticks, watchdog_ticks, unit="ticks", note=note)


def _fault_checks(metrics: dict[str, Any], windows: list[dict], limits: VerdictConfig) -> list[Check]:
    from hil.bench.observers import unexplained_safe

    ecu = metrics.get("ecu_state")
    checks = [Check("unexpected SAFE entries",
                    None if ecu is None else unexplained_safe(ecu["safe_entries"], windows),
                    limits.safe_entries_max, note="SAFE entries outside every fault's window")]
    for r in metrics.get("fault_reactions") or []:
        if not r["expects_safe"] or r["start_s"] is None:
            continue
        checks.append(Check(f"SAFE after {r['fault']}", r["safe_after_ms"], r["limit_ms"], unit="ms"))
        if r["ended"]:
            checks.append(Check(f"left SAFE after {r['fault']}", r["left_safe_after_ms"],
                                r["limit_ms"], unit="ms"))
    return checks
