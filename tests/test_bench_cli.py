"""``hil run`` refuses bad input with one line and exit 2, and leaves no run folder behind."""

from __future__ import annotations

import subprocess
import sys

import pytest

from hil.cli import build_parser, main


@pytest.mark.parametrize("args, says", [
    (["--duration", "-1"], "--duration"),
    (["--duration", "1e9"], "--duration"),
    (["--duration", "0"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--case", "nope"], "unknown case 'nope'"),
    (["--bus", "foo:bar"], "unknown python-can interface 'foo'"),
    (["--out", "/proc/hil-run-test"], "cannot write"),
    (["--clock", "sometimes"], "invalid choice"),
])
def test_bad_value_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, args, says) -> None:
    """In this process (`python -m hil` itself runs as a subprocess in the DBC test below and in
    every bench test): what `hil run`
    prints and returns, argparse's exit included."""
    monkeypatch.chdir(tmp_path)
    try:
        code = main(["run", *args])
    except SystemExit as exc:    # argparse's usage errors
        code = exc.code
    out, err = capsys.readouterr()
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and says in lines[0] and lines[0].startswith("hil run: error:")
    assert "Traceback" not in err and out == ""
    assert not (tmp_path / "runs").exists()


def test_help_is_plain_and_lists_what_a_user_chooses() -> None:
    top = build_parser().format_help()
    assert ":mod:" not in top and "``" not in top
    run = build_parser("run")._subparsers._group_actions[0].choices["run"].format_help()
    for text in ("passive, active1, active2", "lockstep: each plant tick waits", "--plant",
                 "--controller", "--log-format", "--no-mf4"):
        assert text in " ".join(run.split()), text


def test_dbc_errors_are_prefixed_with_the_whole_command(tmp_path) -> None:
    from importlib import resources

    from hil.contract.codec import DBC_FILE

    text = resources.files("hil.contract").joinpath(DBC_FILE).read_text()
    bad = tmp_path / "nolimits.dbc"
    bad.write_text(text.replace('SG_ YS : 48|24@1- (1e-07,0) [-0.25|0.25]',
                                'SG_ YS : 48|24@1- (1e-07,0) [0|0]'))
    p = subprocess.run([sys.executable, "-m", "hil", "dbc", "check", "--dbc", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr.strip() == ("hil dbc check: error: PLANT_STATE.YS: no [minimum|maximum] in the "
                                "DBC (every signal needs its limits)")


@pytest.mark.slow
def test_fit_writes_where_asked_and_leaves_the_packaged_model(tmp_path) -> None:
    from importlib import resources

    packaged = resources.files("hil.plant").joinpath("damper_fit.json")
    before = packaged.read_bytes()
    p = subprocess.run([sys.executable, "-m", "hil", "fit", "--out", str(tmp_path / "fit.json")],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "fitting" in p.stderr and f"wrote {tmp_path / 'fit.json'}" in p.stderr
    assert (tmp_path / "fit.json").stat().st_size > 1000
    assert packaged.read_bytes() == before


def test_a_node_loads_python_can_without_its_mf4_support() -> None:
    """`hil ecu|plant|controller` (hil.cli.NODE_COMMANDS) start without asammdf and pandas."""
    code = ("import atexit, sys\n"
            "atexit.register(lambda: print(sorted(m for m in ('asammdf', 'pandas', 'can')"
            " if sys.modules.get(m))))\n"
            "from hil.cli import main\n"
            "main(['ecu', '--help'])\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-1] == "['can']"
