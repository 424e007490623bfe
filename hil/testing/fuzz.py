"""Property-based fuzzing of the ECU from the DBC (Hypothesis, of the [test] extra): frame sequences,
valid and not.

:func:`cases` draws a sequence of ticks; each tick is a PLANT_STATE (or none) and GAP_CMDs after
it, every signal drawn from what the DBC says of it — in its range, at and beyond its limits (raw
values up to the bits it has), the labels of its value table and raw values without one — and
each frame's E2E and length drawn too: right, a CRC off, the counter frozen or jumping, too short
or too long; now and then a burst of commands in one tick. :func:`run_case` replays the
sequence into the ECU (:class:`hil.testing.replay.ReplayBench`: the emulated ECU in virtual time,
or one on a bus) and checks :mod:`hil.testing.properties` on what the bus carried. A failing
sequence shrinks (Hypothesis) to a minimal one; :meth:`hil.testing.bench.Result.save` of its run
is a log `hil replay` reproduces: its frames as sent (E2E kept, :mod:`hil.testing.recording`),
the answers it got as the recorded ones.

The first tick's PLANT_STATE is always valid (the ICD says nothing of a command before the ECU
has seen a tick); a PLANT_STATE's TICK is its tick (the time base a replay of the log steps by);
a GAP_CMD's TICK is drawn, stale, ahead or anything. Profiles (``tests/conftest.py``):
``hil-ci``, a few seconds; ``hil-long``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
from cantools.database import Message, Signal
from hypothesis import strategies as st

from hil.config import Config
from hil.contract import e2e
from hil.contract.codec import Codec, Receiver, load_database
from hil.contract.enums import Command
from hil.testing.bench import Result
from hil.testing.properties import Violation, check
from hil.testing.recording import Notes, Recording, control_frame

#: CAN FD's data lengths: a frame of the wrong length is one of these.
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
E2E_KINDS = ("ok", "ok", "ok", "ok", "crc", "freeze", "jump", "length")
MAX_TICKS = 40
BURST = 12


def raw_range(sig: Signal) -> tuple[int, int]:
    """The raw values the signal's bits can hold."""
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def _raw(sig: Signal, physical: float) -> int:
    lo, hi = raw_range(sig)
    return min(max(round((physical - sig.offset) / sig.scale), lo), hi)


def signal_values(sig: Signal) -> st.SearchStrategy[int]:
    """Raw values of ``sig``: mostly in its DBC range, sometimes its limits, beyond them, its
    bits' extremes; for a value table its labels and now and then a raw value without one."""
    lo, hi = raw_range(sig)
    if sig.choices:
        labelled = st.sampled_from(sorted(int(v) for v in sig.choices))
        return st.one_of(labelled, labelled, labelled, st.integers(lo, hi))
    a, b = _raw(sig, sig.minimum), _raw(sig, sig.maximum)
    edges = st.sampled_from(sorted({lo, hi, a, b, a - 1 if a > lo else a, b + 1 if b < hi else b, 0}))
    return st.one_of(st.integers(a, b), st.integers(a, b), st.integers(a, b), edges, st.integers(lo, hi))


@dataclass(frozen=True)
class FrameSpec:
    """One frame drawn: its message, raw signal values and how its E2E / length go wrong."""

    name: str
    raw: tuple[tuple[str, int], ...]
    e2e: str = "ok"          # ok | crc | freeze | jump | length
    arg: int = 1             # crc: the XOR; jump: the extra steps; length: the length


@dataclass(frozen=True)
class Case:
    """A drawn sequence: ``ticks[k]`` the frames sent at tick k (a PLANT_STATE first, or none)."""

    ticks: tuple[tuple[FrameSpec, ...], ...]
    #: drawn within :class:`Physics`: the valve's properties are judged (not only the protocol's)
    physical: bool = True

    def describe(self) -> str:
        return "; ".join(f"{k}: " + (", ".join(f"{f.name}{'' if f.e2e == 'ok' else f'[{f.e2e}]'}"
                                              for f in frames) or "-")
                         for k, frames in enumerate(self.ticks))


class _Frames:
    """The strategies of one message's frames, built once (Hypothesis validates a strategy when
    it is made: made per draw, that was most of a drawn case's time)."""

    def __init__(self, message: Message, e2e_kinds: tuple[str, ...]) -> None:
        self.message = message
        self.signals = [s for s in message.signals if s.name not in ("E2E_CRC", "E2E_COUNTER")]
        self.values = {s.name: signal_values(s) for s in self.signals}
        tick = message.get_signal_by_name("TICK") if "TICK" in self.values else None
        # a command's TICK: mostly the tick it answers; sometimes stale or ahead, or anything
        self.tick_offset = st.one_of(st.just(0), st.just(0), st.just(0), st.integers(-12, 12))
        self.any_tick = st.none() if tick is None else st.one_of(st.none(), st.none(), st.none(),
                                                                  signal_values(tick))
        self.kind = st.sampled_from(e2e_kinds)
        self.args = {"crc": st.integers(1, 255), "jump": st.integers(2, 14),
                     "length": st.sampled_from([n for n in FD_LENGTHS if n != message.length])}

    def draw(self, draw: Any, tick: int, fixed: dict[str, int] | None = None,
             tick_as_is: bool = False) -> FrameSpec:
        raw = []
        for sig in self.signals:
            if fixed and sig.name in fixed:
                value = fixed[sig.name]
            elif sig.name == "TICK":
                anything = None if tick_as_is else draw(self.any_tick)
                value = tick if tick_as_is else (
                    anything if anything is not None else max(0, tick + draw(self.tick_offset)))
            else:
                value = draw(self.values[sig.name])
            raw.append((sig.name, int(value)))
        kind = draw(self.kind)
        arg = draw(self.args[kind]) if kind in self.args else 1
        return FrameSpec(self.message.name, tuple(raw), kind, arg)


@dataclass(frozen=True)
class Physics:
    """What makes a drawn case one a valve could live through (:attr:`Case.physical`): VX
    within the direct model's range (``damper.vx_max``), moving by at most what the DBC's body
    acceleration range allows in a tick; GAP_REF within the valve's range, held for
    :func:`~hil.testing.properties.opening_ticks` ticks at a time."""

    vx_max: float
    dvx: float
    gap_min: float
    gap_max: float
    hold: int

    @classmethod
    def of(cls, cfg: Config, codec: Codec) -> Physics:
        from hil.testing.properties import opening_ticks

        acc = codec.message("PLANT_STATE").get_signal_by_name("ACC_BODY").maximum
        return cls(cfg.damper.vx_max, acc * cfg.bench.tick, cfg.damper.gap_min, cfg.damper.gap_max,
                   opening_ticks(cfg))


def cases(codec: Codec, physics: Physics, max_ticks: int = MAX_TICKS,
          burst: int = BURST) -> st.SearchStrategy[Case]:
    """Sequences of up to ``max_ticks`` ticks (see the module doc), one tick in ten a burst of
    up to ``burst`` commands; about one in two physical."""
    state, command = codec.message("PLANT_STATE"), codec.message("GAP_CMD")
    vx, ref = state.get_signal_by_name("VX"), command.get_signal_by_name("GAP_REF")
    first, states, commands = _Frames(state, ("ok",)), _Frames(state, E2E_KINDS), _Frames(command, E2E_KINDS)
    dvx = st.floats(-physics.dvx, physics.dvx)
    gaps = st.floats(physics.gap_min, physics.gap_max)
    n_ticks, tenth, few, bursts = (st.integers(1, max_ticks), st.integers(0, 9), st.integers(0, 2),
                                   st.integers(0, burst))

    @st.composite
    def draw_case(draw: Any) -> Case:
        n = draw(n_ticks)
        physical = draw(st.booleans())
        v, gap = 0.0, physics.gap_max
        ticks = []
        for k in range(n):
            frames = []
            fixed_state = fixed_cmd = None
            if physical:
                v = min(max(v + draw(dvx), -physics.vx_max), physics.vx_max)
                if k % physics.hold == 0:
                    gap = draw(gaps)
                fixed_state, fixed_cmd = {"VX": _raw(vx, v)}, {"GAP_REF": _raw(ref, gap)}
            if k == 0 or draw(tenth) > 0:      # a tick without PLANT_STATE: 1 in 10
                frames.append((first if k == 0 else states).draw(draw, k, fixed_state, tick_as_is=True))
            n_cmd = draw(bursts if draw(tenth) == 0 else few)
            frames += [commands.draw(draw, k, fixed_cmd) for _ in range(n_cmd)]
            ticks.append(tuple(frames))
        return Case(tuple(ticks), physical)

    return draw_case()


def frames_of(case: Case, codec: Codec) -> dict[int, list[can.Message]]:
    """The frames of ``case``, encoded by the DBC and protected by its E2E (each message's counter
    from 0, advancing by one per frame unless the frame freezes or jumps it)."""
    counters: dict[str, int] = {}
    steps: dict[int, list[can.Message]] = {}
    for k, frames in enumerate(case.ticks):
        out = steps.setdefault(k, [])
        for f in frames:
            message = codec.message(f.name)
            values = dict(f.raw) | {"E2E_CRC": 0, "E2E_COUNTER": 0}
            data = bytearray(message.encode(values, scaling=False, padding=False, strict=False))
            previous = counters.get(f.name)
            count = (0 if previous is None else previous + 1) if f.e2e not in ("freeze", "jump") else (
                (previous or 0) if f.e2e == "freeze" else (previous or 0) + f.arg)
            count %= e2e.COUNTER_MODULO
            counters[f.name] = count
            e2e.protect(data, codec.data_id(f.name), count)
            if f.e2e == "crc":
                data[e2e.CRC_BYTE] ^= f.arg
            elif f.e2e == "length":
                data = (data + bytearray(64))[:f.arg]
            out.append(can.Message(arbitration_id=message.frame_id, is_extended_id=False,
                                   is_fd=True, bitrate_switch=True, data=bytes(data)))
    return steps


def recording_of(case: Case, codec: Codec, stop: bool = True, start_counter: int = 0) -> Recording:
    """``case`` as a recording without answers, between a BENCH_CONTROL start and stop: what
    :class:`ReplayBench` replays; ``stop`` False: no stop (an ECU on a bus runs on between the
    cases of a session, as between the runs of `hil test`; its START then takes
    ``start_counter``, one more each case, or its receiver would drop it as repeated). On a bus
    the bench waits for an
    answer to each tick whose PLANT_STATE the contract's receiver accepts."""
    steps = frames_of(case, codec)
    steps[0].insert(0, control_frame(codec, Command.START, start_counter % e2e.COUNTER_MODULO))
    if stop:
        steps[len(case.ticks) - 1].append(control_frame(codec, Command.STOP,
                                                        (start_counter + 1) % e2e.COUNTER_MODULO))
    # the ticks whose PLANT_STATE the contract's receiver accepts: a conforming ECU answers those
    rx = Receiver(codec, ["BENCH_CONTROL", "PLANT_STATE"])
    accepted = {k for k, frames in steps.items() for m in frames if rx.update(m, 0.0) == "PLANT_STATE"}
    return Recording(Path("<fuzz>"), steps, _empty_log(codec), Notes(), len(case.ticks), None,
                     accepted)


def _empty_log(codec: Codec) -> Any:
    from hil.bench.observers import FrameLog

    return FrameLog(codec)


class Fuzzer:
    """Runs drawn cases into one ECU (``ecu``, ``bus``, ``defect`` as for the test bench) on one
    :class:`~hil.testing.replay.ReplayBench`, made once."""

    def __init__(self, cfg: Config, ecu: str = "emulated", bus: str | None = None,
                 defect: str | None = None) -> None:
        from hil.testing.replay import ReplayBench

        self.cfg = cfg
        self.codec = Codec(load_database())
        self.bench = ReplayBench(recording_of(Case(((),)), self.codec), cfg, ecu=ecu, bus=bus,
                                 defect=defect)
        self.runs = 0
        self.physics = Physics.of(cfg, self.codec)

    def cases(self, max_ticks: int = MAX_TICKS, burst: int = BURST) -> st.SearchStrategy[Case]:
        return cases(self.codec, self.physics, max_ticks, burst)

    def run(self, case: Case) -> tuple[Result, list[Violation]]:
        """``case`` into the ECU: the run and the properties it broke (none: it held them all)."""
        self.bench.load(recording_of(case, self.codec, stop=self.bench.in_process,
                                     start_counter=0 if self.bench.in_process else self.runs))
        result = self.bench.run()
        self.runs += 1
        return result, check(result.log.frames, self.codec, self.cfg, result.log.messages,
                             valve=case.physical)


__all__ = ["Case", "FrameSpec", "Fuzzer", "Physics", "cases", "frames_of", "recording_of", "signal_values"]
