"""Signals per plant tick, assembled from decoded frames, and the metrics of a bench run.

The single-process bench simulation records with it (frames from the in-process loopback); the
bench runner streams the same ``COLUMNS`` to disk (:class:`hil.bench.busrecorder.SignalStream`),
so both report from identical quantities: the values as the DBC carries them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.plant.signals import active_intervals
from hil.supervision.supervisor import MODE_ACTIVE

# (message, signal) -> column name
COLUMNS = {
    ("PLANT_STATE", "YS"): "ys", ("PLANT_STATE", "YR"): "yr", ("PLANT_STATE", "DYS"): "dys",
    ("PLANT_STATE", "DYR"): "dyr", ("PLANT_STATE", "VX"): "vx",
    ("PLANT_STATE", "DEFLECTION"): "deflection", ("PLANT_STATE", "ACC_BODY"): "acc_body",
    ("PLANT_STATE", "ACC_WHEEL"): "acc_wheel",
    ("GAP_CMD", "MODE"): "mode", ("GAP_CMD", "GAP_REF"): "gap_ref", ("GAP_CMD", "C_OPT"): "c_opt",
    ("ECU_STATUS", "GAP"): "gap", ("ECU_STATUS", "F_VALVE"): "f_valve",
    ("ECU_STATUS", "F_PZT"): "f_pzt", ("ECU_STATUS", "STATE"): "ecu_state",
    ("ECU_STATUS", "FAULT"): "ecu_fault",
}
MESSAGES = ("PLANT_STATE", "GAP_CMD", "ECU_STATUS")


class Recorder:
    """Columns of length ``n_ticks``, NaN where the frame of that tick never came."""

    def __init__(self, n_ticks: int, tick: float) -> None:
        self.n_ticks, self.tick = n_ticks, tick
        self.data = {col: np.full(n_ticks, np.nan) for col in COLUMNS.values()}
        self.by_message: dict[str, list[tuple[str, str]]] = {m: [] for m in MESSAGES}
        for (msg, sig), col in COLUMNS.items():
            self.by_message[msg].append((sig, col))

    def add(self, name: str, values: dict[str, Any]) -> None:
        cols = self.by_message.get(name)
        if cols is None:
            return
        k = int(values["TICK"])
        if 0 <= k < self.n_ticks:
            for sig, col in cols:
                self.data[col][k] = float(values[sig])

    def signals(self) -> dict[str, np.ndarray]:
        return {"t": np.arange(self.n_ticks) * self.tick, "tick": np.arange(self.n_ticks),
                **self.data}

    def metrics(self) -> dict:
        ys, yr = self.data["ys"], self.data["yr"]
        got = ~np.isnan(ys)
        active = self.data["mode"] == MODE_ACTIVE
        t = np.arange(self.n_ticks) * self.tick
        return {
            "rms_body_m": float(np.sqrt(np.mean(ys[got] ** 2))) if got.any() else None,
            "rms_wheel_m": float(np.sqrt(np.mean(yr[got] ** 2))) if got.any() else None,
            "ticks_recorded": int(np.count_nonzero(got)),
            "valve_active_s": float(np.count_nonzero(active) * self.tick),
            "active_intervals_s": active_intervals(t, active),
            "commands_missing": int(np.count_nonzero(np.isnan(self.data["gap_ref"]))),
            "status_missing": int(np.count_nonzero(np.isnan(self.data["gap"]))),
        }
