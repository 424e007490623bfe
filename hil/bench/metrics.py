"""The metrics of a bench run: one typed record, written as ``metrics.json`` and by ``--json``.

Every figure is named here with its unit; :meth:`BenchMetrics.to_dict` gives the JSON document
(its keys are the ones ``hil run --json`` has always printed, plus the verdict and the ECU's
state history). The exit code of ``hil run`` comes from :attr:`BenchMetrics.verdict` alone, set by
:meth:`BenchMetrics.judge` through :func:`hil.bench.verdicts.judge_run`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from hil.config_types import VerdictConfig
from hil.contract.enums import EcuFault, label

PASS, FAIL = "PASS", "FAIL"
COMPLETED = "completed"


@dataclass
class BenchMetrics:
    """What a bench run measured. Times in seconds unless the name says ``_us`` / ``_ms``."""

    case: str                      #: case of the configuration that was run
    clock: str                     #: realtime | lockstep
    bus: str                       #: the --bus spec (or the embedded bus's)
    ecu: str                       #: emulated | external
    plant: str                     #: process | external
    controller: str                #: process | external
    duration_s: float              #: simulated time asked for
    wall_s: float                  #: wall time from the first node's start to the last one's end
    exit_reason: str               #: "completed", or why the run ended early
    ticks_expected: int            #: plant ticks the duration asks for
    simulated_s: float             #: plant ticks that ran x the tick: the time actually simulated
    rms_body_m: float | None       #: RMS of the body displacement over the recorded ticks [m]
    rms_wheel_m: float | None      #: RMS of the wheel displacement [m]
    valve_active_s: float          #: time with GAP_CMD.MODE active
    ticks: int | None              #: ticks the plant ran (its report; else the runner's count)
    ticks_recorded: int            #: ticks with a PLANT_STATE frame in the recording
    late_ticks: int | None         #: plant ticks late by more than the lateness threshold
    late_fraction: float | None    #: late_ticks / ticks
    tick_stalls: dict[str, Any]    #: stalls of the plant's tick loop and the lateness they caused
    tick_lateness_us: dict | None  #: percentiles of the plant tick lateness [µs]
    tick_processing_us: dict | None  #: percentiles of the plant tick's own work [µs]
    stale_status: int | None       #: plant ticks that used an ECU answer to an older tick
    answer_timeouts: int | None    #: plant ticks that ran without their answer (bounded wait over)
    frames_lost: int               #: counter gaps seen by the runner and every node
    e2e_errors: int                #: CRC failures, repeated counters, malformed frames: all nodes
    frames_logged: int             #: frames in the bus log (sent and received by the runner)
    loop_latency_us: dict | None   #: PLANT_STATE sent -> its ECU_STATUS received [µs]
    loop_latency_ticks: dict | None  #: the same in ticks
    loop_latency_from_tick_us: dict | None  #: from the plant tick (physics included) [µs]
    cycle_times: dict[str, dict]   #: per message: period and jitter against the DBC cycle time
    cycle_rule: str                #: the violation rule of ``cycle_times``
    node_options: list[str]        #: real-time / fault options passed on to the nodes
    nodes: dict[str, dict | None]  #: each node's own report (None: it wrote none)
    out: str                       #: the run folder
    mil_rms_body_m: float | None = None    #: body RMS of the single-process bench simulation [m]
    rms_body_diff_pct: float | None = None  #: bench against that simulation [%]
    ecu_state: dict | None = None  #: the ECU's SAFE entries, time in SAFE, state sequence
    ecu_safe_entries: int | None = None  #: SAFE entries of the ECU during the run
    #: the injected faults: target, transmitter, start / end bench times [s] (hil.bench.faults)
    faults: list[dict[str, Any]] = field(default_factory=list)
    #: per fault, the ECU's reaction: SAFE after its start, SAFE left after its end [ms]
    fault_reactions: list[dict[str, Any]] = field(default_factory=list)
    #: each bus member's own counts (runner, nodes): datagrams refused as no valid CAN frame,
    #: frames the kernel dropped for a member that did not read in time (hil.transport.connect)
    bus_counts: dict[str, dict[str, int | None]] = field(default_factory=dict)
    #: what the bus carried that no bench node sent, as the runner read it: per kind (refused
    #: datagrams, frames of ids not in the DBC, of DBC ids from an unexpected sender) its count and
    #: peak rate [1/s], and ``rated``: the first two together (hil.bench.foreign)
    foreign: dict[str, dict[str, float]] = field(default_factory=dict)
    #: CAN error frames the runner received, by class (hil.contract.errorframes); each node's
    #: own count is in its report (``nodes.NAME.rx.error_frames``)
    error_frames: dict[str, int] = field(default_factory=dict)
    #: PASS / FAIL, its one-line reason and the checks (hil.bench.verdicts): the exit code
    verdict: dict[str, Any] = field(default_factory=lambda: {"verdict": FAIL, "reason": "not judged",
                                                             "checks": []})

    def judge(self, signals: dict[str, np.ndarray] | None, limits: VerdictConfig,
              watchdog_ticks: int | None = None) -> None:
        """The ECU's state history from the recorded ``signals`` and the run's verdict
        (``watchdog_ticks``: the ECU's plant watchdog in real time, see
        :func:`hil.bench.verdicts.judge_run`)."""
        from hil.bench.observers import state_history
        from hil.bench.verdicts import judge_run

        if signals is not None and signals["t"].size:
            got = ~np.isnan(signals["ecu_state"])
            ecu = state_history(list(signals["t"][got]), [int(v) for v in signals["ecu_state"][got]],
                                [int(v) for v in signals["ecu_fault"][got]], float(signals["t"][-1]))
            self.ecu_state = {k: ecu[k] for k in ("safe_entries", "time_in_safe_s", "state_sequence")}
            # The plant falls silent after its last tick by design: the ECU's plant watchdog then
            # (rightly) goes SAFE before STOP arrives. Such an entry is listed, not judged.
            end = float(signals["t"][-1])
            after = [e for e in ecu["safe_entries"]
                     if e["fault"] == label(EcuFault.PLANT_TIMEOUT) and e["t"] >= end]
            self.ecu_state["safe_entries"] = [e for e in ecu["safe_entries"] if e not in after]
            self.ecu_state["safe_after_last_tick"] = after
            self.ecu_safe_entries = len(self.ecu_state["safe_entries"])
            if self.faults:
                from hil.bench.observers import fault_reactions

                self.fault_reactions = fault_reactions(self.faults, self.ecu_state["safe_entries"])
        self.verdict = judge_run(self.to_dict(), limits, watchdog_ticks).as_dict()

    @property
    def passed(self) -> bool:
        return self.verdict["verdict"] == PASS

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
