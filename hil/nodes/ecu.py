"""The emulated ECU as the bench builds it: the firmware (:mod:`firmware_sim`), its calibration
from the configuration, and the valve it drives (:class:`hil.plant.valve.SimulatedValve`)."""

from __future__ import annotations

from firmware_sim.defects import CLEAN, Defects
from firmware_sim.ecu import EcuNode, EcuParams
from hil.config import Config
from hil.plant.valve import SimulatedValve


def emulated_ecu(cfg: Config, clock: str = "realtime", defects: Defects = CLEAN) -> EcuNode:
    """The firmware with ``cfg``'s calibration on the simulated valve; ``clock`` realtime arms the
    wall-time plant watchdog (in lockstep time stands still while the bench waits)."""
    bench = cfg["bench"]
    params = EcuParams(bench["tick"], bench["safe_after_cycles"], plant_watchdog=clock == "realtime")
    return EcuNode(params, SimulatedValve(cfg, bench["tick"]), defects)
