"""The emulated ECU as the bench builds it: the firmware (:mod:`firmware_sim`), its calibration
from the configuration, and the valve it drives (:class:`hil.plant.valve.SimulatedValve`)."""

from __future__ import annotations

from typing import NamedTuple

from firmware_sim.defects import CLEAN, Defects
from firmware_sim.ecu import EcuNode, EcuParams
from hil.config_types import BenchConfig, Config, DamperConfig, PidConfig, ValveConfig
from hil.plant.valve import SimulatedValve


class EcuParts(NamedTuple):
    """What the emulated ECU reads of the configuration: its calibration (valve, PID, the bench
    timing) and the damper its simulated valve sits in."""

    valve: ValveConfig
    pid: PidConfig
    damper: DamperConfig
    bench: BenchConfig

    @classmethod
    def of(cls, cfg: Config) -> EcuParts:
        return cls(cfg.valve, cfg.pid, cfg.damper, cfg.bench)


def emulated_ecu(parts: EcuParts, clock: str = "realtime", defects: Defects = CLEAN) -> EcuNode:
    """The firmware with its calibration on the simulated valve; ``clock`` realtime arms the
    wall-time plant watchdog (in lockstep time stands still while the bench waits)."""
    bench = parts.bench
    params = EcuParams(bench.tick, bench.safe_after_cycles, plant_watchdog=clock == "realtime")
    valve = SimulatedValve(parts.valve, parts.pid, parts.damper, bench.tick)
    return EcuNode(params, valve, defects)
