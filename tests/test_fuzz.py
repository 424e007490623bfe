"""Fuzzing the ECU from the DBC (issue 24): the properties of hil.testing.properties hold for the
emulated ECU on drawn sequences of valid and invalid frames (bounded: the `hil-ci` profile of
tests/conftest.py; `--hypothesis-profile=hil-long` for a long search, `--hil-ecu external
--hil-bus SPEC` against another ECU); a seeded defect is found, shrinks to a minimal sequence,
and its log replays (`hil replay`) to the same answers and the same violation.
"""

from __future__ import annotations

import json
from collections import Counter

import pytest
from hypothesis import find, given, note, settings

from hil.cli import main
from hil.config import load
from hil.testing.fuzz import Fuzzer

CFG = load()
SEEN: Counter[str] = Counter()        # what the drawn cases held (the coverage test reads it)


@pytest.fixture(scope="module")
def fuzzer(request):
    opt = request.config.getoption
    return Fuzzer(CFG, ecu=opt("--hil-ecu"), bus=opt("--hil-bus"))


@pytest.fixture(scope="module")
def failures(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz-failures")


def _count(case) -> None:
    SEEN["cases"] += 1
    SEEN["physical"] += case.physical
    for frames in case.ticks:
        SEEN["bursts"] += len(frames) > 3
        SEEN["no PLANT_STATE"] += not any(f.name == "PLANT_STATE" for f in frames)
        for f in frames:
            SEEN[f"{f.name} {f.e2e}"] += 1


def test_the_ecu_holds_its_properties(fuzzer, failures):
    """Every property on every drawn case; a failure's shrunk log is saved for `hil replay`."""

    @given(fuzzer.cases())
    def holds(case):
        _count(case)
        result, violations = fuzzer.run(case)
        if violations:
            path = result.save(failures / "shrunk")      # the last one saved is the minimal one
            note(f"shrunk log: {path} (hil replay {path})")
            raise AssertionError(f"{violations[0].prop}: {violations[0].text}; {len(violations)} "
                                 f"violations; log {path}; case {case.describe()}")

    holds()


def test_the_drawn_cases_cover_every_kind_of_frame():
    if not SEEN:
        pytest.skip("the property test did not run in this session (selected out)")
    kinds = {f"{m} {k}" for m in ("PLANT_STATE", "GAP_CMD") for k in ("ok", "crc", "freeze", "jump",
                                                                     "length")}
    assert kinds <= set(SEEN), sorted(kinds - set(SEEN))
    assert SEEN["bursts"] and SEEN["no PLANT_STATE"]
    assert 0 < SEEN["physical"] < SEEN["cases"]


def test_a_seeded_defect_is_found_shrunk_and_replayed(tmp_path, capsys):
    """accept_bad_crc (the ECU takes frames whose CRC fails): found, shrunk to a few frames — a
    good PLANT_STATE and one with a bad CRC, which the defective ECU answers — and the saved log
    replays into the same defect with the same answers and the same violation, into the clean
    ECU with a divergence at that tick and every property holding."""
    fz = Fuzzer(CFG, defect="accept_bad_crc")
    minimal = find(fz.cases(max_ticks=2, burst=1), lambda case: bool(fz.run(case)[1]),
                   settings=settings(max_examples=300))
    result, violations = fz.run(minimal)
    assert violations and violations[0].prop == "answers"
    frames = [f for frames in minimal.ticks for f in frames]
    # drawn: up to 2 ticks of up to 3 frames; shrunk to 2 when the machine lets Hypothesis finish
    assert len(frames) <= 4, minimal.describe()
    assert any(f.name == "PLANT_STATE" and f.e2e == "crc" for f in frames), minimal.describe()
    log = result.save(tmp_path / "shrunk")

    rc = main(["replay", str(log), "--defect", "accept_bad_crc", "--no-report", "--json"])
    same = json.loads(capsys.readouterr().out)
    assert rc == 0 and same["comparison"]["divergences"] == 0
    assert same["properties"]["violated"] == ["answers"]
    assert same["properties"]["violations"][0]["tick"] == violations[0].tick

    rc = main(["replay", str(log), "--no-report", "--json"])
    clean = json.loads(capsys.readouterr().out)
    assert rc == 1 and clean["comparison"]["first"]["tick"] == violations[0].tick
    assert clean["comparison"]["first"]["signal"] == "ECU_STATUS.TICK"     # no answer to it
    assert clean["properties"]["violations"] == []
