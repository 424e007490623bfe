"""Scenario files: a stimulus and a fault timeline in YAML, read by the project's one YAML
reader (:func:`hil.config.read_yaml`: its rule, file:line in every error).

.. code-block:: yaml

    duration: 0.5                       # bench seconds
    stimulus:
      gap_ref: {kind: step, at: 0.05, before: 2.0e-4, after: 7.0e-4}
      mode: 1                           # a number is a constant profile
    faults:
      - {kind: stop, message: GAP_CMD, start: 0.2, duration: 0.05}
      - {kind: counter, message: GAP_CMD, start: 0.3, count: 10, mode: freeze}
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.bench.faults import NODE_KINDS, Fault, FaultError, faults_from_dicts, owner
from hil.bench.stimuli import profile_from_dict
from hil.config import ConfigError, read_yaml
from hil.config import where as line_of
from hil.contract.codec import Codec, load_database

KEYS = ("duration", "stimulus", "faults")
STIMULUS_KEYS = ("gap_ref", "mode", "c_opt")


@dataclass
class Scenario:
    duration: float | None = None
    stimulus: dict[str, Any] = field(default_factory=dict)
    faults: list[Fault] = field(default_factory=list)


def read_scenario(path: str | Path) -> tuple[dict[str, Any], dict]:
    """A scenario file's data (a mapping) and the ``(file, line)`` of each key in it."""
    data, marks = read_yaml(path, "scenario")
    data = data or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a scenario is a mapping with {', '.join(KEYS)}")
    return data, marks


def load_scenario(path: str | Path, codec: Codec | None = None) -> Scenario:
    """Read and validate a scenario.

    Parameters: ``path``, the YAML file; ``codec``, the DBC's (by default the packaged one),
    to check the faults' messages and signals.
    Returns: the :class:`Scenario` (``duration`` in bench seconds or None, ``stimulus`` by
    signal, ``faults``).
    Raises: ``ConfigError`` (exit 2) naming the key and file:line.
    """
    p = Path(path)
    data, lines = read_scenario(p)

    def where(key: str) -> str:
        return line_of(lines, key) or f" ({p})"

    for key in data:
        if key not in KEYS:
            raise ConfigError(f"{key}: unknown key{where(key)}; known here: {', '.join(KEYS)}")
    sc = Scenario()
    if "duration" in data:
        d = data["duration"]
        if not isinstance(d, (int, float)) or isinstance(d, bool) or d <= 0:
            raise ConfigError(f"duration must be a time > 0 s, not {d!r}{where('duration')}")
        sc.duration = float(d)
    stim = data.get("stimulus") or {}
    if not isinstance(stim, dict):
        raise ConfigError(f"stimulus: a mapping of {', '.join(STIMULUS_KEYS)}{where('stimulus')}")
    for key, spec in stim.items():
        if key not in STIMULUS_KEYS:
            raise ConfigError(f"stimulus.{key}: unknown key{where('stimulus.' + key)}; "
                              f"known here: {', '.join(STIMULUS_KEYS)}")
        try:
            sc.stimulus[key] = profile_from_dict(spec, p.parent)
        except ValueError as exc:
            raise ConfigError(f"stimulus.{key}: {exc}{where('stimulus.' + key)}") from None
    items = data.get("faults") or []
    if not isinstance(items, list):
        raise ConfigError(f"faults: a list of faults{where('faults')}")

    def fault_where(i: int, key: str | None) -> str:
        return where(f"faults.{i}.{key}" if key and f"faults.{i}.{key}" in lines else f"faults.{i}")

    try:
        sc.faults = faults_from_dicts(items, codec or Codec(load_database()), fault_where)
    except FaultError as exc:
        raise ConfigError(str(exc)) from None
    return sc


def load_timeline(path: str | Path, codec: Codec, nodes: Iterable[str] = ("plant", "controller", "ecu")
                  ) -> list[Fault]:
    """The fault timeline of ``hil run --faults FILE``: a scenario file with a ``faults:`` list
    only (no stimulus: in ``hil run`` the controller drives the ECU; no duration: ``--duration``
    sets it), each fault on a bench transmitter and each paused / killed node one of ``nodes``.

    Returns: the faults, in the file's order. Raises: ``ConfigError`` (exit 2) with file:line.
    """
    sc = load_scenario(path, codec)
    _, marks = read_scenario(path)

    def where(key: str) -> str:
        return line_of(marks, key) or f" ({path})"

    for key in ("stimulus", "duration"):
        if key in marks:
            raise ConfigError(f"{key}: not for hil run (the controller drives the ECU; --duration "
                              f"sets the length); a faults file has only 'faults'{where(key)}")
    nodes = list(nodes)
    for i, f in enumerate(sc.faults):
        if owner(codec, f) == "ECU":
            raise ConfigError(f"faults.{i}: {f.kind}: {f.message} is sent by the ECU under test; "
                              f"faults go on the bench's transmitters{where(f'faults.{i}')}")
        if f.kind in NODE_KINDS and f.param("node") not in nodes:
            raise ConfigError(f"faults.{i}: {f.kind}: no node {f.param('node')!r} started by this "
                              f"run; known: {', '.join(nodes)}{where(f'faults.{i}')}")
    return sc.faults
