"""The emulated ECU's state machine, watchdogs and safe state, driven frame by frame."""

from __future__ import annotations

import pytest

from firmware_sim.ecu import FAULT_CMD_TIMEOUT, FAULT_NONE, FAULT_PLANT_TIMEOUT, ST_ACTIVE, ST_SAFE, EcuNode
from hil.config import load
from hil.runtime.node import RUNNING

START = {"COMMAND": 1, "SCENARIO": 2, "CLOCK": 0}


def make_ecu(clock="lockstep"):
    cfg = load()
    ecu = EcuNode(cfg, clock=clock)
    sent = []
    ecu.send = lambda name, values: sent.append((name, dict(values)))
    ecu.on_tick(0.0)                       # leaves INIT
    ecu.on_frame("BENCH_CONTROL", START, 0.0)
    assert ecu.state == RUNNING
    return cfg, ecu, sent


def plant_state(k, vx=0.05):
    return {"TICK": k, "VX": vx, "YS": 0.0, "YR": 0.0, "DYS": vx, "DYR": 0.0, "DEFLECTION": 0.0,
            "ACC_BODY": 0.0, "ACC_WHEEL": 0.0}


def test_answers_every_plant_frame_and_tracks_the_command():
    cfg, ecu, sent = make_ecu()
    target = 100e-6
    for k in range(40):
        ecu.on_frame("PLANT_STATE", plant_state(k), k * 1e-3)
        ecu.on_frame("GAP_CMD", {"TICK": k, "MODE": 1, "GAP_REF": target, "C_OPT": 900.0}, k * 1e-3)
    status = [v for n, v in sent if n == "ECU_STATUS"]
    assert [s["TICK"] for s in status] == list(range(40))
    assert status[-1]["STATE"] == ST_ACTIVE and status[-1]["FAULT"] == FAULT_NONE
    assert status[-1]["GAP"] == pytest.approx(target, rel=0.02)
    assert abs(status[-1]["F_PZT"]) <= cfg["valve"]["force_limit"]


def test_goes_safe_without_commands_and_opens_the_valve():
    cfg, ecu, sent = make_ecu()
    for k in range(20):
        ecu.on_frame("PLANT_STATE", plant_state(k), k * 1e-3)
        ecu.on_frame("GAP_CMD", {"TICK": k, "MODE": 1, "GAP_REF": 60e-6, "C_OPT": 1800.0}, k * 1e-3)
    limit = cfg["bench"]["safe_after_cycles"]
    for k in range(20, 60):
        ecu.on_frame("PLANT_STATE", plant_state(k), k * 1e-3)
    status = [v for n, v in sent if n == "ECU_STATUS"]
    states = [s["STATE"] for s in status[20:]]
    assert ST_SAFE not in states[:limit]            # not before the watchdog limit ...
    assert states[limit] == ST_SAFE                 # ... and right after it
    assert status[-1]["FAULT"] == FAULT_CMD_TIMEOUT
    assert status[-1]["GAP"] == pytest.approx(cfg["damper"]["gap_max"], rel=0.02)
    ecu.on_frame("GAP_CMD", {"TICK": 60, "MODE": 1, "GAP_REF": 60e-6, "C_OPT": 1800.0}, 0.06)
    ecu.on_frame("PLANT_STATE", plant_state(61), 0.061)
    assert sent[-1][1]["STATE"] == ST_ACTIVE and sent[-1][1]["FAULT"] == FAULT_NONE


def test_plant_silence_goes_safe_on_the_wall_clock_in_real_time():
    cfg, ecu, sent = make_ecu(clock="realtime")
    ecu.on_frame("PLANT_STATE", plant_state(0), 0.0)
    ecu.on_frame("GAP_CMD", {"TICK": 0, "MODE": 1, "GAP_REF": 60e-6, "C_OPT": 1800.0}, 0.0)
    quiet = cfg["bench"]["safe_after_cycles"] * cfg["bench"]["tick"]
    ecu.on_tick(0.5 * quiet)
    assert ecu.ecu_state == ST_ACTIVE
    ecu.on_tick(2.0 * quiet)
    assert ecu.ecu_state == ST_SAFE and ecu.fault == FAULT_PLANT_TIMEOUT
    assert sent[-1][0] == "ECU_STATUS" and sent[-1][1]["STATE"] == ST_SAFE
