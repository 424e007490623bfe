"""The package as a bench PC installs it: a wheel in a fresh venv, run from outside the checkout."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A venv holding only the wheel; its dependencies come from this test's environment through
    a path entry (no network, no second copy), and not this checkout's editable install."""
    if importlib.util.find_spec("setuptools") is None or importlib.util.find_spec("wheel") is None:
        pytest.skip("setuptools and wheel (the [test] extra) are needed to build the wheel offline")
    tmp = tmp_path_factory.mktemp("wheel")
    # From a copy of the sources: an in-tree build/ left by an earlier build cannot leak in.
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".git", "build", "runs", "*.egg-info", "__pycache__", ".*_cache", ".venv"))
    built = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                  "-w", str(tmp / "dist"), str(src)], tmp)
    assert built.returncode == 0, built.stderr[-2000:]
    wheel = next((tmp / "dist").glob("active_damper_hil-*.whl"))
    env_dir = tmp / "venv"
    venv.create(env_dir, with_pip=False)
    py = env_dir / "bin" / "python"
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     tmp).stdout.strip())
    # A plain path line: the directory joins sys.path, its .pth files (the editable finder) do not run.
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    inst = _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q",
                 str(wheel)], tmp)
    assert inst.returncode == 0, inst.stderr[-2000:]
    return env_dir


def test_wheel_carries_the_contract_and_runs_outside_the_checkout(installed, tmp_path):
    py, hil = installed / "bin" / "python", installed / "bin" / "hil"
    where = _run([str(py), "-c", "import hil, firmware_sim; print(hil.__file__, firmware_sim.__file__)"],
                 tmp_path)
    assert where.returncode == 0, where.stderr
    assert str(installed) in where.stdout and str(ROOT) not in where.stdout
    check = _run([str(hil), "dbc", "check", "--json"], tmp_path)
    assert check.returncode == 0, check.stderr[-2000:]
    assert json.loads(check.stdout)["problems"] == []
    out = tmp_path / "run"
    run = _run([str(hil), "run", "--clock", "lockstep", "--duration", "0.2", "--no-figures",
                "--json", "--out", str(out)], tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    m = json.loads(run.stdout)
    assert m["exit_reason"] == "completed" and m["ticks"] == 200
    assert m["rms_body_m"] == pytest.approx(m["mil_rms_body_m"], rel=1e-6)
