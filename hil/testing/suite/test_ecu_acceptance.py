"""The ECU acceptance suite of `hil test`, written with the pytest plugin like a user's test.

Every test runs the ECU on the bench (plant + GAP_REF stimulus) and checks requirements of
:mod:`hil.testing.requirements` through ``hil.check``: measured value, limit, verdict.

In lockstep every limit is exact. In real time the emulated ECU is a process on this machine, and
no process is on time when the machine is not: a watch beside each run
(:class:`hil.testing.machine.MachineWatch`, ``result.machine``) records the machine's stalls on
the ECU's CPU. The time an answer spent inside them is the machine's, not counted against the ECU
(ECU-T02, ECU-T04); the timing requirements then allow what the watch's late wake-ups during the
run would give in as many cycles (:func:`_allowance`); the notes say both.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil import Step
from hil.bench.observers import answer_cycle_violations
from hil.contract.enums import EcuFault, EcuState, NodeState, label_of
from hil.testing.suite.gates import answering

GAP_LOW, GAP_HIGH = 150e-6, 200e-6    # a 50 µm step inside the valve's range (ECU-M02)
STEP_AT = 0.05
FAULT_AT, FAULT_FOR = 0.10, 0.05
RUN = 0.20
CLEAN_RUN = 0.35      # at least three HEARTBEAT_ECU periods, in real time too
#: The tester beside the clean run: ReadDataByIdentifier GAP, GAP_REF, STATE every 10 ms.
TESTER_PERIOD = 0.01
LIVE_READ = bytes.fromhex("22010001010102")
C_OPT_AT, C_OPT_BEFORE, C_OPT_AFTER = 0.2, 900.0, 4000.0   # ECU-C05: a step the ECU ignores
#: The babbling node's rate [frames/s] (ECU-B01), in lockstep and in real time: on the embedded
#: bus each frame costs the bench process (its sender and its log) and the kernel some 50 µs,
#: so in real time, beside the bench's own 1 kHz, a 2-core machine carries 2.5 kHz of babble;
#: 10 kHz makes the bench miss its ticks and the run is not judged.
BABBLE_RATE = {False: 10000.0, True: 2500.0}


@pytest.fixture(scope="module")
def clean(bench_factory):
    """One run without faults: a GAP_REF step, then held; a diagnostic tester reads live data
    at 100 Hz all along (ReadDataByIdentifier GAP, GAP_REF, STATE): it must cost the ECU none of
    its answers (ECU-T01, T02)."""
    bench = bench_factory()
    bench.stimulate(gap_ref=Step(at=STEP_AT, before=GAP_LOW, after=GAP_HIGH),
                    c_opt=Step(at=C_OPT_AT, before=C_OPT_BEFORE, after=C_OPT_AFTER))
    for k in range(round(CLEAN_RUN / TESTER_PERIOD)):
        bench.diagnose(k * TESTER_PERIOD, LIVE_READ, f"live_{k}")
    return bench.run(CLEAN_RUN)


def test_tester_beside_the_loop(clean, hil):
    """The 100 Hz tester of the clean run got every answer within P2 (ECU-D13), while the loop
    kept its answers (ECU-T01, T02: test_answers_every_plant_state)."""
    from hil.contract.diagnostics import load_description

    p2 = load_description().p2
    sent = [e for e in clean.diagnostics if e.sent is not None]
    late = [e.label for e in sent if e.final_latency is None or e.final_latency > p2]
    hil.check("ECU-D13", len(late), 0, unit="live reads unanswered within P2",
              note=f"{len(sent)} reads at {1 / TESTER_PERIOD:g} Hz; worst "
                   f"{max((e.final_latency or 0.0) for e in sent) * 1e3:.2g} ms")


def _cycles(result, n: float) -> float:
    return n * result.cfg.bench.tick


def _allowance(result, cycles: int, per_late: int = 1) -> tuple[int, str]:
    """``(violations allowed, the machine's figures for the note)`` of a timing requirement over
    ``cycles`` cycles, each late wake-up costing ``per_late`` violations: none without a watch
    of the machine (lockstep, an external ECU); in real time what the watch's late wake-ups
    during ``result`` give (:meth:`~hil.testing.machine.LoopLatency.allowance`)."""
    if result.machine is None:
        return 0, ""
    return result.machine.loop.allowance(cycles, per_late), result.machine.describe()


def _answered_at(result, message: str = "ECU_STATUS") -> np.ndarray:
    """When each frame's period was, on the bench time base: its TICK x the tick. In lockstep
    that is when it came; in real time it leaves each answer's latency out (judged by ECU-T02)."""
    return result.signal(f"{message}.TICK")[1] * result.cfg.bench.tick


def test_answers_every_plant_state(clean, hil):
    hil.figure(clean, "clean run: GAP_REF step")
    answering(clean, hil)
    lat = clean.observations.latency
    tick = _cycles(clean, 1)
    # Extra answers first: they do not depend on the machine, and an ECU that babbles is named for
    # it even when its extra frames also make its answers late (seen in real time beside a hog).
    hil.check("ECU-T01", lat["extra"], 0, unit="extra answers")
    if clean.machine is None:
        late = sum(1 for v in lat["answers_s"].values() if v >= tick)
        hil.check("ECU-T02", lat["max_s"], tick, "<", unit="s",
                  note=f"latency PLANT_STATE k -> ECU_STATUS k; {late} of {lat['answered']} answers "
                       "a tick or more late (charged here only: the other requirements count on "
                       "the ticks answered)")
    else:
        own = clean.observations.machine["own_s"]
        late = [k for k, v in lat["answers_s"].items() if v >= tick]
        mine = [k for k in late if own.get(k, lat["answers_s"][k]) >= tick]
        allowed, machine = _allowance(clean, len(lat["answers_s"]))
        worst = "none answered" if lat["max_s"] is None else f"worst answer {1e3 * lat['max_s']:.2g} ms"
        hil.check("ECU-T02", len(mine), allowed,
                  unit="answers a tick or more after their PLANT_STATE",
                  note=f"real time: {len(late) - len(mine)} of {len(late)} late answers attributed "
                       f"to the machine (late by its stalls alone, not counted); <= {allowed}, "
                       f"{machine}; {worst}")
    # (after ECU-T02: an answer later than the run's end is unanswered, and late, which says why)
    hil.check("ECU-T01", lat["unanswered"], 0, unit="ticks unanswered")


def test_tracks_gap_ref_step(clean, hil):
    answering(clean, hil)
    _, gap = clean.signal("ECU_STATUS.GAP")
    t = _answered_at(clean)
    band = 0.02 * (GAP_HIGH - GAP_LOW)
    after = t >= STEP_AT
    outside = after & (np.abs(gap - GAP_HIGH) > band)
    last_out = t[outside].max() if outside.any() else STEP_AT - _cycles(clean, 1)
    tick = _cycles(clean, 1)
    settle = round((last_out + tick - STEP_AT) / tick) * tick   # first sample in band, for good
    hil.check("ECU-M02", settle, clean.cfg.pid.settling_time, unit="s",
              note="2 % band of the step")
    # ECU-C01: GAP_CMD k - 1, the newest, is applied in the period PLANT_STATE k releases: the
    # answer to the step's tick + 1 has left GAP_LOW already
    k = round(STEP_AT / tick)
    moved = t[(t > STEP_AT) & (np.abs(gap - GAP_LOW) > band)]
    hil.check("ECU-C01", None if moved.size == 0 else round(moved[0] / tick) - k, 1, "==",
              unit="ticks", note="from the GAP_CMD with the step to the first answer that moved")
    # ECU-C05: C_OPT steps while GAP_REF is held; the valve stays in the band
    held = (t >= C_OPT_AT) & (t < CLEAN_RUN)
    hil.check("ECU-C05", int(np.count_nonzero(held & (np.abs(gap - GAP_HIGH) > band))), 0,
              unit="answers off the 2 % band", note=f"C_OPT {C_OPT_BEFORE:g} -> {C_OPT_AFTER:g} "
                                                    "Ns/m: not used by the ECU")


def test_power_up_and_stop(clean, hil):
    """ECU-S01..S04 and S08 from the clean run's first answers and its end."""
    answering(clean, hil)
    _, ticks = clean.signal("ECU_STATUS.TICK")
    _, state = clean.signal("ECU_STATUS.STATE")
    _, fault = clean.signal("ECU_STATUS.FAULT")
    _, gap = clean.signal("ECU_STATUS.GAP")
    hil.check("ECU-S01", int(np.count_nonzero(state == EcuState.INIT)), 0,
              unit="answers with STATE init")
    first = np.flatnonzero(ticks == 0)
    hil.check("ECU-S02", first.size, 1, "==", unit="answers to PLANT_STATE 0",
              note="READY by the run's start (power-up done on the first timer tick)")
    # (on a bus the ECU runs on between a session's runs: READY only before its first)
    if first.size and clean.stopped:
        i = first[0]
        hil.check("ECU-S04", float(state[i] == EcuState.READY and fault[i] == EcuFault.NONE), 1.0,
                  "==", note=f"answer 0: STATE {label_of(EcuState, int(state[i]))}, FAULT "
                             f"{label_of(EcuFault, int(fault[i]))}: ready, none")
        hil.check("ECU-S04", gap[i] / clean.cfg.damper.gap_max, 0.98, ">=",
                  note="GAP / gap_max of answer 0: the open valve")
    if clean.stopped:
        active = ticks[state == EcuState.ACTIVE]
        hil.check("ECU-S03", int(active.min()) if active.size else None, 1, "==", unit="tick",
                  note="first ACTIVE answer: the one after GAP_CMD 0")
        seq = clean.observations.nodes["ECU"]["states"]
        hil.check("ECU-S08", float(bool(seq) and seq[-1] == NodeState.STOPPED), 1.0, "==",
                  note="HEARTBEAT_ECU STATE stopped after BENCH_CONTROL stop")


# Each way of losing valid commands: (fault, SAFE reason the ECU must give).
LOSSES = {
    "ECU-S05": (dict(kind="stop", message="GAP_CMD"), "command_timeout"),
    "ECU-E03": (dict(kind="crc", message="GAP_CMD"), "command_timeout"),
    "ECU-E05": (dict(kind="counter", message="GAP_CMD", mode="freeze"), "command_timeout"),
    "ECU-C04": (dict(kind="signal_override", message="GAP_CMD", signal="GAP_REF", value=1.5e-3),
                "command_invalid"),
    # TICK 0 is far more than N ticks from the plant's at the fault start: stale at once
    "ECU-C03": (dict(kind="signal_override", message="GAP_CMD", signal="TICK", value=0.0),
                "command_timeout"),
}


def _reaction_limit(result, cycles: int) -> tuple[float, str]:
    """``cycles`` ticks [s], plus in real time one tick per late wake-up allowed in them: the
    ECU counts PLANT_STATE frames as they come, and one late wake-up of the ECU puts the last
    valid GAP_CMD behind the next PLANT_STATE."""
    extra, figures = _allowance(result, cycles)
    return _cycles(result, cycles + extra), figures and f"+{extra} ticks, {figures}"


def _timed(bench, allowed: str) -> str:
    if bench.clock != "realtime":
        return ""
    return "; real time: timed on the ticks answered" + (f", {allowed}" if allowed else "")


@pytest.mark.parametrize("requirement", list(LOSSES))
def test_goes_safe(bench, hil, requirement):
    spec, reason = LOSSES[requirement]
    spec = dict(spec)
    bench.stimulate(gap_ref=GAP_LOW)
    fault = bench.inject(spec.pop("kind"), FAULT_AT, spec.pop("message"), duration=FAULT_FOR, **spec)
    r = bench.run(RUN)
    reaction = next(x for x in r.observations.reactions if x["fault"] == fault.label)
    hil.figure(r, f"{requirement}: {fault.label}")
    answering(r, hil)
    limit, allowed = _reaction_limit(r, r.cfg.bench.safe_after_cycles + 1)
    hil.check(requirement, reaction["safe_after_s"], limit, unit="s",
              note=f"SAFE reason {reaction['reason']}" + _timed(bench, allowed))
    hil.check("ECU-S06", 1.0 if reaction["reason"] == reason else 0.0, 1.0, "==",
              note=f"FAULT {reaction['reason']}, expected {reason}")
    start, end = r.fault_window(fault.label)
    _, gap = r.signal("ECU_STATUS.GAP")
    _, fault_sig = r.signal("ECU_STATUS.FAULT")
    _, state = r.signal("ECU_STATUS.STATE")
    t = _answered_at(r)
    at_end = np.flatnonzero(t < end)[-1]
    gap_max = r.cfg.damper.gap_max
    hil.check("ECU-S06", gap[at_end] / gap_max, 0.98, ">=", note="GAP / gap_max at fault end")
    safe = state == EcuState.SAFE
    hil.check("ECU-S06", int(np.count_nonzero(safe & (fault_sig == EcuFault.NONE))), 0,
              unit="SAFE frames with FAULT none")


def test_leaves_safe(bench, hil):
    bench.stimulate(gap_ref=GAP_LOW)
    fault = bench.inject("stop", FAULT_AT, "GAP_CMD", duration=FAULT_FOR)
    r = bench.run(RUN)
    start, end = r.fault_window(fault.label)
    _, state = r.signal("ECU_STATUS.STATE")
    t = _answered_at(r)
    hil.figure(r, "recovery after silence")
    answering(r, hil)
    # Leaving SAFE is measured only where SAFE was entered: an ECU that never went SAFE during
    # the fault has nothing to leave, and its S07 is a FAIL (measured: none), not a pass.
    entered = np.flatnonzero((t >= start) & (t <= end) & (state == EcuState.SAFE))
    back = t[(t >= end) & (state == EcuState.ACTIVE)]
    limit, allowed = _reaction_limit(r, 2)
    hil.check("ECU-S07", back[0] - end if back.size and entered.size else None, limit, unit="s",
              note=("the first valid GAP_CMD after the fault, one pipeline tick"
                    if entered.size else "SAFE never entered during the fault: nothing left")
              + _timed(bench, allowed))


def test_heartbeat(clean, hil):
    answering(clean, hil)
    cyc = clean.observations.cycles.get("HEARTBEAT_ECU", {})
    cycle = cyc.get("cycle_ms")
    p50 = cyc.get("period_ms", {}).get("p50")
    hil.check("ECU-T03", None if p50 is None else abs(p50 / cycle - 1) * 100, 10.0, unit="%",
              note="median period against GenMsgCycleTime")
    seq = clean.observations.nodes["ECU"]["states"]
    order = [NodeState.INIT, NodeState.READY, NodeState.RUNNING, NodeState.STOPPED]
    ranks = [order.index(s) if s in order else -1 for s in seq]
    monotone = all(a < b for a, b in zip(ranks, ranks[1:], strict=False)) and min(ranks) >= 0
    # on a bus the ECU runs on between the session's runs: STOPPED comes at the session end
    ended = seq[-1] == NodeState.STOPPED or not clean.stopped
    ok = monotone and NodeState.RUNNING in seq and ended
    hil.check("ECU-T03", 1.0 if ok else 0.0, 1.0, "==",
              note="sequence " + " -> ".join(label_of(NodeState, s) for s in seq))


def test_own_frames_e2e(clean, hil):
    answering(clean, hil)
    for name in ("ECU_STATUS", "HEARTBEAT_ECU"):
        e = clean.observations.e2e.get(name, {})
        hil.check("ECU-E01", e.get("crc_errors"), 0, unit=f"{name} CRC errors")
        hil.check("ECU-E02", e.get("sequence_errors"), 0, unit=f"{name} counter errors")


def test_force_limit(bench, hil):
    gap_max = bench.cfg.damper.gap_max
    gap_min = bench.cfg.damper.gap_min
    bench.stimulate(gap_ref=Step(at=0.02, before=gap_min, after=gap_max))   # the hardest step
    r = bench.run(0.08)
    answering(r, hil)
    f = r["ECU_STATUS.F_PZT"]
    hil.figure(r, "full-range step")
    hil.check("ECU-F05", float(np.abs(f).max()) if f.size else None, r.cfg.valve.force_limit,
              unit="N")


def test_bus_discipline(clean, bench, hil):
    answering(clean, hil)
    unknown = clean.observations.nodes["unknown_ids"]["ids"]
    hil.check("ECU-T04", sum(v["frames"] for v in unknown.values()), 0, unit="frames of non-DBC ids")
    if bench.clock != "realtime":
        viol = clean.observations.cycles["ECU_STATUS"].get("violations", {}).get("total")
        hil.check("ECU-T04", viol, 0, unit="ECU_STATUS cycle violations")
        return
    # ECU_STATUS answers PLANT_STATE: in real time its cycle is the plant's jitter (the bench's,
    # judged as late bench ticks) plus the ECU's own share, judged here; one late answer breaks
    # two periods (to it and from it)
    lat = clean.observations.latency
    allowed, machine = _allowance(clean, lat["answered"], per_late=2)
    viol, note = lat["cycle_violations"], ""
    if clean.machine is not None:
        total, viol = viol, answer_cycle_violations(clean.observations.machine["own_s"],
                                                    clean.log.codec.cycle_time("ECU_STATUS"))
        note = (f"; {total - viol} of {total} attributed to the machine (its stalls alone, not "
                f"counted); <= {allowed}, {machine}")
    hil.check("ECU-T04", viol, allowed, unit="ECU_STATUS cycle violations",
              note="real time: its period against the PLANT_STATE it answers" + note)


def test_survives_babbling_node(bench, hil):
    bench.stimulate(gap_ref=GAP_LOW)
    rate = BABBLE_RATE[bench.clock == "realtime"]
    bench.inject("babble", FAULT_AT, duration=FAULT_FOR, id=0x005, rate=rate)
    r = bench.run(RUN)
    hil.figure(r, f"babbling node 0x005 at {rate / 1e3:g} kHz")
    note = f"babble at {rate / 1e3:g} kHz" + (" (real time: what the bus carries here, see docs/testing.md)"
                                              if bench.clock == "realtime" else "")
    answering(r, hil)
    _, asked = r.signal("PLANT_STATE.TICK")
    answers = r.observations.latency["answers_s"]
    k0 = round(FAULT_AT / r.cfg.bench.tick)
    k1 = round((FAULT_AT + FAULT_FOR) / r.cfg.bench.tick) + r.cfg.bench.safe_after_cycles
    missed = sum(1 for k in asked.astype(int) if k0 <= k <= k1 and k not in answers)
    hil.check("ECU-B01", missed, 0, unit="ticks unanswered", note=note + " (its window + N ticks)")
    hil.check("ECU-B01", len(r.observations.ecu["safe_entries"]), 0, unit="SAFE entries")


def test_next_run_starts_afresh(bench_factory, hil):
    """ECU-E06 between runs: two runs of 16 ticks, the second's PLANT_STATE 0 carrying the counter
    the first run's last one had (15 ticks later on the 0..14 ring); the ECU answers it. On a bus
    the ECU lives across the runs; in process each run has a fresh ECU, so there it passes alike."""
    ticks = 16
    for _ in range(2):
        bench = bench_factory()
        bench.stimulate(gap_ref=GAP_LOW)
        r = bench.run(ticks * bench.tick)
    answering(r, hil)
    answered = r.observations.latency["answers_s"]
    hil.check("ECU-E06", 0 if 0 in answered else 1, 0, unit="second run's tick 0 unanswered",
              note="a BENCH_CONTROL start: every receiver's last counter forgotten")


SILENT_AT, SILENT_FOR = 0.05, 0.02     # PLANT_STATE withheld (ECU-S05 c, in real time)


def test_plant_silence_in_real_time(bench, hil):
    """ECU-S05 (c), ECU-F04, ECU-T01's exception: PLANT_STATE withheld for 20 ms in real time
    (the plant runs on, its frames dropped on the way: the bench keeps its pace). More than N
    ticks without a frame: SAFE plant_timeout; the ECU's timer then answers once per period on
    the last TICK it received; PLANT_STATE back, ACTIVE again. In lockstep (c) is off
    (test_ecu_contract.py::test_plant_silent_in_lockstep)."""
    if bench.clock != "realtime":
        pytest.skip("real time only: in lockstep the plant watchdog is off (the contract run "
                    "checks that)")
    bench.stimulate(gap_ref=GAP_LOW)
    bench.inject("stop", SILENT_AT, "PLANT_STATE", duration=SILENT_FOR)
    r = bench.run(RUN)
    hil.figure(r, "PLANT_STATE withheld 20 ms")
    answering(r, hil)
    t, fault = r.signal("ECU_STATUS.FAULT")
    _, ticks = r.signal("ECU_STATUS.TICK")
    _, state = r.signal("ECU_STATUS.STATE")
    n, tick = r.cfg.bench.safe_after_cycles, r.cfg.bench.tick
    timed_out = t[(fault == EcuFault.PLANT_TIMEOUT) & (t >= SILENT_AT)]
    limit, allowed = _reaction_limit(r, n + 2)
    hil.check("ECU-F04", timed_out[0] - SILENT_AT if timed_out.size else None, limit, unit="s",
              note="first plant_timeout answer after the last PLANT_STATE" + _timed(bench, allowed))
    sent, _ = r.signal("PLANT_STATE.TICK")
    quiet_from = float(sent[sent < SILENT_AT].max())
    # (more than N ticks by the ECU's clock; a tenth of a tick for the two processes' stamps)
    hil.check("ECU-S05", timed_out[0] - quiet_from if timed_out.size else None, (n - 0.1) * tick,
              ">=", unit="s", note="(c) not before N ticks without a frame (from the last "
                                   "PLANT_STATE)")
    last = round(SILENT_AT / tick) - 1
    timer = int(np.count_nonzero((ticks == last) & (fault == EcuFault.PLANT_TIMEOUT)))
    expected = round(SILENT_FOR / tick) - (n + 2)
    hil.check("ECU-T01", timer, expected // 2, ">=", unit=f"timer answers on TICK {last}",
              note=f"one per timer period while silent (about {expected}); the exception to "
                   "one answer per PLANT_STATE")
    back = t[(t >= SILENT_AT + SILENT_FOR) & (state == EcuState.ACTIVE)]
    hil.check("ECU-S07", back[0] - (SILENT_AT + SILENT_FOR) if back.size else None,
              _reaction_limit(r, 3)[0], unit="s", note="ACTIVE again once PLANT_STATE is back")
