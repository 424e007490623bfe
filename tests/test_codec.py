"""Codec and Receiver: round trip at the limits, E2E, counters, timeouts, range rule."""

from __future__ import annotations

import can
import pytest

from hil.contract import e2e
from hil.contract.codec import E2E_SIGNALS, Codec, Receiver, RxPolicy, load_database
from hil.contract.enums import Mode


@pytest.fixture(scope="module")
def db():
    return load_database()


def payload(codec: Codec, name: str, which: str) -> dict[str, float]:
    pick = {"min": lambda s: s.minimum, "max": lambda s: s.maximum,
            "zero": lambda s: min(max(0, s.minimum), s.maximum)}[which]
    return {s.name: pick(s) for s in codec.message(name).signals if s.name not in E2E_SIGNALS}


@pytest.mark.parametrize("which", ["min", "max", "zero"])
def test_round_trip_at_limits(db, which):
    codec = Codec(db)
    rx = Receiver(codec, codec.names)
    for name in codec.names:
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
    for name in codec.names:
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


@pytest.mark.parametrize("name", [m.name for m in load_database().messages])
def test_compiled_layout_equals_cantools(db, name):
    """The compiled codec against cantools, the reference, in both directions: random physical
    values encode to cantools' bytes; random payloads decode to cantools' values."""
    import numpy as np

    from hil.contract.codec import Layout

    message = db.get_message_by_name(name)
    assert Layout.fits(message)
    layout = Layout(message)
    rng = np.random.default_rng(sum(map(ord, name)))
    for _ in range(2000):
        values = _random_values(message, rng)
        want = message.encode(values, scaling=True, padding=False, strict=False)
        assert bytes(layout.encode(values)) == want, values
        data = rng.integers(0, 256, message.length, dtype=np.uint8).tobytes()
        ref = message.decode(data, decode_choices=False, scaling=True)
        got = layout.decode(data)
        assert got == ref and all(type(got[k]) is type(ref[k]) for k in ref), data.hex()


def test_codec_encode_is_cantools_plus_e2e(db):
    """Codec.encode's frame = cantools' encoding of the clamped values with E2E applied."""
    from hil.contract import e2e

    codec = Codec(db)
    for name in codec.names:
        m = db.get_message_by_name(name)
        values = payload(codec, name, "max")
        frame = codec.encode(name, values)
        want = bytearray(m.encode(values | dict.fromkeys(E2E_SIGNALS, 0), scaling=True, padding=False,
                                  strict=False))
        if codec.data_id(name) is not None:
            e2e.protect(want, codec.data_id(name), 0)
        assert bytes(frame.data) == bytes(want), name
