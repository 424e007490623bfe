"""Stimuli: GAP_REF / MODE profiles and the node that sends them, replacing the controller.

A profile is a function of the bench time (seconds since the start) to a physical value:
:class:`Constant`, :class:`Step`, :class:`Ramp`, :class:`Sine`, :class:`Table` (a CSV of
``t,value`` rows). :class:`StimulusNode` is the CONTROLLER of the DBC driven open loop: it answers
every PLANT_STATE k with a GAP_CMD for tick k whose GAP_REF and MODE are the profiles at t_k, so
the ECU sees exactly the frames a controller would send, E2E and all.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.contract.enums import Mode
from hil.runtime.node import READY, RUNNING, Node

Profile = Callable[[float], float]


@dataclass(frozen=True)
class Constant:
    value: float

    def __call__(self, t: float) -> float:
        return self.value


@dataclass(frozen=True)
class Step:
    """``before`` until ``at`` s, then ``after``."""

    at: float
    before: float
    after: float

    def __call__(self, t: float) -> float:
        return self.after if t >= self.at else self.before


@dataclass(frozen=True)
class Ramp:
    """``v0`` until ``t0``, linear to ``v1`` at ``t1``, then ``v1``."""

    t0: float
    t1: float
    v0: float
    v1: float

    def __call__(self, t: float) -> float:
        if t <= self.t0:
            return self.v0
        if t >= self.t1:
            return self.v1
        return self.v0 + (self.v1 - self.v0) * (t - self.t0) / (self.t1 - self.t0)


@dataclass(frozen=True)
class Sine:
    offset: float
    amplitude: float
    frequency: float
    phase: float = 0.0

    def __call__(self, t: float) -> float:
        return self.offset + self.amplitude * math.sin(2 * math.pi * self.frequency * t + self.phase)


@dataclass(frozen=True)
class Table:
    """Linear interpolation in ``(t, value)`` points, held flat outside."""

    t: tuple[float, ...]
    value: tuple[float, ...]

    def __call__(self, t: float) -> float:
        return float(np.interp(t, self.t, self.value))

    @classmethod
    def from_csv(cls, path: str | Path) -> Table:
        """Rows ``t,value`` (a header row is skipped); times must increase."""
        rows = []
        with open(path, newline="") as fh:
            for row in csv.reader(fh):
                if not row or row[0].strip().startswith("#"):
                    continue
                try:
                    rows.append((float(row[0]), float(row[1])))
                except (ValueError, IndexError):
                    if rows:
                        raise ValueError(f"{path}: row {row!r} is not 't,value'") from None
        if not rows or any(b[0] <= a[0] for a, b in zip(rows, rows[1:], strict=False)):
            raise ValueError(f"{path}: needs rows 't,value' with increasing t")
        return cls(tuple(r[0] for r in rows), tuple(r[1] for r in rows))


PROFILES: dict[str, type] = {"constant": Constant, "step": Step, "ramp": Ramp, "sine": Sine}


def profile_from_dict(spec: Any, base: Path | None = None) -> Profile:
    """A profile from scenario YAML: a number, ``{kind: step, at:, before:, after:}``, ...,
    or ``{kind: csv, file: PATH}`` (relative to ``base``). ``ValueError`` says what is wrong."""
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        return Constant(float(spec))
    if not isinstance(spec, dict) or "kind" not in spec:
        raise ValueError(f"a profile is a number or a mapping with a 'kind', not {spec!r}")
    args = {k: v for k, v in spec.items() if k != "kind"}
    kind = spec["kind"]
    if kind == "csv":
        if set(args) != {"file"}:
            raise ValueError("csv profile: needs exactly 'file'")
        path = Path(args["file"])
        return Table.from_csv(base / path if base is not None and not path.is_absolute() else path)
    if kind not in PROFILES:
        raise ValueError(f"unknown profile kind {kind!r}; known: {', '.join([*PROFILES, 'csv'])}")
    cls = PROFILES[kind]
    fields = list(cls.__dataclass_fields__)
    unknown = set(args) - set(fields)
    if unknown:
        raise ValueError(f"{kind} profile: unknown key(s) {', '.join(sorted(unknown))}; "
                         f"known: {', '.join(fields)}")
    bad = [k for k, v in args.items() if not isinstance(v, (int, float)) or isinstance(v, bool)]
    if bad:
        raise ValueError(f"{kind} profile: {', '.join(bad)} must be numbers")
    try:
        return cls(**{k: float(v) for k, v in args.items()})
    except TypeError as exc:
        raise ValueError(f"{kind} profile: {exc}") from None


@dataclass(frozen=True)
class Stimulus:
    """What the stimulus node sends: GAP_REF [m] and MODE (a :class:`Mode`) over time."""

    gap_ref: Profile
    mode: Profile = Constant(float(Mode.ACTIVE))
    c_opt: Profile = Constant(0.0)


class StimulusNode(Node):
    """The CONTROLLER driven by a :class:`Stimulus`: one GAP_CMD per PLANT_STATE, same TICK."""

    name = "CONTROLLER"
    rx = ("PLANT_STATE", "BENCH_CONTROL")
    periodic = False     # every GAP_CMD answers a PLANT_STATE: all its work is in on_frame

    def __init__(self, stimulus: Stimulus, period: float) -> None:
        super().__init__(period)
        self.stimulus = stimulus
        self.state = READY

    def on_frame(self, name: str, values: dict[str, Any], now: float) -> None:
        if name == "BENCH_CONTROL":
            self.bench_control(values)
        elif name == "PLANT_STATE" and self.state == RUNNING:
            k = int(values["TICK"])
            t = k * self.period
            s = self.stimulus
            self.send("GAP_CMD", {"MODE": int(round(s.mode(t))), "TICK": k, "GAP_REF": s.gap_ref(t),
                                  "C_OPT": s.c_opt(t)})
