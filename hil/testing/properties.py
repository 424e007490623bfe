"""What every ECU must do whatever it is sent: properties over one run's frame log, in bus order.

The bench side's frames are judged as the contract's receiver judges them
(:class:`hil.contract.codec.Receiver`, the E2E and length rule of docs/ecu_interface.md): a
PLANT_STATE it accepts is *accepted*; a GAP_CMD it accepts, whose TICK is within
``bench.safe_after_cycles`` of the newest accepted PLANT_STATE's, is *counted* — *valid* if its
MODE is in the DBC's value table and, unless MODE is open, its GAP_REF within the valve's range
(``damper.gap_min`` to ``gap_max``, half a DBC step of tolerance), else *invalid*. Then:

* ``answers`` — the ECU never crashes or stops answering: every accepted PLANT_STATE is answered
  by exactly one ECU_STATUS echoing its TICK, with a good CRC and a counter advanced by one,
  before the next PLANT_STATE;
* ``gap_range`` — every GAP it reports is a number within the valve's travel: above its seat (0:
  a core at or through the seat) and at most ``gap_max`` plus the PID's overshoot
  (:data:`OVERSHOOT` of the range ``gap_min`` to ``gap_max``; a step down may undershoot
  ``gap_min`` as far, and further while VX pushes the core, without touching the seat);
* ``invalid_safe`` — an invalid command leads to SAFE at once: the answer to the next accepted
  PLANT_STATE says SAFE when the last counted command before it was invalid;
* ``watchdog_safe`` — no valid command for ``bench.safe_after_cycles`` accepted PLANT_STATEs:
  the answer to the next one says SAFE;
* ``safe_opens`` — SAFE opens the valve: an answer that is SAFE, as are the answers to the
  :func:`opening_ticks` ticks before it, reports GAP >= 98 % of ``gap_max`` (ECU-S06).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

from hil.bench.observers import Frame
from hil.config_types import Config
from hil.contract import e2e
from hil.contract.codec import Codec, Receiver
from hil.contract.enums import EcuState, Mode, label_of

PROPERTIES = ("answers", "gap_range", "invalid_safe", "watchdog_safe", "safe_opens")
#: The PID's overshoot the GAP range allows, as a share of the valve's range (the auto-tune's
#: ζ = 0.707 gives 4.3 %; the paper's spec, "< 2 ms and ζ = 0.707", admits no more).
OVERSHOOT = 0.05
#: ECU-S06: in SAFE the valve is fully open, GAP >= this share of gap_max.
OPEN_SHARE = 0.98


@dataclass
class Violation:
    tick: int
    prop: str
    text: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def opening_ticks(cfg: Config) -> int:
    """Ticks the valve is given to open fully in SAFE: twice the PID's settling time
    (``pid.settling_time``, 2 % band), in ticks, rounded up, at least one."""
    return max(1, math.ceil(2.0 * cfg.pid.settling_time / cfg.bench.tick))


def check(frames: Iterable[Frame], codec: Codec, cfg: Config,
          messages: Iterable[Any] | None = None, valve: bool = True) -> list[Violation]:
    """The violations of :data:`PROPERTIES` in ``frames`` (a run's frame log, bus order, with the
    raw ``messages`` beside them for the receiver: :attr:`FrameLog.messages`), first first.
    ``valve`` False: not the valve's (``gap_range``, ``safe_opens``) — its inputs were none a
    valve lives through (:class:`hil.testing.fuzz.Physics`)."""
    frames = list(frames)
    raw = list(messages) if messages is not None else [None] * len(frames)
    rx = Receiver(codec, ["PLANT_STATE", "GAP_CMD"])
    half = codec.message("GAP_CMD").get_signal_by_name("GAP_REF").scale / 2
    lo, hi = cfg.damper.gap_min, cfg.damper.gap_max
    span = hi - lo
    window, n_open = cfg.bench.safe_after_cycles, opening_ticks(cfg)
    modes = {int(m) for m in Mode}
    out: list[Violation] = []
    plant_tick: int | None = None
    pending: int | None = None          # the accepted PLANT_STATE awaiting its answer
    answered = 0
    since_valid = 0                     # accepted PLANT_STATEs since the last valid command
    last_counted: bool | None = None    # the last counted command before the next one: valid?
    safe_run = 0                        # consecutive SAFE answers
    ecu_counter: int | None = None
    pending_expect: list[tuple[str, str]] = []

    def close() -> None:
        if pending is not None and answered != 1:
            out.append(Violation(pending, "answers", f"tick {pending}: {answered} answers to an "
                                 "accepted PLANT_STATE, not 1"))

    for f, msg in zip(frames, raw, strict=True):
        if f.name in ("PLANT_STATE", "GAP_CMD"):
            accepted = rx.update(msg, f.t) if msg is not None else None
            if f.name == "PLANT_STATE":
                close()
                pending = None
                if accepted is None:
                    continue
                values = rx.values("PLANT_STATE")
                plant_tick = int(values["TICK"])
                pending, answered = plant_tick, 0
                since_valid += 1
                pending_expect = []
                if last_counted is False:
                    pending_expect.append(("invalid_safe", "the last command before it was invalid"))
                if since_valid > window:
                    pending_expect.append(("watchdog_safe", f"{since_valid - 1} PLANT_STATEs "
                                           "without a valid command before it"))
                last_counted = None
            elif accepted is not None and plant_tick is not None:
                v = rx.values("GAP_CMD")
                if abs(int(v["TICK"]) - plant_tick) > window:
                    continue                                  # stale: ignored
                mode, ref = int(v["MODE"]), float(v["GAP_REF"])
                ok = mode in modes and (mode == Mode.OPEN or lo - half <= ref <= hi + half)
                last_counted = ok
                if ok:
                    since_valid = 0
        elif f.name == "ECU_STATUS" and f.values is not None:
            k, gap, state = int(f.values["TICK"]), f.values["GAP"], int(f.values["STATE"])
            if valve and not (math.isfinite(gap) and 0.0 < gap <= hi + OVERSHOOT * span):
                out.append(Violation(k, "gap_range", f"tick {k}: GAP {gap * 1e6:.4g} µm outside "
                                     f"the valve's travel 0-{(hi + OVERSHOOT * span) * 1e6:.4g} µm"))
            safe_run = safe_run + 1 if state == EcuState.SAFE else 0
            if valve and safe_run > n_open and gap < OPEN_SHARE * hi:
                out.append(Violation(k, "safe_opens", f"tick {k}: SAFE for {safe_run} answers, GAP "
                                     f"{gap * 1e6:.4g} µm < {OPEN_SHARE:.0%} of gap_max"))
            counter_ok = ecu_counter is None or f.counter is None or e2e.counter_delta(
                ecu_counter, f.counter) == 1
            ecu_counter = f.counter if f.counter is not None else ecu_counter
            if k == pending:
                answered += 1
                if not (f.crc_ok and counter_ok):
                    out.append(Violation(k, "answers", f"tick {k}: the answer's "
                                         + ("CRC fails" if not f.crc_ok else "counter did not advance")))
                if answered == 1:
                    for prop, why in pending_expect:
                        if state != EcuState.SAFE:
                            out.append(Violation(k, prop, f"tick {k}: {label_of(EcuState, state)}, "
                                                 f"not safe: {why}"))
            elif plant_tick is None or k != plant_tick:
                out.append(Violation(k, "answers", f"tick {k}: an answer to no accepted "
                                     f"PLANT_STATE (the newest is {plant_tick})"))
    close()
    out.sort(key=lambda v: (v.tick, PROPERTIES.index(v.prop)))
    return out


__all__ = ["OPEN_SHARE", "OVERSHOOT", "PROPERTIES", "Violation", "check", "opening_ticks"]
