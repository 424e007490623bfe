"""One configuration for everything: packaged YAML defaults, a user file, ``--set`` overrides.

The defaults file is also the schema: a key that is not in it is unknown, a value must have the
type of its default (an int is accepted where a float is expected), and list items of a list of
mappings follow its first item. Errors name the dotted key, and the file and line where known.
Once valid, the data is built once into the frozen records of :mod:`hil.config_types`
(:class:`Config`); nothing reads or changes the YAML's dicts after that.
"""

from __future__ import annotations

import copy
import functools
import math
import re
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from hil.config_types import Config, as_dict, from_dict

Tree = dict[str, Any]    # configuration data as YAML gives it, before it is typed

ENUMS: dict[str, tuple[str, ...]] = {
    "pid.gains": ("autotune", "paper", "manual"),
    "lqr.q_set": ("text", "paper"),
    "supervisor.c_update": ("accumulate", "offset"),
    "supervisor.open_mode": ("instant", "rate_limited"),
    "supervisor.estimator": ("full_state", "kalman"),
    "supervisor.gate": ("crossing", "sample"),
    "supervisor.rate_on": ("command", "actual"),
    "road.profile": ("bumps", "iso8608", "csv"),
    "road.iso8608.road_class": tuple("ABCDEFGH"),
    "cases.*.mode": ("passive", "active", "soft", "hard", "skyhook_onoff", "skyhook",
                     "groundhook", "hybrid", "hybrid_sum", "lqr_clipped"),
}
# Keys that may be zero or negative; every other number must be > 0.
SIGNED_OR_ZERO = {"road.bumps.*.position", "road.iso8608.seed", "supervisor.kalman.seed",
                  "strategies.hybrid.blend",
                  "pid.paper.kp", "pid.paper.ki", "pid.paper.kd",
                  "pid.manual.kp", "pid.manual.ki", "pid.manual.kd",
                  "verdict.answer_timeouts_max_pct", "verdict.frames_lost_max",
                  "verdict.e2e_errors_max", "verdict.error_frames_max", "verdict.safe_entries_max",
                  "verdict.foreign_senders_max", "replay.answer_lag_ticks"}
# Mappings whose keys are user-chosen names (new scenarios), each shaped like the first entry.
OPEN_MAPPINGS = {"cases"}
MAX_FILE_BYTES = 1_000_000   # a configuration is a few kB; refuse anything this large unread
MAX_NODES = 20_000           # YAML nodes after alias expansion (a "billion laughs" file is refused)
#: Most fixed sub-steps of ``simulation.dt`` (plant RK4) or ``valve.dt`` (ECU PID) in one
#: ``bench.tick``: a step costs about 0.5 µs, so 1000 of them take half of a 1 ms tick; a
#: shorter step is not a bench that keeps real time (and its per-run arrays grow with it).
MAX_SUB_STEPS = 1000


class _Loader(yaml.SafeLoader):
    """YAML 1.1 wants a sign in exponents (``1e-3`` is a float, ``1.14e6`` a string): accept both."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^[-+]?(?:[0-9][0-9_]*)?(?:\.[0-9_]*)?(?:[eE][-+]?[0-9]+)$
               |^[-+]?(?:[0-9][0-9_]*)\.[0-9_]*$|^[-+]?\.[0-9_]+$|^[-+]?\.(?:inf|Inf|INF)$
               |^\.(?:nan|NaN|NAN)$""", re.X),
    list("-+0123456789."))


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key."""


Where = tuple[str, int]   # (file name, line number)


def _where(mark: Where | None) -> str:
    return f" ({mark[0]}:{mark[1]})" if mark is not None else ""


def _yaml_error(name: str, exc: yaml.YAMLError) -> ConfigError:
    text = " ".join(str(exc).split())
    return ConfigError(f"{name}: not valid YAML: {text}")


def _compose(text: str, name: str) -> tuple[Any, dict[str, Where]]:
    """Parse YAML keeping the line of every dotted key, for error messages.

    Safe YAML only (no ``!!python`` tags); a recursive alias, or aliases that expand to more
    than ``MAX_NODES`` nodes, are refused before anything walks the data.
    """
    try:
        node = yaml.compose(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise _yaml_error(name, exc) from None
    marks: dict[str, Where] = {}
    visits = 0

    def walk(n: yaml.Node, path: str, above: frozenset[int]) -> None:
        nonlocal visits
        visits += 1
        if visits > MAX_NODES:
            raise ConfigError(f"{name}: more than {MAX_NODES} values once its aliases are expanded")
        if id(n) in above:
            raise ConfigError(f"{path}: a recursive alias ({name}:{n.start_mark.line + 1})")
        inner = above | {id(n)}
        if isinstance(n, yaml.MappingNode):
            for k, v in n.value:
                p = f"{path}.{k.value}" if path else str(k.value)
                marks[p] = (name, k.start_mark.line + 1)
                walk(v, p, inner)
        elif isinstance(n, yaml.SequenceNode):
            for i, v in enumerate(n.value):
                p = f"{path}.{i}"
                marks[p] = (name, v.start_mark.line + 1)
                walk(v, p, inner)

    if node is not None:
        walk(node, "", frozenset())
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise _yaml_error(name, exc) from None
    return data, marks


def defaults() -> Tree:
    """The packaged defaults: the paper's values and the documented choices (a fresh copy)."""
    return copy.deepcopy(_packaged_defaults())


@functools.lru_cache(maxsize=1)
def _packaged_defaults() -> Tree:
    """defaults.yaml parsed once per process: it is package data, and every :func:`load` and
    :func:`override` starts from it (a process that loads many configurations, as a test session
    or a sweep does, spent most of each load parsing it again)."""
    text = resources.files("hil").joinpath("defaults.yaml").read_text()
    return _compose(text, "defaults.yaml")[0]


def _pattern(path: str) -> str:
    parts = ["*" if part.isdigit() else part for part in path.split(".")]
    if len(parts) > 1 and parts[0] in OPEN_MAPPINGS:
        parts[1] = "*"                  # a user-named entry: cases.<name>.mode -> cases.*.mode
    return ".".join(parts)


def _merge(base: Any, over: Any, schema: Any, path: str, marks: dict[str, Where]) -> Any:
    """Merge ``over`` into ``base`` after checking it against ``schema`` (a default value)."""
    where = _where(marks.get(path))
    if isinstance(schema, dict):
        if not isinstance(over, dict):
            raise ConfigError(f"{path}: expected a mapping, got {over!r}{where}")
        out = dict(base) if isinstance(base, dict) else {}
        open_map = path in OPEN_MAPPINGS
        for key, value in over.items():
            sub = f"{path}.{key}" if path else str(key)
            if key in schema:
                out[key] = _merge(out.get(key), value, schema[key], sub, marks)
            elif open_map:   # a new entry may use any key of the default entries
                template = {k: v for entry in schema.values() for k, v in entry.items()}
                out[key] = _merge(out.get(key), value, template, sub, marks)
            else:
                known = ", ".join(sorted(map(str, schema)))
                raise ConfigError(f"{sub}: unknown key{_where(marks.get(sub))}; known here: {known}")
        return out
    if isinstance(schema, list):
        if not isinstance(over, list):
            raise ConfigError(f"{path}: expected a list, got {over!r}{where}")
        if schema and isinstance(schema[0], dict):
            return [_merge(None, item, schema[0], f"{path}.{i}", marks)
                    for i, item in enumerate(over)]
        if len(over) != len(schema):
            raise ConfigError(f"{path}: expected {len(schema)} values, got {len(over)}{where}")
        return [_merge(None, item, schema[0], f"{path}.{i}", marks) for i, item in enumerate(over)]
    return _scalar(over, schema, path, where)


def _scalar(value: Any, schema: Any, path: str, where: str) -> Any:
    if isinstance(schema, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}{where}")
        return value
    if isinstance(schema, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}{where}")
        if isinstance(schema, int) and not isinstance(value, int):
            raise ConfigError(f"{path}: expected a whole number, got {value!r}{where}")
        if not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}{where}")
        return float(value) if isinstance(schema, float) else value
    if isinstance(schema, str):
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected text, got {value!r}{where}")
        return value
    return value


def _check_values(cfg: Tree, marks: dict[str, Where]) -> None:
    def walk(node: Any, path: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{path}.{k}" if path else k)
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, f"{path}.{i}")
        else:
            pat = _pattern(path)
            where = _where(marks.get(path))
            allowed = ENUMS.get(pat)
            if allowed is not None and node not in allowed:
                raise ConfigError(f"{path}: {node!r} is not one of {', '.join(allowed)}{where}")
            if (isinstance(node, (int, float)) and not isinstance(node, bool)
                    and pat not in SIGNED_OR_ZERO and not node > 0):
                raise ConfigError(f"{path}: must be > 0, got {node!r}{where}")

    walk(cfg, "")
    d = cfg["damper"]
    pairs = [("damper.c_min", d["c_min"], "damper.c_max", d["c_max"]),
             ("damper.gap_min", d["gap_min"], "damper.gap_max", d["gap_max"]),
             ("damper.stem_diameter", d["stem_diameter"], "damper.seat_diameter", d["seat_diameter"]),
             ("damper.c0", d["c0"], "damper.c_max", d["c_max"])]
    for lo_key, lo, hi_key, hi in pairs:
        if not lo < hi:
            raise ConfigError(f"{lo_key} ({lo}) must be smaller than {hi_key} ({hi})"
                              f"{_where(marks.get(lo_key))}")
    if d["c0"] > d["c_min"]:
        raise ConfigError(f"damper.c0 ({d['c0']}) must not exceed damper.c_min ({d['c_min']})")
    b = cfg["bench"]
    for key in ("controller_period",):
        ratio = b[key] / b["tick"]
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(f"bench.{key} ({b[key]}) must be a whole multiple of bench.tick "
                              f"({b['tick']}){_where(marks.get('bench.' + key))}")
    for key in ("simulation.dt", "valve.dt"):
        section, name = key.split(".")
        dt = cfg[section][name]
        if not b["tick"] / MAX_SUB_STEPS <= dt <= b["tick"]:
            raise ConfigError(f"{key} ({dt:g} s) gives {b['tick'] / dt:.3g} sub-steps per bench.tick "
                              f"({b['tick']:g} s): 1 to {MAX_SUB_STEPS} are allowed, a step from "
                              f"{b['tick'] / MAX_SUB_STEPS:g} to {b['tick']:g} s{_where(marks.get(key))}")
    for i, bump in enumerate(cfg["road"]["bumps"]):
        if bump["position"] < 0:
            raise ConfigError(f"road.bumps.{i}.position: must be >= 0, got {bump['position']}")
    for name, case in cfg["cases"].items():
        if "mode" not in case:
            raise ConfigError(f"cases.{name}.mode: required")
        need = {"passive": "c", "active": "index"}.get(case["mode"])
        if need is not None and need not in case:
            raise ConfigError(f"cases.{name}.{need}: required when mode is {case['mode']}")
    if not 0.0 <= cfg["strategies"]["hybrid"]["blend"] <= 1.0:
        raise ConfigError("strategies.hybrid.blend: must be in [0, 1]")
    if cfg["road"]["profile"] == "csv" and not cfg["road"]["csv"]["path"]:
        raise ConfigError("road.csv.path: required when road.profile is csv")


def parse_value(raw: str) -> Any:
    """A value as ``--set`` reads it (YAML, exponents without a sign are floats)."""
    try:   # through _compose: no tags, no recursive or exploding aliases
        return _compose(raw, "--set")[0] if raw.strip() else ""
    except ConfigError:
        return raw


def _parse_set(item: str) -> tuple[str, Any]:
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected dotted.key=value")
    key, raw = item.split("=", 1)
    return key.strip(), parse_value(raw)


def _deep_update(base: Any, over: Any) -> Any:
    if isinstance(base, dict) and isinstance(over, dict):
        return {**base, **{k: _deep_update(base.get(k), v) for k, v in over.items()}}
    return over


def _nest(key: str, value: Any, current: Tree) -> Any:
    """Turn ``a.b.0.c=v`` into an override tree, copying lists from ``current``."""
    parts = key.split(".")

    def build(node: Any, i: int) -> Any:
        if i == len(parts):
            return value
        part = parts[i]
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ConfigError(f"--set {key}: {'.'.join(parts[:i])} has no item {part!r} "
                                  f"(it has {len(node)})")
            out = copy.deepcopy(node)
            out[int(part)] = _deep_update(out[int(part)], build(node[int(part)], i + 1))
            return out
        child = node.get(part) if isinstance(node, dict) else None
        return {part: build(child, i + 1)}

    return build(current, 0)


def read_yaml(path: str | Path, what: str) -> tuple[Any, dict[str, Where]]:
    """The one YAML reader of the project (the configuration, scenario and fault files): the
    file at ``path`` (``what`` names it in errors: ``--config``, ``scenario``) as data and the
    ``(file, line)`` of every dotted key and list index, under one rule — at most
    :data:`MAX_FILE_BYTES`, UTF-8, safe YAML only, exponents with or without a sign are floats
    (``1e-3``), no recursive or exploding aliases. ``ConfigError`` (exit 2) otherwise."""
    p = Path(path)
    try:
        if p.stat().st_size > MAX_FILE_BYTES:
            raise ConfigError(f"{what} {p}: {p.stat().st_size} bytes; a file of this kind is "
                              f"at most {MAX_FILE_BYTES} bytes")
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"{what} {p}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} {p}: not UTF-8 text (byte {exc.start})") from None
    return _compose(text, str(p))


def where(marks: dict[str, Where], key: str) -> str:
    """`` (file:line)`` of ``key`` as :func:`read_yaml` found it, or ``""``."""
    return _where(marks.get(key))


def load(path: str | Path | None = None, sets: list[str] | None = None) -> Config:
    """Resolve the configuration: defaults, then ``path`` (any subset of keys), then ``sets``;
    validated, then built into the frozen :class:`Config`."""
    schema = defaults()
    cfg = copy.deepcopy(schema)
    marks: dict[str, Where] = {}
    if path is not None:
        over, marks = read_yaml(path, "--config")
        over = {} if over is None else over   # an empty file changes nothing
        cfg = _merge(cfg, over, schema, "", marks)
    for item in sets or []:
        key, value = _parse_set(item)
        cfg = _merge(cfg, _nest(key, value, cfg), schema, "", {})
    _check_values(cfg, marks)
    return from_dict(Config, cfg)


def override(cfg: Config, values: dict[str, Any]) -> Config:
    """A new ``cfg`` with dotted keys set to ``values`` (already typed, as a sweep produces
    them), checked like ``--set``."""
    schema = defaults()
    out = as_dict(cfg)
    for key, value in values.items():
        out = _merge(out, _nest(key, value, out), schema, "", {})
    _check_values(out, {})
    return from_dict(Config, out)


def dump(cfg: Config) -> str:
    """The resolved configuration as YAML, loadable again with ``--config``."""
    return yaml.safe_dump(as_dict(cfg), sort_keys=False, default_flow_style=None, width=100)


def sub_steps(period: float, max_step: float) -> int:
    """Whole sub-steps no longer than ``max_step`` in one ``period`` (plant RK4, ECU PID)."""
    return math.ceil(period / max_step - 1e-9)
