"""What the plant's signals carry besides the physics: the LQG sensors' noise, and the spans in
which the valve was active."""

from __future__ import annotations

import numpy as np

from hil.config_types import KalmanConfig


def sensor_noise(k: KalmanConfig, n: int) -> np.ndarray:
    """Seeded white noise of the LQG sensors [deflection, acc body, acc wheel], one row a sample."""
    std = np.array([k.deflection_noise, k.acc_body_noise, k.acc_wheel_noise])
    return np.random.default_rng(k.seed).standard_normal((n, 3)) * std


def active_intervals(t: np.ndarray, active: np.ndarray, merge_gap: float = 0.05) -> list[list[float]]:
    """Intervals [start, end] where the control was active, merging gaps shorter than ``merge_gap``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], active.astype(int), [0]])))
    spans: list[list[float]] = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        start, end = float(t[a]), float(t[b - 1])
        if spans and start - spans[-1][1] < merge_gap:
            spans[-1][1] = end
        else:
            spans.append([start, end])
    return spans
