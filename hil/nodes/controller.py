"""The supervisor node: PLANT_STATE in, GAP_CMD out, the case's law (the paper's LQR, or any
strategy of :mod:`hil.supervision.supervisor`) in between.

Every PLANT_STATE k is answered by a GAP_CMD with TICK = k (the frame is cyclic); the law itself
runs every ``bench.controller_period`` and the command is repeated in between. The GAP it reads
is the latest ECU_STATUS; with ``supervisor.estimator: kalman`` the state and Vx come from the
Kalman filter on the noisy sensor signals instead of the true state.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from hil.config_types import (
    BenchConfig,
    Cases,
    Config,
    DamperConfig,
    LqrConfig,
    StrategiesConfig,
    SupervisorConfig,
    VehicleConfig,
)
from hil.nodes.plant import scenario_case
from hil.plant.damper import pack_inverse
from hil.plant.direct import direct_bellows_force, load_direct_model
from hil.runtime.node import READY, RUNNING, Node
from hil.supervision.lqr import kalman_from_config, lqr_from_config
from hil.supervision.supervisor import (
    MODE_HOLD,
    Law,
    initial_demand,
    kalman_step,
    law_from_config,
    law_step,
)

STATUS_RING = 64


class ControllerParts(NamedTuple):
    """What the supervisor reads of the configuration (the vehicle and damper: its models)."""

    vehicle: VehicleConfig
    damper: DamperConfig
    lqr: LqrConfig
    supervisor: SupervisorConfig
    strategies: StrategiesConfig
    cases: Cases
    bench: BenchConfig

    @classmethod
    def of(cls, cfg: Config) -> ControllerParts:
        return cls(cfg.vehicle, cfg.damper, cfg.lqr, cfg.supervisor, cfg.strategies, cfg.cases,
                   cfg.bench)


class ControllerNode(Node):
    name = "CONTROLLER"
    rx = ("PLANT_STATE", "ECU_STATUS", "BENCH_CONTROL")
    periodic = False     # every GAP_CMD answers a PLANT_STATE: all its work is in on_frame
    wakes = ("PLANT_STATE", "BENCH_CONTROL")   # ECU_STATUS is only read at the next PLANT_STATE

    def __init__(self, parts: ControllerParts) -> None:
        bench = parts.bench
        super().__init__(bench.tick)
        self.parts = parts
        self.every = int(round(bench.controller_period / bench.tick))
        self.k = lqr_from_config(parts.vehicle, parts.damper, parts.lqr).k
        self.kalman = (kalman_from_config(parts.vehicle, parts.supervisor.kalman,
                                          bench.controller_period)
                       if parts.supervisor.estimator == "kalman" else None)
        self.damper = load_direct_model(parts.damper).packed
        self.inv = pack_inverse(parts.damper)
        self.gap_passive = parts.damper.gap_min
        self.answer_ticks = bench.answer_ticks
        self.status_gap = np.zeros(STATUS_RING)
        self.status_tick = np.full(STATUS_RING, -1, dtype=np.int64)
        self.state = READY
        self.reset(0)
        self._warm_up()

    def _warm_up(self) -> None:
        """Load the compiled kernels now, not in the first tick."""
        laws = [n for n, c in self.parts.cases.items() if c.mode != "passive"]
        if laws:
            law = self._law(laws[0])
            law_step(law, np.zeros(4), 0.1, self.gap, initial_demand(law, self.gap),
                     self.damper, self.inv)
        if self.kalman is not None:
            kalman_step(np.zeros(5), self.kalman, np.zeros(3), 0.0,
                        direct_bellows_force(self.damper, self.gap, 0.1))

    def _law(self, case: str) -> Law:
        p = self.parts
        return law_from_config(p.cases[case], p.supervisor, p.damper, p.strategies,
                               p.bench.controller_period, self.k)

    def reset(self, scenario: int) -> None:
        case = scenario_case(self.parts.cases, scenario)
        self.law = None if self.parts.cases[case].mode == "passive" else self._law(case)
        d = self.parts.damper
        self.gap = d.gap_max
        self.command = {"MODE": MODE_HOLD, "GAP_REF": self.gap_passive, "C_OPT": d.c_max}
        self.demand = None if self.law is None else initial_demand(self.law, self.gap)
        self.xa = np.zeros(5)
        self.f_prev = 0.0

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        if name == "ECU_STATUS":
            tick = int(values["TICK"])
            self.status_gap[tick % STATUS_RING] = values["GAP"]
            self.status_tick[tick % STATUS_RING] = tick
            self.gap = values["GAP"]
        elif name == "BENCH_CONTROL":
            self.bench_control(values)
        elif name == "PLANT_STATE" and self.state == RUNNING:
            tick = int(values["TICK"])
            if self.law is not None and tick % self.every == 0:
                self._supervise(values, self._gap_for(tick))
            self.send("GAP_CMD", {"TICK": tick, **self.command})

    def _gap_for(self, tick: int) -> float:
        """The GAP the ECU reported for tick - answer_ticks (the bench pipeline), else the latest."""
        want = tick - self.answer_ticks
        slot = want % STATUS_RING
        if want >= 0 and self.status_tick[slot] == want:
            return self.status_gap[slot]
        return self.gap

    def _supervise(self, v: dict[str, Any], gap: float) -> None:
        if self.kalman is None:
            x = np.array([v["YS"], v["YR"], v["DYS"], v["DYR"]])
        else:
            f_now = direct_bellows_force(self.damper, gap, v["VX"])
            y = np.array([v["DEFLECTION"], v["ACC_BODY"], v["ACC_WHEEL"]])
            kalman_step(self.xa, self.kalman, y, self.f_prev, f_now)
            self.f_prev = f_now
            x = self.xa[:4].copy()
        vx = v["VX"] if self.kalman is None else x[2] - x[3]
        self.demand = law_step(self.law, x, vx, gap, self.demand, self.damper, self.inv)
        self.command = {"MODE": self.demand.mode, "GAP_REF": self.demand.gap_ref,
                        "C_OPT": self.demand.c_opt}
