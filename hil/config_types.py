"""The configuration as frozen, typed records: one per section of ``defaults.yaml``, and a root.

``hil.config`` validates the YAML (the defaults file is the schema and the source of every
value) and then builds these records once with :func:`from_dict`; code reads ``cfg.damper.c_min``,
never a dict. Nothing here has a default of its own, so the YAML stays the one source of values;
a test checks that every key of ``defaults.yaml`` has a field here and every field a key.
Changing a value means building a new record (``dataclasses.replace`` or ``hil.config.override``).
Units are SI; each field's comment gives its unit.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class VehicleConfig:
    """Quarter car, Table 1 of the paper."""

    ms: float   # body mass [kg]
    mr: float   # wheel mass [kg]
    ks: float   # suspension stiffness [N/m]
    kp: float   # tyre stiffness [N/m]
    cp: float   # tyre damping [Ns/m]


@dataclass(frozen=True)
class DamperConfig:
    """Bellows damper and its valve's hydrodynamic sizing."""

    c_min: float                  # valve fully open [Ns/m]
    c_max: float                  # valve at its smallest orifice [Ns/m]
    c0: float                     # fixed laminar restrictor in series [Ns/m]
    density: float                # oil [kg/m^3]
    viscosity: float              # oil dynamic viscosity [Pa s]
    bellows_diameter: float       # effective bellows diameter [m]
    seat_diameter: float          # valve seat diameter [m]
    land_length: float            # radial length of the valve land [m]
    discharge_coefficient: float  # orifice Cd [-]
    stem_diameter: float          # unbalanced stem of the pressure-balanced core [m]
    jet_angle: float              # orifice jet angle to the valve axis [rad]
    gap_min: float                # smallest GAP the valve can set [m]
    gap_max: float                # GAP fully open [m]
    vx_max: float                 # |Vx| covered by the neural-fuzzy fit [m/s]
    fuzzy_mfs: int                # Gaussian membership functions per input of the direct model


@dataclass(frozen=True)
class ValveConfig:
    """Piezo valve core, eq. (5)."""

    mv: float           # core + actuator mass [kg]
    kv: float           # stiffness [N/m]
    cv: float           # viscous damping [Ns/m]
    force_limit: float  # PZT force limit [N]
    dt: float           # valve / PID step [s]


@dataclass(frozen=True)
class PidGainSet:
    """A fixed set of PID gains, eq. (6)."""

    kp: float   # [N/m]
    ki: float   # [N/(m s)]
    kd: float   # [N s/m]


@dataclass(frozen=True)
class PidConfig:
    """The valve position PID and how its gains are chosen."""

    gains: str                # autotune | paper | manual
    paper: PidGainSet
    manual: PidGainSet
    derivative_filter: float  # N of the derivative low pass Tf = 1/(N wn) [-]
    settling_time: float      # auto-tune target, 2 % settling [s]
    zeta: float               # auto-tune target closed-loop damping [-]


@dataclass(frozen=True)
class LqrConfig:
    """STEP 1, the LQR designed with A(C = c_min)."""

    r: float                      # input weight [1/N^2]
    q_set: str                    # text | paper
    q_text: tuple[float, ...]     # diag Q on [yS, yR, dyS, dyR]
    q_paper: tuple[float, ...]    # diag Q on [yS-yR, dyR, yR, dyS-dyR]


@dataclass(frozen=True)
class KalmanConfig:
    """The LQG's sensor noise and road model."""

    deflection_noise: float       # sensor noise std [m]
    acc_body_noise: float         # [m/s^2]
    acc_wheel_noise: float        # [m/s^2]
    road_velocity_psd: float      # process noise intensity of the road velocity [m^2/s]
    road_correlation_time: float  # the estimator's road returns to its mean with this time [s]
    seed: int                     # sensor noise seed


@dataclass(frozen=True)
class SupervisorConfig:
    """STEPS 2-3: the supervisor's readings of the paper."""

    rate_limit: float   # |dC/dt| limit [(Ns/m)/s]
    c_update: str       # accumulate | offset
    open_mode: str      # instant | rate_limited
    rate_on: str        # command | actual
    gate: str           # crossing | sample
    estimator: str      # full_state | kalman
    kalman: KalmanConfig


@dataclass(frozen=True)
class SkyhookConfig:
    c_sky: float        # wanted force c_sky * dyS [Ns/m]


@dataclass(frozen=True)
class GroundhookConfig:
    c_ground: float     # wanted force -c_ground * dyR [Ns/m]


@dataclass(frozen=True)
class HybridConfig:
    c_sky: float        # [Ns/m]
    c_ground: float     # [Ns/m]
    blend: float        # blend * skyhook + (1 - blend) * groundhook [-]


@dataclass(frozen=True)
class StrategiesConfig:
    """Gains of the other semi-active laws."""

    skyhook: SkyhookConfig
    groundhook: GroundhookConfig
    hybrid: HybridConfig


@dataclass(frozen=True)
class CaseConfig:
    """One scenario: its law and that law's parameter (the only keys that may be absent)."""

    mode: str                   # passive | active | soft | hard | skyhook_onoff | ...
    c: float | None = None      # passive: the fixed damping [Ns/m]
    index: float | None = None  # active: |Vx| gate of the paper's law [m/s]


class Cases(Mapping[str, CaseConfig]):
    """The cases by name, in the configuration's order; immutable and hashable."""

    def __init__(self, items: Mapping[str, CaseConfig]) -> None:
        self._items = dict(items)

    def __getitem__(self, name: str) -> CaseConfig:
        return self._items[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(tuple(self._items.items()))

    def __repr__(self) -> str:
        return f"Cases({self._items!r})"


@dataclass(frozen=True)
class BumpConfig:
    position: float     # start of the Hanning obstacle along the road [m]
    height: float       # [m]
    length: float       # [m]


@dataclass(frozen=True)
class Iso8608Config:
    road_class: str     # A .. H
    length: float       # [m]
    seed: int


@dataclass(frozen=True)
class RoadCsvConfig:
    path: str           # two columns: distance [m], height [m]


@dataclass(frozen=True)
class RoadConfig:
    speed_kmh: float    # [km/h] (the one non-SI unit, as roads are specified)
    profile: str        # bumps | iso8608 | csv
    bumps: tuple[BumpConfig, ...]
    iso8608: Iso8608Config
    csv: RoadCsvConfig

    @property
    def speed(self) -> float:
        """Vehicle speed [m/s]."""
        return self.speed_kmh / 3.6


@dataclass(frozen=True)
class SimulationConfig:
    dt: float           # integration step [s]
    duration: float     # [s]


@dataclass(frozen=True)
class BenchConfig:
    """The bench's timing."""

    tick: float               # plant tick [s]
    controller_period: float  # supervisor period [s], a multiple of the tick
    quantize: bool            # single-process bench: signals as the DBC carries them
    answer_ticks: int         # plant tick k uses the ECU answer to tick k - answer_ticks
    realtime_wait: float      # real time: longest wait past a tick's deadline for that answer [s]
    lockstep_timeout: float   # lockstep: longest wait for that answer [s]
    lockstep_expired_max: int  # lockstep: expired waits after which the run ends, FAIL
    startup_timeout: float    # longest wait for every node's READY heartbeat [s]
    safe_after_cycles: int    # ECU goes safe after this many periods without a valid command


@dataclass(frozen=True)
class VerdictConfig:
    """Limits a bench run must meet to be valid."""

    late_ticks_max_pct: float       # plant ticks later than half a tick [% of ticks]
    answer_timeouts_max_pct: float  # ticks whose wait for the ECU's answer expired [% of ticks]
    frames_lost_max: int            # frames missing from E2E counter gaps, all receivers
    e2e_errors_max: int             # frames with a bad CRC or length, all receivers
    error_frames_max: int           # CAN error frames the runner received
    sim_deviation_max_pct: float    # |RMS body bench / simulation - 1| [%]
    safe_entries_max: int           # ECU SAFE entries in a run without injected faults
    foreign_rate_max_per_s: float   # peak of refused datagrams + frames of ids not in the DBC [1/s]
    foreign_senders_max: int        # frames of DBC ids from an unexpected sender (E2E fails)


@dataclass(frozen=True)
class ReplayConfig:
    """`hil replay`: how far a replayed answer may be from the recorded one and still be equal."""

    gap_tolerance: float         # [m]
    f_valve_tolerance: float     # [N]
    f_pzt_tolerance: float       # [N]
    answer_lag_ticks: int        # PLANT_STATEs an answer may come later than the recorded one's
    heartbeat_period_pct: float  # HEARTBEAT_ECU interval against the recorded median period [%]


@dataclass(frozen=True)
class RegressionConfig:
    """`hil test --baseline`: a measured value that moved more than this is reported."""

    tolerance_pct: float         # [% of the larger of the baseline's and this run's value]


@dataclass(frozen=True)
class BusConfig:
    fd: bool                # CAN FD frames with bit-rate switch
    bitrate: int            # nominal (arbitration) bit rate [bit/s]
    data_bitrate: int       # data-phase bit rate [bit/s]
    max_load: float         # `hil dbc check` fails above this worst-case load [-]


@dataclass(frozen=True)
class Config:
    """The resolved configuration of the bench."""

    vehicle: VehicleConfig
    damper: DamperConfig
    valve: ValveConfig
    pid: PidConfig
    lqr: LqrConfig
    supervisor: SupervisorConfig
    strategies: StrategiesConfig
    cases: Cases
    road: RoadConfig
    simulation: SimulationConfig
    bench: BenchConfig
    verdict: VerdictConfig
    replay: ReplayConfig
    regression: RegressionConfig
    bus: BusConfig


def _optional(tp: Any) -> Any:
    """``X`` of ``X | None``, else None."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        rest = [a for a in typing.get_args(tp) if a is not type(None)]
        return rest[0] if len(rest) == 1 else None
    return None


def from_dict(tp: Any, value: Any) -> Any:
    """The record of type ``tp`` for validated configuration data ``value`` (lists become tuples)."""
    if dataclasses.is_dataclass(tp):
        hints = typing.get_type_hints(tp)
        return tp(**{f.name: from_dict(hints[f.name], value[f.name])
                     for f in dataclasses.fields(tp) if f.name in value})
    if tp is Cases:
        return Cases({name: from_dict(CaseConfig, case) for name, case in value.items()})
    if typing.get_origin(tp) is tuple:
        return tuple(from_dict(typing.get_args(tp)[0], item) for item in value)
    inner = _optional(tp)
    if inner is not None:
        return None if value is None else from_dict(inner, value)
    return value


def as_dict(record: Any) -> Any:
    """The plain data of a record, shaped like ``defaults.yaml`` (absent case keys left out)."""
    if dataclasses.is_dataclass(record):
        return {f.name: as_dict(getattr(record, f.name)) for f in dataclasses.fields(record)
                if getattr(record, f.name) is not None}
    if isinstance(record, Cases):
        return {name: as_dict(case) for name, case in record.items()}
    if isinstance(record, tuple):
        return [as_dict(item) for item in record]
    return record

