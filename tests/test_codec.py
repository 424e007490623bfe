"""Codec and Receiver: round trip at the limits, E2E, counters, timeouts, range rule."""

from __future__ import annotations

from collections import Counter

import can
import numpy as np
import pytest

from hil.contract import e2e
from hil.contract.codec import E2E_SIGNALS, Codec, Receiver, RxPolicy, load_database
from hil.contract.enums import Clock, Command, Mode, Scenario


@pytest.fixture(scope="module")
def db():
    return load_database()


def signal_messages(codec: Codec) -> list[str]:
    """The messages with signals: every one but the ISO-TP transport frames (test_diag_contract)."""
    return [n for n in codec.names if not codec.transport(n)]


def payload(codec: Codec, name: str, which: str) -> dict[str, float]:
    pick = {"min": lambda s: s.minimum, "max": lambda s: s.maximum,
            "zero": lambda s: min(max(0, s.minimum), s.maximum)}[which]
    return {s.name: pick(s) for s in codec.message(name).signals if s.name not in E2E_SIGNALS}


@pytest.mark.parametrize("which", ["min", "max", "zero"])
def test_round_trip_at_limits(db, which):
    codec = Codec(db)
    rx = Receiver(codec, codec.names)
    for name in signal_messages(codec):
        sent = payload(codec, name, which)
        msg = codec.encode(name, sent)
        assert msg.is_fd and msg.bitrate_switch and len(msg.data) == codec.message(name).length
        assert rx.update(msg, 0.0) == name
        got = rx.values(name)
        for sig, v in sent.items():
            step = codec.message(name).get_signal_by_name(sig).scale
            assert got[sig] == pytest.approx(v, abs=step / 2 + 1e-12), (name, sig)
    assert rx.stats()["out_of_range"] == 0 and codec.out_of_range == {}


def test_every_flipped_bit_is_detected(db):
    codec = Codec(db)
    for name in signal_messages(codec):
        good = codec.encode(name, payload(codec, name, "zero"))
        for bit in range(8 * len(good.data)):
            rx = Receiver(codec, [name])
            data = bytearray(good.data)
            data[bit // 8] ^= 1 << (bit % 8)
            bad = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, is_fd=True,
                              data=data)
            assert rx.update(bad, 0.0) is None, f"{name}: flipped bit {bit} accepted"
            assert rx.stats()["crc_errors"] == 1


@pytest.mark.parametrize("k", [0, 1, 5, 13])
def test_counter_gap_counts_lost_exactly(db, k):
    codec = Codec(db)
    rx = Receiver(codec, ["GAP_CMD"])
    values = payload(codec, "GAP_CMD", "zero")
    for i in range(40):
        frames = [codec.encode("GAP_CMD", values) for _ in range(1 + (k if i == 20 else 0))]
        assert rx.update(frames[-1], 0.0) == "GAP_CMD"
    assert rx.stats()["lost"] == k


def test_repeated_counter_dropped(db):
    codec = Codec(db)
    rx = Receiver(codec, ["ECU_STATUS"])
    msg = codec.encode("ECU_STATUS", payload(codec, "ECU_STATUS", "zero"))
    assert rx.update(msg, 0.0) == "ECU_STATUS"
    assert rx.update(msg, 0.0) is None
    assert rx.stats()["repeated"] == 1 and rx.stats()["lost"] == 0


def frozen(codec: Codec, msg: can.Message, counter: int) -> can.Message:
    """``msg`` re-protected with ``counter``: what a counter-freeze fault puts on the bus."""
    data = bytearray(msg.data)
    e2e.protect(data, codec.data_id(codec.name_of(msg)), counter)
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, is_fd=True, data=data)


@pytest.mark.parametrize("drop", [True, False])
def test_frozen_counter_is_not_new_and_counted(db, drop):
    """ECU-E06: frames with new content whose counter did not advance are not new (dropped) and
    each one is an E2E error; once the counter advances again, frames are accepted."""
    codec = Codec(db)
    rx = Receiver(codec, ["GAP_CMD"], policy=RxPolicy(drop_repeated=drop))
    values = payload(codec, "GAP_CMD", "zero")
    first = codec.encode("GAP_CMD", values)
    assert rx.update(first, 0.0) == "GAP_CMD"
    n_frozen = 7
    for i in range(n_frozen):
        msg = frozen(codec, codec.encode("GAP_CMD", {**values, "TICK": i + 1}), e2e.counter(first.data))
        assert (rx.update(msg, 0.0) == "GAP_CMD") is not drop
    stats = rx.stats()
    assert stats["repeated"] == stats["e2e_errors"] == n_frozen and stats["crc_errors"] == 0
    assert rx.values("GAP_CMD")["TICK"] == (0 if drop else n_frozen)
    nxt = frozen(codec, codec.encode("GAP_CMD", {**values, "TICK": 99}), e2e.counter(first.data) + 1)
    assert rx.update(nxt, 0.0) == "GAP_CMD" and rx.values("GAP_CMD")["TICK"] == 99
    assert rx.stats()["lost"] == 0


def test_frozen_counter_stays_out_after_a_timeout(db):
    """ECU-E05, ECU-E08: outlasting the timeout does not make a repeated counter new."""
    codec = Codec(db)
    rx = Receiver(codec, ["GAP_CMD"])
    values = payload(codec, "GAP_CMD", "zero")
    first = codec.encode("GAP_CMD", values)
    assert rx.update(first, 0.0) == "GAP_CMD"
    for i in range(1, 20):
        again = frozen(codec, codec.encode("GAP_CMD", values), e2e.counter(first.data))
        assert rx.update(again, i * 1e-3) is None
    stats = rx.stats()
    assert stats["timeouts"] == 1 and stats["repeated"] == 19 and not rx.valid("GAP_CMD")
    resumed = frozen(codec, codec.encode("GAP_CMD", values), e2e.counter(first.data) + 5)
    assert rx.update(resumed, 0.02) == "GAP_CMD" and rx.stats()["lost"] == 0


def test_bad_crc_policy_counts_but_delivers(db):
    codec = Codec(db)
    rx = Receiver(codec, ["GAP_CMD"], policy=RxPolicy(drop_bad_crc=False))
    msg = codec.encode("GAP_CMD", payload(codec, "GAP_CMD", "zero"))
    data = bytearray(msg.data)
    data[e2e.CRC_BYTE] ^= 0xFF
    bad = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, is_fd=True, data=data)
    assert rx.update(bad, 0.0) == "GAP_CMD"
    assert rx.stats()["crc_errors"] == rx.stats()["e2e_errors"] == 1


def test_timeout_and_recovery(db):
    codec = Codec(db)
    rx = Receiver(codec, ["PLANT_STATE"], timeout_cycles=3)
    assert codec.cycle_time("PLANT_STATE") == pytest.approx(1e-3)
    values = payload(codec, "PLANT_STATE", "zero")
    assert not rx.valid("PLANT_STATE")
    rx.update(codec.encode("PLANT_STATE", values), 0.0)
    assert rx.valid("PLANT_STATE")
    assert rx.check_timeouts(0.0029) == [] and rx.valid("PLANT_STATE")
    assert rx.check_timeouts(0.0031) == ["PLANT_STATE"] and not rx.valid("PLANT_STATE")
    for _ in range(7):                       # frames lost during the outage are not guessed
        codec.encode("PLANT_STATE", values)
    assert rx.update(codec.encode("PLANT_STATE", values), 0.01) == "PLANT_STATE"
    assert rx.valid("PLANT_STATE")
    assert rx.stats()["timeouts"] == 1 and rx.stats()["lost"] == 0


def test_out_of_range_clamped_and_counted(db):
    codec = Codec(db)
    rx = Receiver(codec, ["PLANT_STATE"])
    values = payload(codec, "PLANT_STATE", "zero") | {"YS": 0.3, "ACC_WHEEL": -float("inf")}
    rx.update(codec.encode("PLANT_STATE", values), 0.0)
    got = rx.values("PLANT_STATE")
    assert got["YS"] == pytest.approx(0.25) and got["ACC_WHEEL"] == pytest.approx(-500)
    assert codec.out_of_range == {"PLANT_STATE.YS": 1, "PLANT_STATE.ACC_WHEEL": 1}
    with pytest.raises(ValueError, match="NaN"):
        codec.encode("PLANT_STATE", values | {"YS": float("nan")})


def test_missing_or_unknown_signal_is_an_error(db):
    codec = Codec(db)
    values = payload(codec, "GAP_CMD", "zero")
    with pytest.raises(ValueError, match="missing"):
        codec.encode("GAP_CMD", {k: v for k, v in values.items() if k != "C_OPT"})
    with pytest.raises(ValueError, match="unknown"):
        codec.encode("GAP_CMD", values | {"BOGUS": 1})


def test_bad_frames_never_raise(db):
    codec = Codec(db)
    rx = Receiver(codec, ["GAP_CMD"])
    good = codec.encode("GAP_CMD", payload(codec, "GAP_CMD", "zero"))
    short = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=good.data[:3])
    stranger = can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\0" * 8)
    other = codec.encode("ECU_STATUS", payload(codec, "ECU_STATUS", "zero"))
    assert [rx.update(m, 0.0) for m in (short, stranger, other, good)] == [None, None, None, "GAP_CMD"]
    s = rx.stats()
    assert (s["malformed"], s["unknown"], s["ignored"], s["received"]) == (1, 1, 1, 1)
    assert codec.decode(short) is None and codec.decode(good)[0] == "GAP_CMD"


def test_value_table_signal_out_of_range_is_counted_and_passed_raw(db):
    """ECU-E07: a scaled signal is clamped to its nearest limit; an enum has none, it stays raw
    (the application rejects it) and is counted."""
    codec = Codec(db)
    rx = Receiver(codec, ["GAP_CMD"])
    unknown = max(Mode) + 5
    values = {**payload(codec, "GAP_CMD", "zero"), "MODE": unknown, "GAP_REF": 1.68e-3}
    assert rx.update(codec.encode("GAP_CMD", values), 0.0) == "GAP_CMD"
    got = rx.values("GAP_CMD")
    gap_ref = codec.message("GAP_CMD").get_signal_by_name("GAP_REF")
    assert got["MODE"] == unknown and got["GAP_REF"] == pytest.approx(gap_ref.maximum)
    assert codec.out_of_range == {"GAP_CMD.MODE": 1, "GAP_CMD.GAP_REF": 1}

def _random_values(message, rng) -> dict[str, float]:
    """A value in [minimum, maximum] for every signal: a whole number for integer signals, any
    real for scaled ones (the codec rounds, as cantools does)."""
    out = {}
    for s in message.signals:
        lo, hi = s.minimum, s.maximum
        if s.scale == 1 and s.offset == 0:
            out[s.name] = int(rng.integers(int(lo), int(hi), endpoint=True))
        else:
            out[s.name] = float(rng.uniform(lo, hi))
    return out


NAMES = signal_messages(Codec(load_database()))


@pytest.mark.parametrize("name", NAMES)
def test_compiled_codec_equals_cantools(db, name):
    """The compiled codec against cantools, the reference, in both directions: random physical
    values encode to cantools' bytes (E2E applied on top); random payloads decode to cantools'
    values, types included."""
    codec = Codec(db)
    message = db.get_message_by_name(name)
    data_id = codec.data_id(name)
    rng = np.random.default_rng(sum(map(ord, name)))
    for i in range(2000):
        values = _random_values(message, rng)
        want = bytearray(message.encode(values | dict.fromkeys(E2E_SIGNALS, 0), scaling=True,
                                        padding=False, strict=False))
        if data_id is not None:
            e2e.protect(want, data_id, i % e2e.COUNTER_MODULO)
        assert bytes(codec.encode(name, values).data) == bytes(want), values
        data = rng.integers(0, 256, message.length, dtype=np.uint8).tobytes()
        ref = message.decode(data, decode_choices=False, scaling=True)
        got = codec.decode(_frame(message, data))[1]
        assert got == ref and all(type(got[k]) is type(ref[k]) for k in ref), data.hex()
    assert codec.out_of_range == {}


def _frame(message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=message.frame_id, is_extended_id=message.is_extended_frame,
                       is_fd=True, data=data)


def _wild_values(message, rng) -> dict[str, float]:
    """Values of every given signal inside, at and beyond its limits (±inf for scaled ones); an
    enum's values stay within its bits (passed on raw, they are encoded as they are)."""
    out = {}
    for s in message.signals:
        if s.name in E2E_SIGNALS:
            continue
        lo, hi, pick = s.minimum, s.maximum, rng.integers(6)
        if s.choices:
            out[s.name] = int(rng.integers(0, 1 << s.length))
        elif pick == 0:
            out[s.name] = (lo, hi)[int(rng.integers(2))]
        elif pick == 1 and s.scale != 1:
            out[s.name] = float(rng.choice([-np.inf, np.inf]))
        elif s.scale == 1 and s.offset == 0:
            out[s.name] = int(rng.integers(int(lo) - 3, int(hi) + 3, endpoint=True))
        else:
            out[s.name] = float(rng.uniform(lo - (hi - lo), hi + (hi - lo)))
    return out


@pytest.mark.parametrize("name", NAMES)
def test_compiled_range_rule_equals_generic(db, name):
    """Beyond the limits the compiled path does what the generic one (cantools and a loop over the
    limits) does: the same bytes and counts on send; on receive of arbitrary payloads the same
    values, types and counts."""
    fast, slow = Codec(db), Codec(db, compiled=False)
    message = db.get_message_by_name(name)
    rng = np.random.default_rng(7 + sum(map(ord, name)))
    fast_rx, slow_rx = Counter(), Counter()
    for _ in range(2000):
        values = _wild_values(message, rng)
        assert bytes(fast.encode(name, values).data) == bytes(slow.encode(name, values).data), values
        msg = _frame(message, rng.integers(0, 256, message.length, dtype=np.uint8).tobytes())
        got, want = fast.receive(name, msg, fast_rx), slow.receive(name, msg, slow_rx)
        assert got == want and all(type(got[k]) is type(want[k]) for k in want), msg.data.hex()
    assert fast.out_of_range == slow.out_of_range and fast.out_of_range
    assert list(fast.out_of_range) == list(slow.out_of_range)
    assert fast_rx == slow_rx and list(fast_rx) == list(slow_rx)
    assert fast_rx[f"{name}.E2E_COUNTER"] > 0     # counter 15 is outside [0, 14], on every message


def _raw_frame(message, raws: dict[str, int]) -> can.Message:
    """A frame with the given raw integers (two's complement) in place, zeros elsewhere."""
    raw = 0
    for s in message.signals:
        raw |= (raws.get(s.name, 0) & ((1 << s.length) - 1)) << s.start
    return _frame(message, raw.to_bytes(message.length, "little"))


@pytest.mark.parametrize("name", NAMES)
def test_receive_range_rule_at_half_a_step(db, name):
    """On receive, a raw value one step beyond a limit is outside (counted, a scaled signal clamped
    to the limit, an enum passed raw); the raw value at the limit is inside. Both codecs."""
    message = db.get_message_by_name(name)
    for codec in (Codec(db), Codec(db, compiled=False)):
        for s in message.signals:
            for limit, beyond in ((s.minimum, -1), (s.maximum, +1)):
                at = round((limit - s.offset) / s.scale)
                lowest, highest = (-(1 << s.length - 1), (1 << s.length - 1) - 1) if s.is_signed \
                    else (0, (1 << s.length) - 1)
                counts = Counter()
                got = codec.receive(name, _raw_frame(message, {s.name: at}), counts)
                assert got[s.name] == pytest.approx(limit) and counts == {}, (s.name, limit)
                if not lowest <= at + beyond <= highest:
                    continue                        # no raw value beyond this limit
                got = codec.receive(name, _raw_frame(message, {s.name: at + beyond}), counts)
                assert counts == {f"{name}.{s.name}": 1}, (s.name, limit)
                want = (at + beyond) * s.scale + s.offset if s.choices else limit
                assert got[s.name] == want, (s.name, limit)


@pytest.mark.parametrize("name", NAMES)
def test_send_range_rule_at_the_limits(db, name):
    """On send there is no tolerance: a limit is inside, anything beyond is outside, down to the
    next float; a NaN in any signal raises before anything is counted. Both codecs."""
    message = db.get_message_by_name(name)
    base = payload(Codec(db), name, "zero")
    for codec in (Codec(db), Codec(db, compiled=False)):
        for s in message.signals:
            if s.name in E2E_SIGNALS:
                continue
            for limit, direction in ((s.minimum, -np.inf), (s.maximum, np.inf)):
                codec.out_of_range.clear()
                codec.encode(name, base | {s.name: limit})
                assert codec.out_of_range == {}, (s.name, limit)
                beyond = float(np.nextafter(limit, direction))
                frame = codec.encode(name, base | {s.name: beyond})
                assert codec.out_of_range == {f"{name}.{s.name}": 1}, (s.name, beyond)
                if not s.choices:
                    assert codec.decode(frame)[1][s.name] == pytest.approx(limit, abs=abs(s.scale) / 2)
            codec.out_of_range.clear()
            with pytest.raises(ValueError, match=f"{name}.{s.name} is NaN"):
                codec.encode(name, dict.fromkeys(base, 1e9) | {s.name: float("nan")})
            assert codec.out_of_range == {}


def test_encode_takes_decoded_values_back(db):
    """E2E fields given to encode are ignored (the frame gets its own), so decoded values can be
    sent again; a missing signal is still an error when they are there."""
    codec = Codec(db)
    first = codec.encode("PLANT_STATE", payload(codec, "PLANT_STATE", "max"))
    _, values = codec.decode(first)
    again = codec.encode("PLANT_STATE", values)
    assert bytes(again.data[1:]) != bytes(first.data[1:])          # the next counter
    assert codec.decode(again)[1] | dict.fromkeys(E2E_SIGNALS, 0) == values | dict.fromkeys(E2E_SIGNALS, 0)
    values.pop("YS")
    with pytest.raises(ValueError, match=r"missing signals \['YS'\]"):
        codec.encode("PLANT_STATE", values)


SYNTHETIC_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B

BO_ 100 SCALED: 6 A
 SG_ STEP : 0|16@1+ (2,-10) [-10|1000] "" B
 SG_ NEGATIVE : 16|16@1- (-0.5,3) [-100|100] "" B
 SG_ LEVEL : 32|3@1+ (1,0) [0|5] "" B

BO_ 101 MOTOROLA: 8 A
 SG_ BIG : 7|12@0+ (0.5,0) [0|1000] "" B
 SG_ SMALL : 16|8@1- (1,0) [-100|100] "" B

VAL_ 100 LEVEL 0 "off" 1 "low" 2 "high" ;
"""


@pytest.mark.parametrize("name", ["SCALED", "MOTOROLA"])
def test_other_conversions_and_layouts_equal_cantools(name):
    """A DBC beyond the bench's: integer-linear and negative-scale conversions (SCALED, compiled,
    the first through cantools' own conversion), a big-endian signal (MOTOROLA: cantools' path)."""
    import cantools

    db = cantools.database.load_string(SYNTHETIC_DBC, database_format="dbc", strict=True)
    message = db.get_message_by_name(name)
    fast, slow = Codec(db), Codec(db, compiled=False)
    rng = np.random.default_rng(3)
    fast_rx, slow_rx = Counter(), Counter()
    for _ in range(500):
        values = _random_values(message, rng)
        want = message.encode(values, scaling=True, padding=False, strict=False)
        assert bytes(fast.encode(name, values).data) == want == bytes(slow.encode(name, values).data)
        wild = _wild_values(message, rng)
        assert bytes(fast.encode(name, wild).data) == bytes(slow.encode(name, wild).data), wild
        data = rng.integers(0, 256, message.length, dtype=np.uint8).tobytes()
        ref = message.decode(data, decode_choices=False, scaling=True)
        got = fast.decode(_frame(message, data))[1]
        assert got == ref and all(type(got[k]) is type(ref[k]) for k in ref), data.hex()
        got = fast.receive(name, _frame(message, data), fast_rx)
        assert got == slow.receive(name, _frame(message, data), slow_rx)
    assert fast.out_of_range == slow.out_of_range and fast.out_of_range
    assert fast_rx == slow_rx and fast_rx


def test_receiver_same_on_both_codecs(db):
    """A receiver over the compiled codec counts and delivers what one over the generic codec
    does, frame by frame: good frames, bad CRCs, repeated and skipped counters, wrong lengths,
    values beyond the limits, timeouts."""
    src = Codec(db)
    rng = np.random.default_rng(11)
    names = ["PLANT_STATE", "GAP_CMD", "ECU_STATUS"]
    frames = []
    for i in range(3000):
        name = names[i % 3]
        msg = src.encode(name, _wild_values(db.get_message_by_name(name), rng))
        kind = rng.integers(8)
        if kind == 0:
            msg.data[e2e.CRC_BYTE] ^= 1 << int(rng.integers(8))
        elif kind == 1:
            frames.append(msg)                               # sent twice: repeated
        elif kind == 2:
            src.encode(name, payload(src, name, "zero"))     # one lost
        elif kind == 3:
            msg = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, is_fd=True,
                              data=msg.data[:-1])
        frames.append(msg)
    fast, slow = Receiver(Codec(db), names), Receiver(Codec(db, compiled=False), names)
    for i, msg in enumerate(frames):
        now = i * 1e-3 + (0.05 if i > len(frames) // 2 else 0.0)    # one gap: a timeout each
        assert fast.update(msg, now) == slow.update(msg, now), i
        for name in names:
            assert fast.values(name) == slow.values(name) and fast.valid(name) == slow.valid(name)
    stats = fast.stats()
    assert stats == slow.stats()
    assert all(stats[k] > 0 for k in ("received", "crc_errors", "lost", "repeated", "timeouts",
                                      "malformed", "out_of_range")), stats


def test_codec_encode_is_cantools_plus_e2e(db):
    """Codec.encode's frame = cantools' encoding of the clamped values with E2E applied."""
    codec = Codec(db)
    for name in signal_messages(codec):
        m = db.get_message_by_name(name)
        values = payload(codec, name, "max")
        frame = codec.encode(name, values)
        want = bytearray(m.encode(values | dict.fromkeys(E2E_SIGNALS, 0), scaling=True, padding=False,
                                  strict=False))
        if codec.data_id(name) is not None:
            e2e.protect(want, codec.data_id(name), 0)
        assert bytes(frame.data) == bytes(want), name


def test_bench_codec_prints_one_json_document(capsys):
    """``hil bench codec --json``: both paths timed for every message and operation, the document
    alone on stdout."""
    import json

    from hil.benchmarks.codec import OPERATIONS, PATHS
    from hil.cli import main

    assert main(["bench", "codec", "--json", "--repeat", "1", "--number", "5"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert list(doc["us_per_call"]) == NAMES
    for rows in doc["us_per_call"].values():
        assert all(rows[op][path] > 0 for op in OPERATIONS for path in PATHS), rows


def test_a_run_start_resynchronizes_every_other_message():
    """ECU-E06 between runs: after BENCH_CONTROL start the first frame of every other message is
    new whatever its counter (a new run's PLANT_STATE 0 may repeat the last run's last counter);
    BENCH_CONTROL itself is still judged against its own last counter."""
    from hil.contract.enums import Clock, Command, Scenario

    codec = Codec(load_database())
    rx = Receiver(codec, ["PLANT_STATE", "BENCH_CONTROL"])
    run1, run2 = Codec(codec.db), Codec(codec.db)      # each run's plant starts its counter at 0
    ps = {**codec.initial_values("PLANT_STATE"), "TICK": 0}
    assert rx.update(run1.encode("PLANT_STATE", ps), 0.0) == "PLANT_STATE"          # counter 0
    start = {"COMMAND": Command.START, "SCENARIO": Scenario.PASSIVE, "CLOCK": Clock.LOCKSTEP}
    assert rx.update(run2.encode("PLANT_STATE", ps), 1e-3) is None                 # 0 again
    assert rx.update(run1.encode("BENCH_CONTROL", start), 2e-3) == "BENCH_CONTROL"
    assert rx.update(Codec(codec.db).encode("PLANT_STATE", ps), 3e-3) == "PLANT_STATE"
    assert rx.stats()["lost"] == 0 and rx.stats()["repeated"] == 1


def test_counter_15_fails_the_check():
    """ECU-E01, ECU-E03: counter value 15, reserved by profile 11 and never sent, fails the
    profile's check even under the CRC computed for it: dropped as a CRC error, the last counter
    kept (the next frame counts the gap)."""
    codec = Codec(load_database())
    rx = Receiver(codec, ["GAP_CMD"])
    cmd = {"TICK": 0, "MODE": Mode.ACTIVE, "GAP_REF": 1e-4, "C_OPT": 0.0}
    first = codec.encode("GAP_CMD", cmd)                  # counter 0
    bad = bytearray(codec.encode("GAP_CMD", cmd).data)    # counter 1 ...
    e2e.protect(bad, codec.data_id("GAP_CMD"), e2e.RESERVED_COUNTER)   # ... sent as 15
    assert e2e.counter(bad) == 15 and not e2e.check(bad, codec.data_id("GAP_CMD"))
    assert rx.update(first, 0.0) == "GAP_CMD"
    assert rx.update(can.Message(arbitration_id=first.arbitration_id, is_extended_id=False,
                                 is_fd=True, data=bad), 1e-3) is None
    assert rx.update(codec.encode("GAP_CMD", cmd), 2e-3) == "GAP_CMD"   # counter 2
    stats = rx.stats()
    assert stats["crc_errors"] == 1 and stats["e2e_errors"] == 1 and stats["lost"] == 1


def test_fresh_codec_has_its_own_counters_and_the_same_frames(db):
    """Codec.fresh(): the same frames as a codec built anew, on counters of its own from 0."""
    base = Codec(db)
    values = {"COMMAND": Command.START, "SCENARIO": Scenario.ACTIVE2, "CLOCK": Clock.LOCKSTEP}
    first = base.encode("BENCH_CONTROL", values)
    fork = base.fresh()
    again, new = fork.encode("BENCH_CONTROL", values), Codec(db).encode("BENCH_CONTROL", values)
    assert again.data == new.data == first.data          # counter 0 in each
    assert base.encode("BENCH_CONTROL", values).data != first.data   # the original's went on
    fork.encode("GAP_CMD", {"MODE": Mode.ACTIVE, "TICK": 0, "GAP_REF": 2e-3, "C_OPT": 0.0})
    assert fork.out_of_range == {"GAP_CMD.GAP_REF": 1} and not base.out_of_range
