"""Ride metrics of one run: comfort, road holding, suspension travel, valve activity.

- body displacement RMS (the paper's Table 2 measure);
- ISO 2631-1 frequency-weighted vertical acceleration RMS of the body, weighting W_k (Annex A:
  band limits 0.4 and 100 Hz, acceleration-velocity transition at 12.5 Hz, upward step
  2.37 / 3.35 Hz), the weighting filter discretized by the bilinear transform at the run's step;
- dynamic tyre load RMS relative to the static load (MS + MR) g: road holding, the tyre force
  KP (yR - yW) + CP (dyR - dyW) being the dynamic part;
- suspension travel yS - yR: RMS and peak;
- valve activity: the share of time the law is active and the GAP travel per second.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import signal

from hil.config import Config
from hil.supervision.supervisor import MODE_ACTIVE

G = 9.80665

# ISO 2631-1 Annex A, weighting W_k: (f1, f2, f3, f4, Q4, f5, Q5, f6, Q6)
WK = (0.4, 100.0, 12.5, 12.5, 0.63, 2.37, 0.91, 3.35, 0.91)


def wk_analog() -> tuple[np.ndarray, np.ndarray, float]:
    """W_k as continuous zeros, poles and gain (rad/s)."""
    f1, f2, f3, f4, q4, f5, q5, f6, q6 = WK
    w1, w2, w3, w4, w5, w6 = (2 * math.pi * f for f in (f1, f2, f3, f4, f5, f6))
    q1 = 1 / math.sqrt(2)
    # band limiting: s^2 / (s^2 + w1 s/Q1 + w1^2) * w2^2 / (s^2 + w2 s/Q1 + w2^2)
    num = np.polymul([1.0, 0.0, 0.0], [w2 ** 2])
    den = np.polymul([1.0, w1 / q1, w1 ** 2], [1.0, w2 / q1, w2 ** 2])
    # transition: (1 + s/w3) / (1 + s/(Q4 w4) + s^2/w4^2)
    num = np.polymul(num, [1 / w3, 1.0])
    den = np.polymul(den, [1 / w4 ** 2, 1 / (q4 * w4), 1.0])
    # upward step: (s^2 + w5 s/Q5 + w5^2) / (s^2 + w6 s/Q6 + w6^2), (f5/f6)^2 = 0.5 below it
    num = np.polymul(num, [1.0, w5 / q5, w5 ** 2])
    den = np.polymul(den, [1.0, w6 / q6, w6 ** 2])
    z, p, k = signal.tf2zpk(num, den)
    return z, p, k


def wk_filter(acc: np.ndarray, dt: float) -> np.ndarray:
    """Body acceleration weighted by W_k."""
    z, p, k = wk_analog()
    sos = signal.zpk2sos(*signal.bilinear_zpk(z, p, k, 1.0 / dt))
    return signal.sosfilt(sos, acc)


@dataclass(frozen=True)
class RideMetrics:
    """The metrics of one run (SI units; ratios and shares as fractions or percent as named)."""

    body_rms_m: float
    wk_acc_rms_ms2: float            # ISO 2631-1 W_k weighted body acceleration RMS
    tyre_load_rms_rel: float         # dynamic tyre load RMS / static load
    travel_rms_m: float
    travel_peak_m: float
    valve_active_pct: float
    gap_travel_mm_per_s: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def ride_metrics(sig: dict[str, np.ndarray], cfg: Config) -> RideMetrics:
    """Metrics of the signals of a :class:`hil.studies.simulate.CaseResult`."""
    dt = cfg.simulation.dt
    v = cfg.vehicle
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))  # noqa: E731
    tyre = v.kp * (sig["yr"] - sig["yw"]) + v.cp * (sig["dyr"] - sig["dyw"])
    travel = sig["ys"] - sig["yr"]
    duration = sig["t"].size * dt
    return RideMetrics(
        body_rms_m=rms(sig["ys"]),
        wk_acc_rms_ms2=rms(wk_filter(sig["acc_body"], dt)),
        tyre_load_rms_rel=rms(tyre) / ((v.ms + v.mr) * G),
        travel_rms_m=rms(travel),
        travel_peak_m=float(np.max(np.abs(travel))),
        valve_active_pct=float(100.0 * np.mean(sig["mode"] == MODE_ACTIVE)),
        gap_travel_mm_per_s=float(1e3 * np.sum(np.abs(np.diff(sig["gap"]))) / duration),
    )
