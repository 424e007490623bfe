"""Foreign traffic on the bench's bus (issue 26): a reader passes over what is no frame for it in
one short step, the runner counts it per kind with its peak rate, the verdict names it.

The bench runs replay the issue: lockstep runs with a flood of garbage datagrams and of frames of
foreign ids from a process of the test's own, below and above the stated rate; and one real-time
run beside a flood, judged against what the machine gave a bare 1 kHz loop in the same test.
"""

from __future__ import annotations

import json
import re
import subprocess

import msgpack
import pytest
from bench_helpers import HIL, end
from datagrams import inject, record

from hil.bench.foreign import ForeignTraffic, describe, foreign_kind
from hil.bench.verdicts import FOREIGN_RATE, FOREIGN_SENDERS, judge_run
from hil.benchmarks import flood
from hil.config import load
from hil.contract.codec import Codec, load_database
from hil.transport.connect import embedded_bus, open_bus
from hil.transport.rate import RateCount

CFG = load()
CODEC = Codec(load_database())


@pytest.fixture()
def spec():
    with embedded_bus() as bus:
        yield bus.spec


def read_batch(bus) -> list:
    """What a batch reader takes: recv(0) until it returns None."""
    got = []
    while (msg := bus.recv(0.0)) is not None:
        got.append(msg)
    return got


# --- the bus: one short step per datagram that is no frame ------------------------------------

def test_a_refused_datagram_does_not_end_a_batch(spec):
    """Garbage before, between and after frames: one batch of recv(0) takes every frame (it used
    to return None at the first refused datagram, and a batch reader stopped there)."""
    with open_bus(spec, CFG.bus) as reader:
        for i in range(5):
            inject(spec, b"\x93garbage" * 5)
            inject(spec, b"\xdd\xff\xff\xff\xff" + bytes(5))
            inject(spec, record(arbitration_id=0x300 + i))
        inject(spec, bytes(40))       # (on the loopback, in the socket when sendto returns)
        got = read_batch(reader)
        assert reader.rejected == 11
        assert reader.rejected_peak_per_s == 11
    assert [m.arbitration_id for m in got] == [0x300, 0x301, 0x302, 0x303, 0x304]


def test_a_filtered_out_frame_judged_in_python_does_not_end_a_batch(spec):
    """A record the kernel's filter cannot judge (keys in another order) of an id the member does
    not read is passed over in Python, and the frame behind it still comes in the same batch."""
    fields = msgpack.unpackb(record(arbitration_id=0x5))
    reordered = msgpack.packb(dict(reversed(list(fields.items()))), use_bin_type=True)
    with open_bus(spec, CFG.bus, receive_ids=[0x3]) as reader:
        for _ in range(3):
            inject(spec, reordered)
        inject(spec, record(arbitration_id=0x3))
        got = read_batch(reader)
        assert reader.rejected == 0
    assert [m.arbitration_id for m in got] == [0x3]


# --- counting -----------------------------------------------------------------------------------

def test_rate_count_counts_and_finds_the_peak_second():
    c = RateCount()
    for i in range(3000):                 # 1 000/s for 3 s
        c.add(100.0 + i * 1e-3)
    for _ in range(500):                  # a burst of 500 in one instant, 2 s later
        c.add(105.05)
    c.add(200.0, 7)                       # long after: the window has emptied
    assert c.count == 3507
    assert 995 <= c.peak <= 1005 and c.peak_per_s == c.peak
    d = RateCount()
    for i in range(200):
        d.add(5.0 + i * 1e-3)
    d.add(5.5, 300)
    assert d.peak == 500


def test_foreign_frames_are_told_apart_by_kind():
    ps = CODEC.encode("PLANT_STATE", {s.name: 0 for s in CODEC.message("PLANT_STATE").signals})
    assert foreign_kind(CODEC, ps, "PLANT_STATE") is None
    bad_crc = ps.data.copy()
    bad_crc[0] ^= 0xFF
    short = record_msg(ps.arbitration_id, bytes(8))
    kinds = [foreign_kind(CODEC, m, CODEC.name_of(m)) for m in
             (record_msg(0x7FF, bytes(8)), record_msg(ps.arbitration_id, bytes(bad_crc)), short)]
    assert kinds == ["unknown_ids", "unexpected_senders", "unexpected_senders"]
    traffic = ForeignTraffic(CODEC)
    for t in range(30):
        traffic.frame(record_msg(0x7FF, bytes(8), t * 0.01), None)
    traffic.frame(ps, "PLANT_STATE")
    s = traffic.summary()
    assert s["unknown_ids"] == {"count": 30, "peak_per_s": 30.0}
    assert s["unexpected_senders"]["count"] == 0 and s["rated"]["count"] == 30


def record_msg(arbitration_id: int, data: bytes, t: float = 0.0):
    import can
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False,
                       is_fd=len(data) > 8, timestamp=t)


def _foreign(refused=0, unknown=0, senders=0, peak=0.0) -> dict:
    return {"refused_datagrams": {"count": refused, "peak_per_s": peak if refused else 0.0},
            "unknown_ids": {"count": unknown, "peak_per_s": peak if unknown else 0.0},
            "unexpected_senders": {"count": senders, "peak_per_s": 1.0 if senders else 0.0},
            "rated": {"count": refused + unknown, "peak_per_s": peak}}


def _completed_metrics(**over) -> dict:
    return {"exit_reason": "completed", "late_fraction": 0.0, "answer_timeouts": 0, "ticks": 1000,
            "frames_lost": 0, "e2e_errors": 0, "ecu_safe_entries": 0, **over}


def test_the_policy_and_its_wording():
    limits = CFG.verdict
    rate = limits.foreign_rate_max_per_s
    assert describe(_foreign(refused=9000, peak=3000)) == \
        "the bus carried 9 000 refused datagrams, peak 3 000/s"
    ok = judge_run(_completed_metrics(foreign=_foreign(refused=9000, peak=rate * 0.6)), limits)
    assert ok.passed
    assert ok.reason().startswith("valid: every limit met; note: the bus carried 9 000 refused")
    over = judge_run(_completed_metrics(foreign=_foreign(refused=30000, unknown=5, peak=rate * 2)),
                     limits)
    assert not over.passed and [c.name for c in over.failures] == [FOREIGN_RATE]
    assert over.reason().startswith("the bus carried 30 000 refused datagrams")
    assert "5 frames of ids not in the DBC" in over.reason()
    # A run that failed for another reason with foreign traffic present says so first, too.
    other = judge_run(_completed_metrics(frames_lost=3, foreign=_foreign(unknown=40, peak=40)), limits)
    assert [c.name for c in other.failures] == ["frames lost"]
    assert other.reason().startswith("the bus carried 40 frames of ids not in the DBC, peak 40/s; "
                                     "invalid: frames lost")
    senders = judge_run(_completed_metrics(foreign=_foreign(senders=2)), limits)
    assert [c.name for c in senders.failures] == [FOREIGN_SENDERS]
    assert "2 frames of DBC ids from an unexpected sender" in senders.reason()
    assert judge_run(_completed_metrics(foreign=_foreign()), limits).reason() == "valid: every limit met"


# --- the bench under a flood ----------------------------------------------------------------------

#: The lockstep runs: this many simulated seconds (at 1.4 x real time on the 2-core VM, idle,
#: 4.3 s of wall time, slower under a flood or a load: the floods, started with the run and
#: 2.5 s long in all, are over by then).
LOCKSTEP_S = 6.0
FLOOD_S = 1.0


def bench_beside(out, floods: list[tuple[str, float, float]], clock: str = "lockstep",
                 duration: float = LOCKSTEP_S) -> tuple[int, dict, str, list[dict]]:
    """``hil run`` on a bus of its own with the floods ``(kind, rate, after_start)`` beside it,
    each ``FLOOD_S`` long; returns the run's exit code, metrics, stderr and what each flood sent."""
    with embedded_bus() as bus:
        senders = [flood.start(bus.spec, kind, rate, FLOOD_S, after_start=after)
                   for kind, rate, after in floods]
        proc = subprocess.Popen([*HIL, "run", "--bus", bus.spec, "--clock", clock, "--case",
                                 "active2", "--duration", f"{duration:g}", "--out", str(out),
                                 "--no-figures", "--no-mf4", "--no-compare", "--json"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            stdout, stderr = proc.communicate(timeout=240)
            sent = []
            for s in senders:
                text, err = s.communicate(timeout=30)
                assert s.returncode == 0, err
                sent.append(flood.sent(text))
        finally:
            end(proc)
            for s in senders:
                end(s)
    return proc.returncode, json.loads(stdout), stderr, sent


def _flooded(tmp_path_factory, rate: float) -> tuple[int, dict, str, list[dict]]:
    out = tmp_path_factory.mktemp(f"flood{rate:g}")
    return bench_beside(out, [("garbage", rate, 0.3), ("foreign-id", rate, 0.5 + FLOOD_S)])


@pytest.fixture(scope="module")
def below(tmp_path_factory):
    return _flooded(tmp_path_factory, 3000.0)


@pytest.fixture(scope="module")
def above(tmp_path_factory):
    return _flooded(tmp_path_factory, 10000.0)


def _assert_read_and_counted(m: dict, sent: list[dict], rate: float, err: str) -> int:
    """The run completed every tick, the runner counted every foreign datagram its socket kept
    and the kernel counted what that socket dropped (the machine may hold the runner back longer
    than its buffer lasts: 0.7 s of a 10 000/s flood); returns those drops."""
    garbage, foreign = (s["sent"] for s in sent)
    assert m["exit_reason"] == "completed", err[-2000:]
    assert m["ticks"] == round(LOCKSTEP_S / CFG.bench.tick)
    assert m["answer_timeouts"] == 0
    f, dropped = m["foreign"], m["bus_counts"]["runner"]["dropped"]
    assert garbage > 0.95 * rate * FLOOD_S and foreign > 0.95 * rate * FLOOD_S
    assert f["unexpected_senders"]["count"] == 0
    if dropped == 0:      # every datagram read: the counts are exact, the recording whole
        assert f["refused_datagrams"]["count"] == garbage and f["unknown_ids"]["count"] == foreign
        assert m["ticks_recorded"] == m["ticks"] and m["frames_lost"] == 0 and m["e2e_errors"] == 0
    else:
        assert f["refused_datagrams"]["count"] <= garbage and f["unknown_ids"]["count"] <= foreign
        assert f["refused_datagrams"]["count"] + f["unknown_ids"]["count"] + dropped >= garbage + foreign
    for kind in ("refused_datagrams", "unknown_ids"):
        assert 0.85 * rate <= f[kind]["peak_per_s"] <= 1.2 * rate, f
    # The nodes' kernel filters dropped the garbage unread; the runner refused what it read of it.
    assert {p: c["rejected"] for p, c in m["bus_counts"].items()} == \
        {"runner": f["refused_datagrams"]["count"], "plant": 0, "controller": 0, "ecu": 0}
    return dropped


@pytest.mark.slow
def test_a_tolerated_flood_is_survived_and_noted(below):
    code, m, err, sent = below
    assert _assert_read_and_counted(m, sent, 3000.0, err) == 0, "the runner's socket overflowed"
    assert code == 0 and m["verdict"]["verdict"] == "PASS", m["verdict"]["reason"]
    reason = m["verdict"]["reason"]
    assert re.match(r"valid: every limit met; note: the bus carried [\d ]+ refused datagrams, "
                    r"peak [\d ]+/s; [\d ]+ frames of ids not in the DBC, peak [\d ]+/s", reason), reason


@pytest.mark.slow
def test_a_flood_above_the_rate_fails_the_run_naming_it(above):
    code, m, err, sent = above
    dropped = _assert_read_and_counted(m, sent, 10000.0, err)
    assert code == 1 and m["verdict"]["verdict"] == "FAIL"
    failed = [c["name"] for c in m["verdict"]["checks"] if c["verdict"] == "FAIL"]
    # (frames lost: a runner the machine held back too long lost some of the bench's frames)
    assert failed == [FOREIGN_RATE] or (dropped and failed[0] == FOREIGN_RATE), m["verdict"]["reason"]
    garbage = f"{m['foreign']['refused_datagrams']['count']:,}".replace(",", " ")
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"hil run: the bus carried {garbage} refused datagrams, peak "), line
    assert "frames of ids not in the DBC" in line and "invalid: foreign traffic: measured" in line


@pytest.mark.slow
def test_real_time_beside_a_tolerated_flood_keeps_the_machines_pace(tmp_path):
    """A 3 s real-time run with 3 000/s of garbage and then of foreign ids (1 s each): every tick, every
    datagram counted, nothing lost, and late ticks bounded by what the machine gave a bare 1 kHz
    loop just before and after it (as the bench's own timing test bounds them)."""
    import numpy as np
    from test_bench_timing import LATE_FLOOR, LATE_RATIO, bare_reference

    before = bare_reference()
    code, m, err, sent = bench_beside(tmp_path, [("garbage", 3000.0, 0.2),
                                                 ("foreign-id", 3000.0, 0.4 + FLOOD_S)],
                                      clock="realtime", duration=3.0)
    after = bare_reference()
    machine = max(before["late_fraction"], after["late_fraction"])
    garbage, foreign = (s["sent"] for s in sent)
    assert m["exit_reason"] == "completed", err[-2000:]
    assert m["ticks"] == m["ticks_recorded"] == round(m["duration_s"] / CFG.bench.tick)
    assert m["frames_lost"] == 0 and m["e2e_errors"] == 0
    assert m["foreign"]["refused_datagrams"]["count"] == garbage > 0
    assert m["foreign"]["unknown_ids"]["count"] == foreign > 0
    from_tick = np.load(tmp_path / "plant.npz")["loop_latency_from_tick_us"]
    slow = float(np.mean(from_tick > 0.5 * CFG.bench.tick * 1e6)) if from_tick.size else 0.0
    allowed = LATE_RATIO * machine + LATE_FLOOR + slow
    assert m["late_fraction"] <= allowed, (m["late_fraction"], machine, slow, m["tick_stalls"])
    # Whatever the machine did to the verdict, the foreign traffic was within the policy, and the
    # verdict says it was there: a note after PASS, its first words after FAIL.
    assert FOREIGN_RATE not in [c["name"] for c in m["verdict"]["checks"] if c["verdict"] == "FAIL"]
    reason = m["verdict"]["reason"]
    assert ("; note: the bus carried " in reason) if code == 0 else reason.startswith("the bus carried ")


def test_a_heartbeat_still_in_the_socket_is_no_silence(tmp_path, monkeypatch):
    """The runner read the bus up to a frame 1.1 s after the plant's last heartbeat it had read,
    with the plant's next heartbeat queued behind it: the silence watch reads what is queued
    before it blames anyone (it used to blame the plant at once)."""
    import time

    from hil.bench import session
    from hil.bench.session import BenchRun, RunOptions
    from hil.contract.enums import NodeState

    monkeypatch.setattr(session, "PUMP_BUDGET", -1.0)    # one frame per pass of the runner
    with embedded_bus() as hub:
        run = BenchRun(CFG, RunOptions(case="active2", clock="lockstep", bus=hub.spec,
                                       out=tmp_path / "run", progress=False, mf4=False))
        run._open_bus()
        run._make_folder()
        sender = open_bus(hub.spec, CFG.bus)
        try:
            def heartbeat(node: str):
                sender.send(CODEC.encode(f"HEARTBEAT_{node}", {
                    "STATE": NodeState.READY, "VERSION_MAJOR": 0, "VERSION_MINOR": 0, "E2E_ERRORS": 0,
                    "LOST_FRAMES": 0, "LATE_TICKS": 0}))

            for node in ("PLANT", "CONTROLLER", "ECU"):
                heartbeat(node)
            assert run._drain(1.0) is None and len(run.heard) == 3
            time.sleep(1.1)
            for node in ("CONTROLLER", "ECU", "PLANT"):
                heartbeat(node)
            assert run._pump(0.0) is None                # the controller's, the others queued
            assert "no heartbeat from plant" in (run._silent_node() or "")
            assert run._silence() is None
            assert run.heard["HEARTBEAT_PLANT"] == run.last_heard
        finally:
            sender.shutdown()
            run.buslog.close()
            run.stream.close()
            run.bus.shutdown()
