"""A long lockstep run with the memory of every process sampled as it goes (not in CI).

``python -m hil.bench.soak --duration 1800`` runs ``hil run --clock lockstep`` for that many
simulated seconds (lockstep goes as fast as the machine allows: on the shared 2-core VM about
real time, 300 s in 303 s), reads VmRSS of the runner and of each node from ``/proc`` every
``--every`` seconds, and prints a table (stderr) and a JSON verdict (stdout): memory flat within
±``--tolerance`` %, the run completed, 0 frames lost.

Fair to every process: the reference of a process is its first sample once the run has been
*running* (the first signals on disk, i.e. past the start-up and the kernels' compilation) for
``--warm-up`` seconds; a sample counts only while the plant still runs (its report, written when
it ends, is not there yet), so the end-of-run work is no part of the soak (its peak is shown,
``after_run_peak_mb``). Judged is the largest deviation from the reference over those samples
(``memory_band_pct``); ``memory_drift_pct`` is the last one's.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

WARM_UP_S = 60.0


class Sample(NamedTuple):
    t: float                        # seconds since the run started running (negative: before)
    rss_mb: dict[str, float | None]  # per process; None once it is gone
    steady: bool                    # past the warm-up, the plant still running
    ended: bool = False             # the plant has ended: the runner's end-of-run work


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _run(out: Path, duration: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hil", "run", "--clock", "lockstep", "--duration",
                             f"{duration:g}", "--out", str(out), "--no-figures", "--no-mf4", "--no-compare",
                             "-q", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _running(run_dir: Path) -> bool:
    """The plant's ticks have reached the disk: the run is past its start-up."""
    try:
        with open(run_dir / "signals.csv") as fh:
            return len(fh.readlines(4096)) > 1
    except OSError:
        return False


def memory_band(samples: list[Sample], names: list[str]) -> tuple[dict[str, float], dict[str, float]]:
    """Per process: the largest deviation [%] of its steady samples from the first one, and the
    last one's (the drift); processes with fewer than two steady samples are left out."""
    band, drift = {}, {}
    for name in names:
        vals = [s.rss_mb[name] for s in samples if s.steady and s.rss_mb.get(name) is not None]
        if len(vals) >= 2:
            dev = [100.0 * (v / vals[0] - 1.0) for v in vals]
            band[name] = max(dev, key=abs)
            drift[name] = dev[-1]
    return band, drift


def after_run_peak(samples: list[Sample]) -> dict[str, float]:
    """Per process, the largest RSS [MB] sampled after the plant ended (post-processing: not
    judged, shown because it is what a long run's end costs)."""
    peak: dict[str, float] = {}
    for s in samples:
        for name, v in s.rss_mb.items():
            if s.ended and v is not None:
                peak[name] = max(v, peak.get(name, 0.0))
    return peak


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.bench.soak", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1800.0,
                    help="simulated seconds of the lockstep run (default 1800)")
    ap.add_argument("--every", type=float, default=30.0, help="sampling period [s] (default 30)")
    ap.add_argument("--warm-up", type=float, default=WARM_UP_S,
                    help=f"seconds of running before the reference sample (default {WARM_UP_S:g})")
    ap.add_argument("--tolerance", type=float, default=5.0, help="memory band [%%] (default 5)")
    ap.add_argument("--out", metavar="DIR", help="run folder (default: a temporary one)")
    args = ap.parse_args(argv)
    run_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="hil-soak-")) / "soak"
    duration = args.duration
    print(f"soak: {duration:g} s lockstep, memory every {args.every:g} s after {args.warm_up:g} s "
          f"of running; run folder {run_dir}", file=sys.stderr, flush=True)
    proc = _run(run_dir, duration)
    samples: list[Sample] = []
    pids: dict[str, int] = {}
    t_run: float | None = None       # monotonic time the run was first seen running
    next_sample = 0.0
    while proc.poll() is None:
        time.sleep(0.5)
        now = time.monotonic()
        if not pids and (run_dir / "nodes.json").exists():
            pids = {"runner": proc.pid, **json.loads((run_dir / "nodes.json").read_text())}
        if t_run is None and pids and _running(run_dir):
            t_run = next_sample = now
        if t_run is None or now < next_sample:
            continue
        # Reference first: the sample taken on the warm-up's end (or the first one after it).
        next_sample = (t_run + args.warm_up if now < t_run + args.warm_up else now + args.every)
        plant_running = not (run_dir / "plant.json").exists()
        row = {n: rss_mb(p) for n, p in pids.items()}
        t = now - t_run
        samples.append(Sample(t, row, t >= args.warm_up and plant_running
                              and all(v is not None for v in row.values()), not plant_running))
        print(f"  {t:7.0f} s {'*' if samples[-1].steady else ' '} " + "  ".join(
            f"{n} {v:6.1f} MB" for n, v in row.items() if v is not None), file=sys.stderr, flush=True)
    out, err = proc.communicate()
    try:
        m = json.loads(out) if out.strip() else {}
    except ValueError:
        m = {}
    if not m:
        print(f"soak: the run gave no result:\n{err[-2000:]}", file=sys.stderr)
    band, drift = memory_band(samples, list(pids))
    ok = (len(band) == len(pids) > 0 and m.get("exit_reason") == "completed"
          and m.get("frames_lost") == 0 and all(abs(v) <= args.tolerance for v in band.values()))
    print(json.dumps({"ok": ok, "duration_s": duration, "wall_s": m.get("wall_s"),
                      "exit_reason": m.get("exit_reason"), "frames_logged": m.get("frames_logged"),
                      "frames_lost": m.get("frames_lost"), "warm_up_s": args.warm_up,
                      "tolerance_pct": args.tolerance, "memory_band_pct": band,
                      "memory_drift_pct": drift, "after_run_peak_mb": after_run_peak(samples),
                      "samples": [{"t_s": round(s.t), "steady": s.steady, **s.rss_mb}
                                  for s in samples]}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
