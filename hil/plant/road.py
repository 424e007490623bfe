"""Road profiles under the tyre: Hanning obstacles (paper, Figure 6), ISO 8608 random road, CSV.

A profile is a height over travelled distance; the car drives it at constant speed, so
yW(t) = h(v t) and dyW(t) = v h'(v t).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from hil.config import ConfigError
from hil.config_types import BumpConfig, RoadConfig

# ISO 8608 displacement PSD at n0 = 0.1 cycle/m, geometric mean of each class [m^3].
ISO8608_GD0 = {c: 16e-6 * 4.0 ** i for i, c in enumerate("ABCDEFGH")}
ISO8608_N0 = 0.1
#: The standard's band of spatial frequencies [cycle/m].
ISO8608_BAND = (0.011, 2.83)


def iso8608_variance(road_class: str, lo: float = ISO8608_BAND[0], hi: float = ISO8608_BAND[1]) -> float:
    """The height variance of an ISO 8608 road between ``lo`` and ``hi`` cycle/m [m^2]: the
    integral of Gd(n) = Gd(n0) (n / n0)^-2, which is Gd(n0) n0^2 (1/lo - 1/hi)."""
    return ISO8608_GD0[road_class] * ISO8608_N0 ** 2 * (1.0 / lo - 1.0 / hi)


@dataclass(frozen=True)
class Road:
    """Height ``h(s)`` sampled on a distance grid, driven at ``speed`` [m/s]."""

    distance: np.ndarray
    height: np.ndarray
    speed: float
    name: str

    @cached_property
    def slope(self) -> np.ndarray:
        """dh/ds on the grid (central differences)."""
        return np.gradient(self.height, self.distance)

    def at(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """yW and dyW at times ``t`` (linear interpolation; flat beyond the profile)."""
        s = np.asarray(t, dtype=float) * self.speed
        slope = self.slope
        return (np.interp(s, self.distance, self.height, left=self.height[0], right=self.height[-1]),
                self.speed * np.interp(s, self.distance, slope, left=0.0, right=0.0))

    def half_steps(self, dt: float, n: int, t0: float = 0.0) -> np.ndarray:
        """[yW, dyW] rows at t0 + j dt/2, j = 0..2n, as the RK4 integrator reads them."""
        t = t0 + 0.5 * dt * np.arange(2 * n + 1)
        yw, dyw = self.at(t)
        return np.column_stack([yw, dyw])


def hanning_bumps(bumps: tuple[BumpConfig, ...], speed: float, resolution: float = 1e-3) -> Road:
    """Raised-cosine (Hanning) obstacles: h = H/2 (1 - cos(2 pi (s - s0)/L)) on [s0, s0 + L].

    Sampled every ``resolution`` metres; the slope comes from central differences on that grid.
    """
    end = max([b.position + b.length for b in bumps], default=0.0) + 1.0
    s = np.arange(0.0, end + resolution, resolution)
    h = np.zeros_like(s)
    for b in bumps:
        inside = (s >= b.position) & (s <= b.position + b.length)
        phase = 2.0 * np.pi * (s[inside] - b.position) / b.length
        h[inside] += 0.5 * b.height * (1.0 - np.cos(phase))
    return Road(s, h, speed, "bumps")


def iso8608(road_class: str, length: float, speed: float, seed: int,
            resolution: float = 0.01) -> Road:
    """Random road of an ISO 8608 class by superposed sines with random phases.

    Gd(n) = Gd(n0) (n / n0)^-2 over the standard's band, 0.011..2.83 cycle/m, cut into bins
    [k dn, (k + 1) dn] of dn = 1/length (the first and last clipped to the band): one sine per bin
    at its centre n_k = (k + 1/2) dn, amplitude sqrt(2 G_k) with G_k the integral of Gd over the
    bin (:func:`iso8608_variance`). The sines' variances thus add up to the band's integral
    exactly, and each makes a whole number of half periods over the road (2 n_k length = 2k + 1),
    so over the whole road they are orthogonal: its RMS height is the integral's square root
    whatever the phases. The sum is evaluated exactly with one inverse FFT: with s_m = m *
    resolution, sum_j a_j sin(2 pi n_j s_m + p_j) = Im(exp(2 pi i n_0 s_m) sum_j a_j e^(i p_j)
    e^(2 pi i j m / N)), n_j = n_0 + j dn. The first 5 m fade in (the car starts at rest, on flat
    road).
    """
    rng = np.random.default_rng(seed)
    n_grid = int(round(length / resolution))
    s = resolution * np.arange(n_grid + 1)
    dn = 1.0 / length
    lo, hi = ISO8608_BAND
    k = np.arange(int(np.floor(lo / dn)), int(np.ceil(hi / dn)))
    n = (k + 0.5) * dn
    edges_lo, edges_hi = np.maximum(k * dn, lo), np.minimum((k + 1) * dn, hi)
    amp = np.sqrt(2.0 * iso8608_variance(road_class, edges_lo, edges_hi))
    phase = rng.uniform(0.0, 2.0 * np.pi, n.size)
    if n.size > n_grid:
        raise ValueError("iso8608: resolution too coarse for the 2.83 cycle/m band")
    coef = np.zeros(n_grid, dtype=complex)
    coef[:n.size] = amp * np.exp(1j * phase)
    z = np.fft.ifft(coef) * n_grid
    z = np.append(z, z[0])                      # s = length is m = N, periodic in m
    h = np.imag(np.exp(2j * np.pi * n[0] * s) * z)
    ramp = np.clip(s / 5.0, 0.0, 1.0)  # fade in over 5 m so the car starts at rest
    return Road(s, h * ramp, speed, f"iso8608-{road_class}")


def from_csv(path: str | Path, speed: float) -> Road:
    """Two columns, distance [m] and height [m]; a header line is allowed."""
    rows: list[tuple[float, float]] = []
    try:
        with open(path, newline="") as fh:
            for lineno, row in enumerate(csv.reader(fh), start=1):
                if not row or row[0].lstrip().startswith("#"):
                    continue
                try:
                    rows.append((float(row[0]), float(row[1])))
                except (ValueError, IndexError):
                    if rows or lineno > 1:
                        raise ConfigError(f"road.csv.path: {path}:{lineno}: expected two numbers, "
                                          f"got {row!r}") from None
    except OSError as exc:
        raise ConfigError(f"road.csv.path: cannot read {path}: {exc.strerror}") from None
    if len(rows) < 2:
        raise ConfigError(f"road.csv.path: {path} has fewer than two points")
    data = np.array(rows)
    if np.any(np.diff(data[:, 0]) <= 0):
        raise ConfigError(f"road.csv.path: {path}: distance must increase strictly")
    return Road(data[:, 0], data[:, 1], speed, f"csv:{Path(path).name}")


def from_config(r: RoadConfig) -> Road:
    if r.profile == "bumps":
        return hanning_bumps(r.bumps, r.speed)
    if r.profile == "iso8608":
        iso = r.iso8608
        return iso8608(iso.road_class, iso.length, r.speed, iso.seed)
    return from_csv(r.csv.path, r.speed)
