"""The ECU's contract statements of docs/ecu_interface.md that are logic, not timing: one lockstep
run (a module fixture) whose fault timeline has a window per statement, each window judged on
the answers to its ticks (ECU_STATUS by TICK), so every window is exact.

Lockstep only: the windows are counted in ticks, and in real time the bench's own timing is
judged by the other tests (a run with a silent plant, window ``plant_silent``, is not judged
there at all: ECU-S05 c).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from hil.contract.enums import EcuFault, EcuState, Mode
from hil.testing.suite.gates import answering

GAP_LOW, GAP_HIGH = 150e-6, 200e-6
VX_LIMIT = 4.0              # PLANT_STATE.VX's DBC range is [-4, 4] m/s (ECU-F06, ECU-E07)
RUN = 0.36

# The windows [start, end) of the timeline, in seconds of bench time.
READY_SILENT = (0.0, 0.02)          # no GAP_CMD from the start: READY -> SAFE (ECU-S05 a)
READY_VX = (0.0, 0.002)             # VX at its limit in READY (ECU-S04, ECU-F01)
VX_AT = (0.03, 0.035)               # VX exactly at +4 m/s in ACTIVE (ECU-F06)
VX_BEYOND = (0.04, 0.045)           # VX 4.1 m/s: clamped to 4, used (ECU-E07, ECU-F06)
STALE = (0.06, 0.075)               # stale TICK: SAFE command_timeout (ECU-C03)
VX_IN_SAFE = (0.068, 0.07)          # VX at its limit while SAFE: the reason stays (ECU-F01)
ZERO_REF = (0.075, 0.08)            # GAP_REF 0 while SAFE: command_invalid replaces it (ECU-S05 b)
HOLD_FROM, HOLD_REF_CHANGE = 0.10, 0.11   # hold entered at GAP_LOW, GAP_REF then GAP_HIGH
HOLD_SAFE = (0.12, 0.13)            # GAP_CMD stopped in the hold: SAFE; hold again after it
OPEN = (0.15, 0.17)                 # MODE open (ECU-M01) ...
OPEN_BAD_REF = (0.16, 0.165)        # ... with GAP_REF 0, neither used nor checked
DROP2 = 0.19                        # 2 GAP_CMD frames dropped: 2 lost (ECU-E06)
OFFSET5 = 0.21                      # counter +5 from here on: one jump, 5 lost (ECU-E06)
DROP3 = 0.23                        # 3 dropped at 1 ms: more than 3 cycles, a timeout, 0 lost (E08)
CRC2 = 0.25                         # 2 bad CRCs: 2 E2E errors, 2 lost (ECU-E03, E09)
DLC1 = 0.26                         # 1 wrong length: 1 E2E error, 1 lost (ECU-E04, E09)
RESERVED2 = 0.265                   # 2 with counter 15, reserved: 2 E2E errors, 2 lost (ECU-E01)
EDGES = ((0.27, 0.275), (0.275, 0.28))   # GAP_REF at gap_min, then gap_max: valid (ECU-C02)
BAD_MODE = (0.29, 0.292)            # MODE 7, outside its value table: invalid (ECU-C04, E07)
PLANT_SILENT = (0.31, 0.33)         # no PLANT_STATE: in lockstep no plant watchdog (ECU-S05 c)
LOST_EXPECTED = 2 + 5 + 0 + 2 + 1 + 2
E2E_ERRORS_EXPECTED = 2 + 1 + 2


@dataclass(frozen=True)
class Pieces:
    """A piecewise-constant profile: ``values[i]`` from ``times[i]`` on (``values[0]`` before)."""

    times: tuple[float, ...]
    values: tuple[float, ...]

    def __call__(self, t: float) -> float:
        return self.values[int(np.searchsorted(self.times, t, side="right"))]


class Answers:
    """The ECU's answers by the TICK they answer (the first one of each)."""

    def __init__(self, result) -> None:
        self.tick = result.cfg.bench.tick
        _, ticks = result.signal("ECU_STATUS.TICK")
        self.rows: dict[int, dict[str, float]] = {}
        cols = {s: result.signal(f"ECU_STATUS.{s}")[1] for s in ("STATE", "FAULT", "GAP")}
        for i, k in enumerate(ticks.astype(int)):
            self.rows.setdefault(int(k), {s: float(cols[s][i]) for s in cols})

    def ticks(self, start: float, end: float) -> list[int]:
        """The answered ticks of [start, end) s."""
        lo, hi = round(start / self.tick), round(end / self.tick)
        return [k for k in range(lo, hi) if k in self.rows]

    def at(self, k: int) -> dict[str, float] | None:
        return self.rows.get(k)

    def count(self, start: float, end: float, **want: int) -> int:
        """Answers of [start, end) whose signals equal ``want`` (STATE=..., FAULT=...)."""
        return sum(1 for k in self.ticks(start, end)
                   if all(int(self.rows[k][s]) == v for s, v in want.items()))

    def first(self, start: float, end: float, **want: int) -> int | None:
        """The first tick of [start, end) whose answer has ``want``."""
        return next((k for k in self.ticks(start, end)
                     if all(int(self.rows[k][s]) == v for s, v in want.items())), None)


@pytest.fixture(scope="module")
def contract(bench_factory):
    bench = bench_factory()
    if bench.clock == "realtime":
        pytest.skip("the contract windows are judged in lockstep, where each is exact in ticks")
    bench.stimulate(
        gap_ref=Pieces((HOLD_REF_CHANGE, HOLD_SAFE[1] + 0.01), (GAP_LOW, GAP_HIGH, GAP_LOW)),
        mode=Pieces((HOLD_FROM, OPEN[0], OPEN[1]),
                    (Mode.ACTIVE, Mode.HOLD, Mode.OPEN, Mode.ACTIVE)))

    def window(kind, span, message, **kw):
        bench.inject(kind, span[0], message, duration=round(span[1] - span[0], 9), **kw)

    window("stop", READY_SILENT, "GAP_CMD")
    window("signal_override", READY_VX, "PLANT_STATE", signal="VX", value=VX_LIMIT)
    window("signal_override", VX_AT, "PLANT_STATE", signal="VX", value=VX_LIMIT)
    window("signal_override", VX_BEYOND, "PLANT_STATE", signal="VX", value=VX_LIMIT + 0.1)
    window("signal_override", STALE, "GAP_CMD", signal="TICK", value=0.0)
    window("signal_override", VX_IN_SAFE, "PLANT_STATE", signal="VX", value=-VX_LIMIT)
    window("signal_override", ZERO_REF, "GAP_CMD", signal="GAP_REF", value=0.0)
    window("stop", HOLD_SAFE, "GAP_CMD")
    window("signal_override", OPEN_BAD_REF, "GAP_CMD", signal="GAP_REF", value=0.0)
    bench.inject("drop", DROP2, "GAP_CMD", count=2)
    bench.inject("counter", OFFSET5, "GAP_CMD", mode="offset", value=5)
    bench.inject("drop", DROP3, "GAP_CMD", count=3)
    bench.inject("crc", CRC2, "GAP_CMD", count=2)
    bench.inject("dlc", DLC1, "GAP_CMD", count=1, length=8)
    bench.inject("counter", RESERVED2, "GAP_CMD", count=2, mode="value", value=15)
    window("signal_override", EDGES[0], "GAP_CMD", signal="GAP_REF", value=bench.cfg.damper.gap_min)
    window("signal_override", EDGES[1], "GAP_CMD", signal="GAP_REF", value=bench.cfg.damper.gap_max)
    window("signal_override", BAD_MODE, "GAP_CMD", signal="MODE", value=7.0)
    window("stop", PLANT_SILENT, "PLANT_STATE")
    r = bench.run(RUN)
    return r, Answers(r)


@pytest.fixture
def run(contract, hil):
    """The contract run, its ECU still answering (else ECU-T01 fails here, naming it)."""
    answering(contract[0], hil)
    return contract


def _ticks(result, seconds: float) -> int:
    return round(seconds / result.cfg.bench.tick)


def test_ready(run, hil):
    """READY before the first valid GAP_CMD: answered, valve open, FAULT per ECU-F01; SAFE from
    READY by the command watchdog, counted from the first PLANT_STATE."""
    r, a = run
    if not r.stopped:
        pytest.skip("on a bus the ECU runs on between the runs of a session: READY only in its "
                    "first (these checks run in process)")
    n = r.cfg.bench.safe_after_cycles
    hil.check("ECU-S04", a.count(0.0, n * a.tick, STATE=EcuState.READY), n, ">=",
              unit="READY answers of ticks 0..N-1")
    gaps = [a.at(k)["GAP"] for k in a.ticks(READY_VX[1] + 2 * a.tick, n * a.tick)]
    hil.check("ECU-S04", min(gaps, default=0.0) / r.cfg.damper.gap_max, 0.98, ">=",
              note="GAP / gap_max in READY (after VX's window): the open valve")
    hil.check("ECU-F01", a.count(*READY_VX, FAULT=EcuFault.OUT_OF_RANGE), _ticks(r, READY_VX[1]),
              ">=", unit="READY answers with FAULT out_of_range", note="VX at its limit in READY")
    hil.check("ECU-S04", a.count(READY_VX[1], n * a.tick, FAULT=EcuFault.NONE),
              n - _ticks(r, READY_VX[1]), ">=", unit="READY answers with FAULT none after it")
    safe = a.first(0.0, READY_SILENT[1], STATE=EcuState.SAFE)
    hil.check("ECU-S05", safe, n, "==", unit="first SAFE tick",
              note="(a) from READY: the (N+1)-th PLANT_STATE without a valid GAP_CMD is TICK N")
    hil.check("ECU-F02", a.count(n * a.tick, READY_SILENT[1], FAULT=EcuFault.COMMAND_TIMEOUT),
              _ticks(r, READY_SILENT[1]) - n, ">=", unit="SAFE answers with command_timeout")
    back = a.first(READY_SILENT[1], VX_AT[0], STATE=EcuState.ACTIVE)
    hil.check("ECU-S07", None if back is None else back - _ticks(r, READY_SILENT[1]), 1, "==",
              unit="ticks", note="SAFE -> ACTIVE at the first valid GAP_CMD (answered next tick)")


def test_vx_limit(run, hil):
    r, a = run
    n_at, n_beyond = (_ticks(r, w[1] - w[0]) for w in (VX_AT, VX_BEYOND))
    hil.check("ECU-F06", a.count(*VX_AT, FAULT=EcuFault.OUT_OF_RANGE, STATE=EcuState.ACTIVE), n_at,
              ">=", unit="ACTIVE answers with out_of_range", note="VX exactly at +4 m/s")
    hil.check("ECU-E07", a.count(*VX_BEYOND, FAULT=EcuFault.OUT_OF_RANGE, STATE=EcuState.ACTIVE),
              n_beyond, ">=", unit="ACTIVE answers with out_of_range",
              note="VX 4.1 m/s: replaced by 4 m/s and used")
    after = a.at(_ticks(r, VX_BEYOND[1]))
    hil.check("ECU-F06", 0.0 if after is None else float(after["FAULT"] == EcuFault.OUT_OF_RANGE),
              0.0, "==", note="cleared by the next PLANT_STATE inside the range")


def test_safe_reasons(run, hil):
    r, a = run
    n = r.cfg.bench.safe_after_cycles
    hil.check("ECU-F01", a.count(*VX_IN_SAFE, FAULT=EcuFault.COMMAND_TIMEOUT),
              _ticks(r, VX_IN_SAFE[1] - VX_IN_SAFE[0]), ">=", unit="SAFE answers keeping their reason",
              note="VX at its limit while SAFE: FAULT stays the SAFE reason")
    bad = a.count(ZERO_REF[0] + 2 * a.tick, ZERO_REF[1], STATE=EcuState.SAFE,
                  FAULT=EcuFault.COMMAND_INVALID)
    hil.check("ECU-S05", bad, _ticks(r, ZERO_REF[1] - ZERO_REF[0]) - 2, ">=",
              unit="SAFE answers with command_invalid",
              note="(b) from SAFE: an invalid GAP_CMD makes command_invalid the reason")
    hil.check("ECU-C04", a.first(ZERO_REF[0], ZERO_REF[1], FAULT=EcuFault.COMMAND_INVALID),
              _ticks(r, ZERO_REF[0]) + 1, "<=", unit="tick", note="GAP_REF 0: invalid, at once")
    back = a.first(ZERO_REF[1], HOLD_FROM, STATE=EcuState.ACTIVE, FAULT=EcuFault.NONE)
    hil.check("ECU-F03", None if back is None else back - _ticks(r, ZERO_REF[1]), 1, "==",
              unit="ticks", note="command_invalid cleared by the next valid GAP_CMD")
    hil.check("ECU-C04", a.first(*BAD_MODE, STATE=EcuState.SAFE, FAULT=EcuFault.COMMAND_INVALID),
              _ticks(r, BAD_MODE[0]) + 1, "<=", unit="tick",
              note="MODE 7 (no label): passed on raw, rejected at once")
    hil.check("ECU-C02", a.count(EDGES[0][0], EDGES[1][1] + n * a.tick, STATE=EcuState.SAFE), 0,
              unit="SAFE answers", note="GAP_REF at gap_min, then gap_max: valid")


def test_hold_and_open(run, hil):
    r, a = run
    band = 0.02 * (GAP_HIGH - GAP_LOW)
    held = [a.at(k)["GAP"] for k in a.ticks(HOLD_REF_CHANGE + 5e-3, HOLD_SAFE[0])]
    hil.check("ECU-M03", max((abs(g - GAP_LOW) for g in held), default=None), band, unit="m",
              note="hold keeps the GAP_REF that entered it while GAP_REF moves")
    again = [a.at(k)["GAP"] for k in a.ticks(HOLD_SAFE[1] + 8e-3, OPEN[0])]
    hil.check("ECU-M03", max((abs(g - GAP_HIGH) for g in again), default=None), band, unit="m",
              note="after SAFE the first hold command latches its own GAP_REF")
    gap_max = r.cfg.damper.gap_max
    opened = [a.at(k)["GAP"] for k in a.ticks(OPEN[0] + 5e-3, OPEN[1])]
    hil.check("ECU-M01", min(opened, default=0.0) / gap_max, 0.98, ">=", note="GAP / gap_max in open")
    hil.check("ECU-M01", a.count(OPEN[0], OPEN[1] + 2 * a.tick, STATE=EcuState.SAFE), 0,
              unit="SAFE answers", note="GAP_REF 0 in open is not checked")


def _counted(result, signal: str) -> float | None:
    """HEARTBEAT_ECU.``signal`` (a count since power-up) of the run's last heartbeat: in process
    the ECU is fresh, so that is what this run's windows made."""
    _, v = result.signal(f"HEARTBEAT_ECU.{signal}")
    return float(v[-1]) if v.size else None


def test_reception_counters(run, hil):
    r, _ = run
    if not r.stopped:
        pytest.skip("on a bus the ECU's receiver times out on its own clock while the lockstep "
                    "bench pauses between ticks (ECU-E08), and its heartbeat comes when its clock "
                    "says: the counts are judged in process, on the bench's time")
    hil.check("ECU-E06", _counted(r, "LOST_FRAMES"), LOST_EXPECTED, "==",
              unit="LOST_FRAMES", note="2 dropped + a jump of 5 + 3 dropped (a timeout: none) "
                                       "+ 2 bad CRC + 1 wrong length + 2 with counter 15")
    hil.check("ECU-E08", _counted(r, "LOST_FRAMES"), LOST_EXPECTED, "==", unit="LOST_FRAMES",
              note="3 missing 1 ms frames are a timeout (more than 3 cycles): resynchronized, "
                   "none counted lost")
    hil.check("ECU-E09", _counted(r, "E2E_ERRORS"), E2E_ERRORS_EXPECTED, "==",
              unit="E2E_ERRORS", note="2 bad CRC + 1 wrong length + 2 with counter 15")
    hil.check("ECU-E01", _counted(r, "E2E_ERRORS"), E2E_ERRORS_EXPECTED, "==",
              unit="E2E_ERRORS", note="counter 15, reserved by profile 11: its check fails")
    hil.check("ECU-E04", _counted(r, "E2E_ERRORS"), E2E_ERRORS_EXPECTED, "==",
              unit="E2E_ERRORS", note="the wrong length counted, the frame dropped")
    _, state = r.signal("ECU_STATUS.STATE")
    t = r.signal("ECU_STATUS.TICK")[1] * r.cfg.bench.tick
    hil.check("ECU-E04", int(np.count_nonzero((t >= DROP2) & (t < EDGES[0][0])
                                              & (state == EcuState.SAFE))), 0,
              unit="SAFE answers", note="frames lost, repeated or malformed one at a time: no SAFE")


def test_plant_silent_in_lockstep(run, hil):
    r, a = run
    hil.check("ECU-S05", a.count(PLANT_SILENT[0], RUN, FAULT=EcuFault.PLANT_TIMEOUT), 0,
              unit="answers with plant_timeout",
              note="(c) is off in lockstep (BENCH_CONTROL start CLOCK lockstep)")
    hil.check("ECU-F04", a.count(0.0, RUN, FAULT=EcuFault.PLANT_TIMEOUT), 0,
              unit="answers with plant_timeout", note="set by the wall-time watchdog only: never "
                                                      "in lockstep, whatever the faults")
    hil.check("ECU-T01", r.observations.latency["extra"], 0, unit="extra answers",
              note="the plant silent 20 ms: no answer without a PLANT_STATE")
