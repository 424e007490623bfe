"""Scenario files: a stimulus and a fault timeline in YAML, validated with file:line in errors.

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

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from hil.bench.faults import Fault, FaultError, faults_from_dicts
from hil.bench.stimuli import profile_from_dict
from hil.config import ConfigError
from hil.contract.codec import Codec, load_database

KEYS = ("duration", "stimulus", "faults")
STIMULUS_KEYS = ("gap_ref", "mode", "c_opt")


@dataclass
class Scenario:
    duration: float | None = None
    stimulus: dict[str, Any] = field(default_factory=dict)
    faults: list[Fault] = field(default_factory=list)


def _lines(text: str, name: str) -> dict[str, int]:
    """The line of every dotted key / list index in ``text``."""
    marks: dict[str, int] = {}

    def walk(n: yaml.Node, path: str) -> None:
        if isinstance(n, yaml.MappingNode):
            for k, v in n.value:
                p = f"{path}.{k.value}" if path else str(k.value)
                marks[p] = k.start_mark.line + 1
                walk(v, p)
        elif isinstance(n, yaml.SequenceNode):
            for i, v in enumerate(n.value):
                p = f"{path}.{i}"
                marks[p] = v.start_mark.line + 1
                walk(v, p)

    node = yaml.compose(text, Loader=yaml.SafeLoader)
    if node is not None:
        walk(node, "")
    return marks


def load_scenario(path: str | Path, codec: Codec | None = None) -> Scenario:
    """Read and validate a scenario; ``ConfigError`` (exit 2) names the key and file:line."""
    p = Path(path)
    try:
        text = p.read_text()
        data = yaml.safe_load(text)
        lines = _lines(text, str(p))
    except OSError as exc:
        raise ConfigError(f"cannot read scenario {p}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML: {exc}") from None

    def where(key: str) -> str:
        line = lines.get(key)
        return f" ({p}:{line})" if line else f" ({p})"

    data = data or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: a scenario is a mapping with {', '.join(KEYS)}")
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
