"""The plant emulator: the time master of the bench.

Tick k (plant time t_k = k * tick): integrate the car over [t_k-1, t_k] in fixed RK4 sub-steps,
with the bellows force from the direct model at the GAP of the ECU_STATUS answering tick k - 1,
held over the tick; then publish PLANT_STATE for t_k (state, Vx, sensors).

The ECU answers each PLANT_STATE with the command it holds (the one answering the previous
tick), so the plant's loop is two hops (plant -> ECU -> plant) within one tick, and the command
path (plant -> controller -> ECU) has a tick of its own. In lockstep, tick k waits for both the
ECU_STATUS and the GAP_CMD answering tick k - 1 (bounded wait); in real time the plant uses the
latest GAP it has and counts the ticks where the answer to the previous tick had not arrived
(``stale_status``).

Answers are matched to the tick they answer, never to a maximum: the gate opens for tick k only
when the answers for exactly tick k - ``answer_ticks`` are in. An answer whose TICK this plant has
not sent (a future or absurd tick: a foreign sender) is counted in ``foreign_answers`` and not
used; a second answer for a tick already answered is counted in ``duplicate_answers`` and the
first one kept.

The passive case is the car with C fixed: the reported GAP is then ignored.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from hil.config import sub_steps
from hil.config_types import (
    BenchConfig,
    Cases,
    Config,
    DamperConfig,
    KalmanConfig,
    RoadConfig,
    SimulationConfig,
    VehicleConfig,
)
from hil.contract.codec import load_database
from hil.contract.enums import case_of
from hil.plant.direct import load_direct_model
from hil.plant.road import from_config as road_from_config
from hil.plant.signals import sensor_noise
from hil.plant.vehicle import QuarterCar, car_accel, car_tick
from hil.runtime.node import READY, RUNNING, STOPPED, Node


def scenario_case(cases: Cases, scenario: int) -> str:
    """The case BENCH_CONTROL.SCENARIO names, by its DBC label; ``ValueError`` if it names none
    of the configuration's ``cases``."""
    case = case_of(scenario)
    if case not in cases:
        raise ValueError(f"BENCH_CONTROL.SCENARIO {scenario} ({case}) is not a configured case")
    return case


class PlantParts(NamedTuple):
    """What the plant reads of the configuration."""

    vehicle: VehicleConfig
    damper: DamperConfig
    road: RoadConfig
    simulation: SimulationConfig
    bench: BenchConfig
    kalman: KalmanConfig | None   # the LQG's sensor noise; None: the supervisor reads the state
    cases: Cases

    @classmethod
    def of(cls, cfg: Config) -> PlantParts:
        kalman = cfg.supervisor.kalman if cfg.supervisor.estimator == "kalman" else None
        return cls(cfg.vehicle, cfg.damper, cfg.road, cfg.simulation, cfg.bench, kalman, cfg.cases)


class PlantNode(Node):
    name = "PLANT"
    rx = ("ECU_STATUS", "BENCH_CONTROL", "GAP_CMD")
    # Its tick is due on the clock; the answers are read at the tick (with their receive times),
    # and wake it only while a gated tick waits for them (lockstep, or late in real time).
    wakes = ("BENCH_CONTROL",)

    def __init__(self, parts: PlantParts, duration: float | None = None) -> None:
        bench = parts.bench
        super().__init__(bench.tick)
        self.cases = parts.cases
        self.n_sub = sub_steps(bench.tick, parts.simulation.dt)
        self.h = bench.tick / self.n_sub
        self.n_ticks = int(round((duration or parts.simulation.duration) / bench.tick))
        self.answer_ticks = bench.answer_ticks
        road_cycle = load_database().get_message_by_name("PLANT_ROAD").cycle_time / 1000.0
        self.road_every = max(1, round(road_cycle / bench.tick))
        self.car = QuarterCar.from_config(parts.vehicle).packed()
        self.road_model = road_from_config(parts.road)
        self.road = self.road_model.half_steps(self.h, self.n_ticks * self.n_sub)
        self.damper = load_direct_model(parts.damper).packed
        self.gap0 = parts.damper.gap_max
        self.noise = (sensor_noise(parts.kalman, self.n_ticks)
                      if parts.kalman is not None else np.full((self.n_ticks, 3), 0.0))
        self.state = READY
        self.stale_status = 0
        self.foreign_answers = 0
        self.duplicate_answers = 0
        self.reset(0)
        self._warm_up()

    def _warm_up(self) -> None:
        """Load the compiled kernels now, not in the first tick."""
        x, acc = np.zeros(4), np.zeros(2)
        car_tick(self.car, x, self.h, 1, self.damper, self.gap0, 0.0, self.road, 0, acc)
        car_accel(self.car, x, self.damper, self.gap0, 0.0, 0.0, 0.0, acc)

    def reset(self, scenario: int) -> None:
        self.case = scenario_case(self.cases, scenario)
        spec = self.cases[self.case]
        self.passive_c = spec.c if spec.mode == "passive" else None
        self.x = np.zeros(4)
        self.acc = np.zeros(2)
        self.tick = 0
        self.gap = self.gap0
        # np.full, not np.zeros: every page written now, so the run filling them grows no memory.
        self.command_seen = np.full(self.n_ticks, False)
        self.gaps = np.full(self.n_ticks, np.nan)
        self.send_times = np.full(self.n_ticks, np.nan)
        self.status_times = np.full(self.n_ticks, np.nan)

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        if name == "ECU_STATUS":
            k = self._answered(values)
            if k is not None and not math.isnan(self.status_times[k]):
                self.duplicate_answers += 1
            elif k is not None:
                self.status_times[k] = now
                self.gaps[k] = values["GAP"]
        elif name == "GAP_CMD":
            k = self._answered(values)
            if k is not None and self.command_seen[k]:
                self.duplicate_answers += 1
            elif k is not None:
                self.command_seen[k] = True
        elif name == "BENCH_CONTROL":
            self.bench_control(values)

    def _answered(self, values: dict[str, Any]) -> int | None:
        """The tick an answer is for, or None (counted) if this plant never sent that tick."""
        k = int(values["TICK"])
        if 0 <= k < self.tick:
            return k
        self.foreign_answers += 1
        return None

    def ready(self) -> bool:
        """The ECU_STATUS and the GAP_CMD answering exactly tick k - answer_ticks are in."""
        j = self.tick - self.answer_ticks
        return j < 0 or (self.command_seen[j] and not math.isnan(self.status_times[j]))

    def missing(self) -> tuple[int, tuple[str, ...]]:
        j = self.tick - self.answer_ticks
        if j < 0:
            return j, ()
        absent = (("ECU_STATUS", math.isnan(self.status_times[j])),
                  ("GAP_CMD", not self.command_seen[j]))
        return j, tuple(name for name, gone in absent if gone)

    def _gap_for(self, k: int) -> float:
        """GAP over [t_k-1, t_k]: the ECU's answer to tick k - answer_ticks, else the latest."""
        j = k - self.answer_ticks
        if j < 0:
            return self.gap
        if not math.isnan(self.gaps[j]):
            self.gap = self.gaps[j]
        else:
            self.stale_status += 1
            for i in range(j - 1, -1, -1):      # the newest earlier answer: usually one step back
                if not math.isnan(self.gaps[i]):
                    self.gap = self.gaps[i]
                    break
        return self.gap

    def on_tick(self, now: float) -> None:
        if self.state != RUNNING:
            return
        k = self.tick
        c_fixed = self.passive_c or 0.0
        if k > 0:
            car_tick(self.car, self.x, self.h, self.n_sub, self.damper, self._gap_for(k), c_fixed,
                     self.road, (k - 1) * self.n_sub, self.acc)
        yw, dyw = self.road[2 * k * self.n_sub]
        car_accel(self.car, self.x, self.damper, self.gap, c_fixed, yw, dyw, self.acc)
        x, noise = self.x, self.noise[k]
        self.send_times[k] = now
        self.send("PLANT_STATE", {
            "TICK": k, "YS": x[0], "YR": x[1], "DYS": x[2], "DYR": x[3], "VX": x[2] - x[3],
            "DEFLECTION": x[0] - x[1] + noise[0], "ACC_BODY": self.acc[0] + noise[1],
            "ACC_WHEEL": self.acc[1] + noise[2]})
        if k % self.road_every == 0:
            self.send("PLANT_ROAD", {"TICK": k, "ROAD_HEIGHT": yw, "ROAD_VELOCITY": dyw,
                                     "DISTANCE": k * self.period * self.road_model.speed})
        self.tick += 1
        if self.tick >= self.n_ticks:
            self.state = STOPPED

    def loop_latency(self) -> np.ndarray:
        """Seconds from PLANT_STATE k sent to ECU_STATUS k received, for every answered tick."""
        d = self.status_times - self.send_times
        return d[~np.isnan(d)]
