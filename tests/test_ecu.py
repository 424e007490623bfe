"""The emulated ECU against docs/ecu_interface.md, frame by frame: each test names the statements
(ECU-xxx) it checks; tests/test_ecu_interface.py checks that every statement maps to a test."""

from __future__ import annotations

import pytest

from firmware_sim.defects import CLEAN, LATE_SAFE_FACTOR, Defects
from firmware_sim.ecu import EcuNode, EcuParams
from firmware_sim.hal import ValveLimits, ValveReading
from hil.config import load
from hil.contract.codec import load_database
from hil.contract.enums import Clock, Command, EcuFault, EcuState, Mode, Scenario
from hil.nodes.ecu import EcuParts, emulated_ecu
from hil.runtime.node import RUNNING, STOPPED

START = {"COMMAND": Command.START, "SCENARIO": Scenario.ACTIVE2, "CLOCK": Clock.LOCKSTEP}
CFG = load()
SAFE_AFTER = CFG.bench.safe_after_cycles
GAP_MIN, GAP_MAX = CFG.damper.gap_min, CFG.damper.gap_max
TICK = CFG.bench.tick


class RecordingValve:
    """A valve that is wherever it is told to be: the references the firmware applied, exactly."""

    def __init__(self, force: float = 0.0) -> None:
        self.limits = ValveLimits(GAP_MIN, GAP_MAX, CFG.valve.force_limit)
        self.refs: list[float] = []
        self.force = force

    def run_period(self, gap_ref: float, vx: float) -> ValveReading:
        self.refs.append(gap_ref)
        return ValveReading(gap_ref, self.force, 0.0)


def started(ecu: EcuNode, clock: Clock = Clock.LOCKSTEP) -> tuple[EcuNode, list]:
    sent: list = []
    ecu.send = lambda name, values: sent.append((name, dict(values)))
    ecu.on_tick(0.0)                       # leaves INIT
    ecu.on_frame("BENCH_CONTROL", {**START, "CLOCK": clock}, 0.0)
    assert ecu.state == RUNNING
    return ecu, sent


def logic_ecu(defects: Defects = CLEAN, force: float = 0.0, realtime: bool = False):
    valve = RecordingValve(force)
    ecu, sent = started(EcuNode(EcuParams(TICK, SAFE_AFTER, realtime), valve, defects),
                        Clock.REALTIME if realtime else Clock.LOCKSTEP)
    return ecu, sent, valve


def plant_state(k, vx=0.05):
    return {"TICK": k, "VX": vx, "YS": 0.0, "YR": 0.0, "DYS": vx, "DYR": 0.0, "DEFLECTION": 0.0,
            "ACC_BODY": 0.0, "ACC_WHEEL": 0.0}


def gap_cmd(k, gap_ref=100e-6, mode=Mode.ACTIVE):
    return {"TICK": k, "MODE": mode, "GAP_REF": gap_ref, "C_OPT": 900.0}


def status(sent):
    return [v for n, v in sent if n == "ECU_STATUS"]


def lockstep(ecu, ticks, command=gap_cmd, vx=0.05):
    """PLANT_STATE k then GAP_CMD k, the bench's frame order; ``command(k)`` None sends none."""
    for k in ticks:
        ecu.on_frame("PLANT_STATE", plant_state(k, vx), k * TICK)
        cmd = command(k)
        if cmd is not None:
            ecu.on_frame("GAP_CMD", cmd, k * TICK)


def test_init_answers_nothing_then_ready():
    """ECU-S01, ECU-S02, ECU-S04."""
    ecu = EcuNode(EcuParams(TICK, SAFE_AFTER, False), RecordingValve())
    sent: list = []
    ecu.send = lambda name, values: sent.append((name, values))
    ecu.on_frame("PLANT_STATE", plant_state(0), 0.0)
    assert sent == [] and ecu.ecu_state == EcuState.INIT
    ecu.on_tick(0.0)
    assert ecu.ecu_state == EcuState.READY
    ecu.on_frame("PLANT_STATE", plant_state(1), 0.001)
    assert status(sent)[-1]["STATE"] == EcuState.READY and status(sent)[-1]["GAP"] == GAP_MAX


def test_answers_every_plant_state_echoing_its_tick_and_tracks_the_command():
    """ECU-T01, ECU-S03, ECU-M02 (on the simulated valve)."""
    ecu, sent = started(emulated_ecu(EcuParts.of(CFG), "lockstep"))
    target = 100e-6
    lockstep(ecu, range(40), lambda k: gap_cmd(k, target))
    st = status(sent)
    assert [s["TICK"] for s in st] == list(range(40))
    assert st[-1]["STATE"] == EcuState.ACTIVE and st[-1]["FAULT"] == EcuFault.NONE
    assert st[-1]["GAP"] == pytest.approx(target, rel=0.02)
    assert abs(st[-1]["F_PZT"]) <= CFG.valve.force_limit


def test_applies_the_newest_valid_command():
    """ECU-C01: PLANT_STATE k uses the newest valid GAP_CMD received before it, whatever its TICK."""
    ecu, sent, valve = logic_ecu()
    refs = [50e-6 + 1e-6 * k for k in range(20)]
    lockstep(ecu, range(20), lambda k: gap_cmd(k, refs[k]))
    assert valve.refs == [GAP_MAX] + refs[:-1]
    ecu.on_frame("GAP_CMD", gap_cmd(18, 200e-6), 0.02)    # older TICK, but newest received
    ecu.on_frame("PLANT_STATE", plant_state(20), 0.02)
    assert valve.refs[-1] == 200e-6


def test_tick_outside_the_window_is_ignored():
    """ECU-C03: a stale (or future) TICK is not a valid command: ignored, the watchdog runs on."""
    ecu, sent, valve = logic_ecu()
    lockstep(ecu, range(10), lambda k: gap_cmd(k, 80e-6))
    for k in range(10, 10 + SAFE_AFTER + 1):
        ecu.on_frame("PLANT_STATE", plant_state(k), k * TICK)
        ecu.on_frame("GAP_CMD", gap_cmd(k - SAFE_AFTER - 1, 150e-6), k * TICK)
        ecu.on_frame("GAP_CMD", gap_cmd(k + SAFE_AFTER + 1, 150e-6), k * TICK)
    assert 150e-6 not in valve.refs
    assert ecu.stale_commands == 2 * (SAFE_AFTER + 1)
    ecu.on_frame("PLANT_STATE", plant_state(10 + SAFE_AFTER + 1), 0.1)
    assert status(sent)[-1]["STATE"] == EcuState.SAFE
    assert status(sent)[-1]["FAULT"] == EcuFault.COMMAND_TIMEOUT


@pytest.mark.parametrize("gap_ref", [1.0e-3, 1.68e-3, 0.0, GAP_MIN * 0.99, GAP_MAX * 1.01])
def test_command_outside_the_valve_range_is_invalid_and_safe_at_once(gap_ref):
    """ECU-C02, ECU-C04, ECU-F03, ECU-S05, ECU-S06, ECU-S07: GAP_REF outside the valve's range
    (1.68 mm arrives clamped to the DBC's 1 mm) -> FAULT command_invalid, SAFE, valve open, in the
    very next answer; the next valid command leaves SAFE and clears the fault."""
    ecu, sent, valve = logic_ecu()
    lockstep(ecu, range(5), lambda k: gap_cmd(k, 80e-6))
    ecu.on_frame("GAP_CMD", gap_cmd(5, gap_ref), 0.005)
    ecu.on_frame("PLANT_STATE", plant_state(6), 0.006)
    assert status(sent)[-1]["STATE"] == EcuState.SAFE
    assert status(sent)[-1]["FAULT"] == EcuFault.COMMAND_INVALID
    assert valve.refs[-1] == GAP_MAX and ecu.invalid_commands == 1
    ecu.on_frame("GAP_CMD", gap_cmd(6, 90e-6), 0.006)
    ecu.on_frame("PLANT_STATE", plant_state(7), 0.007)
    assert status(sent)[-1]["STATE"] == EcuState.ACTIVE and status(sent)[-1]["FAULT"] == EcuFault.NONE
    assert valve.refs[-1] == 90e-6


def test_valve_range_edges_are_valid():
    """ECU-C02: gap_min and gap_max themselves, as the DBC quantizes them, are valid."""
    db = load_database()
    scale = db.get_message_by_name("GAP_CMD").get_signal_by_name("GAP_REF").scale
    for edge in (GAP_MIN, GAP_MAX):
        ecu, sent, valve = logic_ecu()
        quantized = round(edge / scale) * scale
        lockstep(ecu, range(3), lambda k, q=quantized: gap_cmd(k, q))
        assert status(sent)[-1]["STATE"] == EcuState.ACTIVE and valve.refs[-1] == quantized


def test_unknown_mode_is_invalid():
    """ECU-C04: a MODE outside its value table (passed raw by the receiver) is invalid."""
    ecu, sent, _ = logic_ecu()
    lockstep(ecu, range(3))
    ecu.on_frame("GAP_CMD", gap_cmd(3, mode=max(Mode) + 1), 0.003)
    ecu.on_frame("PLANT_STATE", plant_state(4), 0.004)
    assert status(sent)[-1]["FAULT"] == EcuFault.COMMAND_INVALID


def test_mode_open_opens_and_ignores_gap_ref():
    """ECU-M01: open -> valve fully open; GAP_REF is neither used nor checked."""
    ecu, sent, valve = logic_ecu()
    lockstep(ecu, range(6), lambda k: gap_cmd(k, 0.0, Mode.OPEN))
    assert valve.refs[1:] == [GAP_MAX] * 5
    assert status(sent)[-1]["STATE"] == EcuState.ACTIVE and status(sent)[-1]["FAULT"] == EcuFault.NONE


def test_mode_hold_keeps_the_reference_it_entered_with():
    """ECU-M03: hold latches GAP_REF of its first command; back to active tracks again."""
    ecu, sent, valve = logic_ecu()
    modes = [Mode.ACTIVE] * 3 + [Mode.HOLD] * 4 + [Mode.ACTIVE] * 2
    refs = [60e-6 + 10e-6 * k for k in range(len(modes))]
    lockstep(ecu, range(len(modes) + 1),
             lambda k: gap_cmd(k, refs[k], modes[k]) if k < len(modes) else None)
    assert valve.refs[1:] == refs[:3] + [refs[3]] * 4 + refs[7:]


def test_goes_safe_without_commands_opens_the_valve_and_leaves_on_a_valid_one():
    """ECU-S05, ECU-S06, ECU-S07, ECU-F02 (on the simulated valve)."""
    ecu, sent = started(emulated_ecu(EcuParts.of(CFG), "lockstep"))
    lockstep(ecu, range(20), lambda k: gap_cmd(k, 60e-6))
    lockstep(ecu, range(20, 60), lambda k: None)
    st = status(sent)
    states = [s["STATE"] for s in st[20:]]
    assert EcuState.SAFE not in states[:SAFE_AFTER]      # not before the watchdog limit ...
    assert states[SAFE_AFTER] == EcuState.SAFE           # ... and right after it
    assert st[-1]["FAULT"] == EcuFault.COMMAND_TIMEOUT
    assert st[-1]["GAP"] == pytest.approx(GAP_MAX, rel=0.02)
    ecu.on_frame("GAP_CMD", gap_cmd(59, 60e-6), 0.06)
    ecu.on_frame("PLANT_STATE", plant_state(60), 0.061)
    assert sent[-1][1]["STATE"] == EcuState.ACTIVE and sent[-1][1]["FAULT"] == EcuFault.NONE


def test_plant_silence_goes_safe_on_the_wall_clock_in_real_time():
    """ECU-S05, ECU-F04: no frame for safe_after_cycles periods of wall time -> SAFE plant_timeout,
    the timer runs the valve open; only in real time."""
    ecu, sent, valve = logic_ecu(realtime=True)
    lockstep(ecu, [0])
    quiet = SAFE_AFTER * TICK
    ecu.on_tick(0.5 * quiet)
    assert ecu.ecu_state == EcuState.ACTIVE
    ecu.on_tick(2.0 * quiet)
    assert ecu.ecu_state == EcuState.SAFE
    assert sent[-1][0] == "ECU_STATUS" and sent[-1][1]["FAULT"] == EcuFault.PLANT_TIMEOUT
    assert valve.refs[-1] == GAP_MAX
    ecu.on_frame("PLANT_STATE", plant_state(1), 2.0 * quiet)
    ecu.on_frame("GAP_CMD", gap_cmd(1), 2.0 * quiet)
    ecu.on_frame("PLANT_STATE", plant_state(2), 2.0 * quiet)
    assert status(sent)[-1]["STATE"] == EcuState.ACTIVE and status(sent)[-1]["FAULT"] == EcuFault.NONE
    lock, _, _ = logic_ecu(realtime=False)
    lockstep(lock, [0])
    lock.on_tick(100 * quiet)
    assert lock.ecu_state == EcuState.ACTIVE


def test_a_run_after_a_plant_timeout_gets_one_answer_per_plant_state():
    """ECU-T01 after ECU-S05 (c): the timer runs the valve loop only while the bus is silent. On
    the bench's bus the ECU runs on between runs and falls SAFE plant_timeout after each one;
    the next run's START, then PLANT_STATE 0, must end the timer's periods, else a timer tick
    before GAP_CMD 0 answers TICK 0 twice (run 3 of a `hil test --rt`: 2 extra answers)."""
    ecu, sent, _ = logic_ecu(realtime=True)
    lockstep(ecu, range(3))
    end = 2 * TICK                                  # the previous run's last tick
    quiet = SAFE_AFTER * TICK
    for i in range(3):                              # between runs: the timer's periods
        ecu.on_tick(end + quiet + (i + 1) * TICK)
    between = status(sent)[3:]
    assert [s["TICK"] for s in between] == [2, 2, 2]
    assert {s["FAULT"] for s in between} == {EcuFault.PLANT_TIMEOUT}
    start = end + quiet + 4.5 * TICK
    ecu.on_frame("BENCH_CONTROL", {**START, "CLOCK": Clock.REALTIME}, start)   # the next run
    ecu.on_tick(start + 0.5 * TICK)
    ecu.on_frame("PLANT_STATE", plant_state(0), start + TICK)
    ecu.on_tick(start + 1.2 * TICK)                 # a timer tick before GAP_CMD 0 came
    ecu.on_frame("GAP_CMD", gap_cmd(0), start + 1.3 * TICK)
    ecu.on_frame("PLANT_STATE", plant_state(1), start + 2 * TICK)
    run = status(sent)[3 + len(between):]
    assert [s["TICK"] for s in run] == [0, 1]
    assert run[0]["STATE"] == EcuState.SAFE and run[0]["FAULT"] == EcuFault.PLANT_TIMEOUT
    assert run[1]["STATE"] == EcuState.ACTIVE and run[1]["FAULT"] == EcuFault.NONE


def test_force_limit_is_set_and_cleared_by_the_force_not_by_commands():
    """ECU-F01, ECU-F05."""
    ecu, sent, valve = logic_ecu(force=CFG.valve.force_limit)
    lockstep(ecu, range(5))
    assert [s["FAULT"] for s in status(sent)[1:]] == [EcuFault.FORCE_LIMIT] * 4
    assert status(sent)[-1]["STATE"] == EcuState.ACTIVE
    valve.force = 0.5 * CFG.valve.force_limit
    lockstep(ecu, [5])
    assert status(sent)[-1]["FAULT"] == EcuFault.NONE


def test_vx_at_its_dbc_limit_is_out_of_range():
    """ECU-F01, ECU-F06: FAULT out_of_range while VX sits at its DBC limit, control goes on."""
    vx_max = load_database().get_message_by_name("PLANT_STATE").get_signal_by_name("VX").maximum
    ecu, sent, valve = logic_ecu()
    lockstep(ecu, range(3))
    lockstep(ecu, [3], vx=vx_max)
    assert status(sent)[-1]["FAULT"] == EcuFault.OUT_OF_RANGE
    assert status(sent)[-1]["STATE"] == EcuState.ACTIVE and valve.refs[-1] == 100e-6
    lockstep(ecu, [4])
    assert status(sent)[-1]["FAULT"] == EcuFault.NONE


def test_safe_reason_wins_over_the_other_faults():
    """ECU-F01."""
    ecu, sent, _ = logic_ecu(force=CFG.valve.force_limit)
    lockstep(ecu, range(2))
    lockstep(ecu, range(2, 3 + SAFE_AFTER), lambda k: None)
    assert status(sent)[-1]["FAULT"] == EcuFault.COMMAND_TIMEOUT


def test_stop_ends_the_ecu():
    """ECU-S08."""
    ecu, _, _ = logic_ecu()
    ecu.on_frame("BENCH_CONTROL", {**START, "COMMAND": Command.STOP}, 0.0)
    assert ecu.state == STOPPED and ecu.finished()


# --- seeded defects: each breaks the statement it names -------------------------------------

def test_defect_late_safe_and_stuck_safe():
    late, sent, _ = logic_ecu(Defects(late_safe=True))
    lockstep(late, range(3))
    lockstep(late, range(3, 3 + SAFE_AFTER + 1), lambda k: None)
    assert status(sent)[-1]["STATE"] == EcuState.ACTIVE
    lockstep(late, range(9, 9 + LATE_SAFE_FACTOR * SAFE_AFTER), lambda k: None)
    assert status(sent)[-1]["STATE"] == EcuState.SAFE
    stuck, sent, _ = logic_ecu(Defects(stuck_safe=True))
    lockstep(stuck, range(3))
    lockstep(stuck, range(3, 4 + SAFE_AFTER), lambda k: None)
    lockstep(stuck, range(10, 20))
    assert status(sent)[-1]["STATE"] == EcuState.SAFE


def test_defect_gap_stuck_and_slow_tracking():
    stuck, _, valve = logic_ecu(Defects(gap_stuck=True))
    lockstep(stuck, range(10), lambda k: gap_cmd(k, 50e-6 if k < 5 else 150e-6))
    assert valve.refs[-1] == 50e-6
    slow, _, valve = logic_ecu(Defects(slow_tracking=True))
    lockstep(slow, range(10), lambda k: gap_cmd(k, 50e-6))
    assert GAP_MAX > valve.refs[-1] > 50e-6 + 0.25 * (GAP_MAX - 50e-6)   # 9 ms in, tau 10 ms


def test_defect_answer_timing_and_babble():
    late, sent, _ = logic_ecu(Defects(late_answer=True))
    late.on_frame("PLANT_STATE", plant_state(0), 0.0)
    late.on_tick(0.001)
    assert status(sent) == []
    late.on_tick(0.002)
    assert [s["TICK"] for s in status(sent)] == [0]
    babble, sent, _ = logic_ecu(Defects(babble=True))
    lockstep(babble, [0])
    assert len(status(sent)) > 1
    hb, sent, _ = logic_ecu(Defects(wrong_heartbeat_cycle=True))
    for i in range(1, 11):
        hb.on_tick(i * 0.01)
    assert sum(n == "HEARTBEAT_ECU" for n, _ in sent) == 2


def test_defect_names_and_rx_policy():
    assert Defects.from_names(["accept_bad_crc"]).rx_policy.drop_bad_crc is False
    assert Defects.from_names(["ignore_frozen_counter"]).rx_policy.drop_repeated is False
    assert Defects().rx_policy.drop_bad_crc and Defects().rx_policy.drop_repeated
    with pytest.raises(ValueError, match="unknown ECU defect"):
        Defects.from_names(["nope"])


@pytest.mark.parametrize("defect", [False, True])
def test_frozen_gap_cmd_counter_takes_the_ecu_safe_and_is_counted(defect):
    """ECU-E05 through the ECU's receiver: GAP_CMD frames whose counter is frozen are not new,
    each is an E2E error, and the command watchdog takes the ECU SAFE; with the seeded defect
    ignore_frozen_counter the ECU keeps using them."""
    import can

    from hil.contract import e2e
    from hil.contract.codec import Codec, Receiver

    codec = Codec(load_database())
    ecu, sent, _ = logic_ecu(Defects(ignore_frozen_counter=defect))
    rx = Receiver(codec, list(ecu.rx), policy=ecu.rx_policy)
    frozen_from, n = 10, 10 + 3 * SAFE_AFTER
    for k in range(n):
        cmd = codec.encode("GAP_CMD", gap_cmd(k))
        if k >= frozen_from:
            data = bytearray(cmd.data)
            e2e.protect(data, codec.data_id("GAP_CMD"), frozen_from - 1)
            cmd = can.Message(arbitration_id=cmd.arbitration_id, is_extended_id=False, is_fd=True,
                              data=data)
        for msg in (codec.encode("PLANT_STATE", plant_state(k)), cmd):
            name = rx.update(msg, k * TICK)
            if name is not None:
                ecu.on_frame(name, rx.values(name), k * TICK)
    assert rx.stats()["e2e_errors"] == n - frozen_from
    last = status(sent)[-1]
    if defect:
        assert last["STATE"] == EcuState.ACTIVE
    else:
        assert last["STATE"] == EcuState.SAFE and last["FAULT"] == EcuFault.COMMAND_TIMEOUT
