"""Road profiles: Hanning bumps, ISO 8608 random road, CSV."""

from __future__ import annotations

import numpy as np
import pytest

from hil.config import ConfigError, load
from hil.config_types import BumpConfig
from hil.plant import road as rd


def test_hanning_bump_height_and_length() -> None:
    r = rd.hanning_bumps((BumpConfig(2.0, 0.03, 1.5),), 10.0)
    assert r.height.max() == pytest.approx(0.03, rel=1e-6)
    above = r.distance[r.height > 1e-9]
    assert above.min() == pytest.approx(2.0, abs=2e-3) and above.max() == pytest.approx(3.5, abs=2e-3)
    assert r.distance[np.argmax(r.height)] == pytest.approx(2.75, abs=1e-3)
    yw, dyw = r.at(np.array([0.0, 0.2, 0.275, 0.3, 1.0]))
    assert yw[0] == 0.0 and yw[2] == pytest.approx(0.03, rel=1e-4) and yw[4] == 0.0
    # dyW = v dh/ds: at the steepest point pi H / L * v
    assert np.max(np.abs(r.at(np.linspace(0, 0.4, 4001))[1])) == pytest.approx(
        np.pi * 0.03 / 1.5 * 10.0, rel=1e-3)


def test_half_steps_layout() -> None:
    r = rd.hanning_bumps((BumpConfig(0.0, 0.01, 1.0),), 20.0)
    rows = r.half_steps(1e-3, 10)
    assert rows.shape == (21, 2)
    np.testing.assert_allclose(rows[:, 0], r.at(0.5e-3 * np.arange(21))[0])


def _psd(r: rd.Road) -> tuple[np.ndarray, np.ndarray]:
    ds = r.distance[1] - r.distance[0]
    h = r.height[r.distance > 5.0]                   # after the fade-in
    h = h - h.mean()
    spec = np.fft.rfft(h * np.hanning(h.size))
    n = np.fft.rfftfreq(h.size, ds)
    g = 2 * np.abs(spec) ** 2 * ds / (h.size * np.mean(np.hanning(h.size) ** 2))
    return n, g


@pytest.mark.parametrize("cls", ["B", "D"])
def test_iso8608_slope_and_level(cls: str) -> None:
    r = rd.iso8608(cls, 1000.0, 80 / 3.6, seed=3)
    n, g = _psd(r)
    band = (n > 0.03) & (n < 2.0)
    slope = np.polyfit(np.log(n[band]), np.log(g[band]), 1)[0]
    assert slope == pytest.approx(-2.0, abs=0.2)
    near = (n > 0.07) & (n < 0.14)
    level = np.mean(g[near] * (n[near] / rd.ISO8608_N0) ** 2)
    assert rd.ISO8608_GD0[cls] / 2 < level < rd.ISO8608_GD0[cls] * 2
    assert abs(r.height[0]) < 1e-12                 # the car starts on flat road


def test_iso8608_classes_are_4x_apart() -> None:
    a = rd.iso8608("C", 500.0, 20.0, seed=1).height
    b = rd.iso8608("D", 500.0, 20.0, seed=1).height
    assert np.std(b) / np.std(a) == pytest.approx(2.0, rel=1e-9)


def test_csv_profile(tmp_path) -> None:
    f = tmp_path / "road.csv"
    f.write_text("distance,height\n0,0\n1,0.01\n# a comment\n2,0\n")
    r = rd.from_csv(f, 10.0)
    assert r.at(0.1)[0] == pytest.approx(0.01)
    assert r.at(0.05)[0] == pytest.approx(0.005)
    cfg = load(None, ["road.profile=csv", f"road.csv.path={f}"])
    assert rd.from_config(cfg.road).name == "csv:road.csv"


@pytest.mark.parametrize("text, msg", [
    ("0,0\n1,abc\n", r"road\.csv\.path: .*:2"),
    ("0,0\n", "fewer than two"),
    ("0,0\n2,0\n1,0\n", "increase"),
])
def test_csv_errors(tmp_path, text: str, msg: str) -> None:
    f = tmp_path / "road.csv"
    f.write_text(text)
    with pytest.raises(ConfigError, match=msg):
        rd.from_csv(f, 10.0)


def test_csv_missing_file(tmp_path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        rd.from_csv(tmp_path / "none.csv", 10.0)


def test_default_track_is_two_bumps() -> None:
    cfg = load()
    r = rd.from_config(cfg.road)
    assert len(cfg.road.bumps) == 2
    assert r.height.max() == pytest.approx(max(b.height for b in cfg.road.bumps), rel=1e-3)


@pytest.mark.parametrize("cls", list("ABCDEFGH"))
@pytest.mark.parametrize("length", [200.0, 500.0])
def test_iso8608_rms_is_the_standard_s_integral(cls: str, length: float) -> None:
    """The road's RMS height, over the road after its 5 m fade-in, within 3 % of the continuous
    ISO 8608 integral over the standard's band, sqrt(Gd(n0) n0^2 (1/0.011 - 1/2.83)), for
    every seed tried; the sines' variances add up to it exactly."""
    want = np.sqrt(rd.ISO8608_GD0[cls] * rd.ISO8608_N0 ** 2 * (1 / 0.011 - 1 / 2.83))
    assert np.sqrt(rd.iso8608_variance(cls)) == pytest.approx(want, rel=1e-12)
    for seed in range(5):
        r = rd.iso8608(cls, length, 20.0, seed)
        after = r.distance >= 5.0
        rms = np.sqrt(np.mean(r.height[after] ** 2))
        assert rms == pytest.approx(want, rel=0.03), (seed, rms / want)


def test_iso8608_sines_are_at_their_bins_centres() -> None:
    """Its spectrum: a sine whose frequency is the centre of its bin, (k + 1/2) / length, and
    whose power is the integral of Gd over [k, k + 1] / length (here bin k = 10 of a 200 m
    road: 0.0525 cycle/m, over 0.050..0.055)."""
    length, res = 200.0, 0.01
    r = rd.iso8608("C", length, 20.0, seed=0, resolution=res)
    # a sine of a half-integer number of periods over the road: its spectrum at twice the length
    h = np.concatenate([r.height[:-1], -r.height[:-1]])   # sin(x + pi (2k+1)) = -sin(x)
    h[:500] = 0.0                                          # (the fade-in left out: the tail's)
    spec = np.fft.rfft(h) / h.size
    n = np.fft.rfftfreq(h.size, res)
    k = 10
    centre = np.argmin(np.abs(n - (k + 0.5) / length))
    assert n[centre] == pytest.approx((k + 0.5) / length)
    power = 2 * np.abs(spec[centre]) ** 2                   # a^2 / 2 of that sine
    assert power == pytest.approx(rd.iso8608_variance("C", k / length, (k + 1) / length), rel=0.1)
