"""A long lockstep run with the memory of every process sampled as it goes (not in CI).

``python -m hil.bench.soak --duration 1800`` runs ``hil run --clock lockstep`` for that many
simulated seconds (lockstep goes as fast as the machine: on the 2-core VM about real time, see the
README), reads VmRSS of the runner, the hub and each node from ``/proc`` every ``--every`` seconds,
and prints a table (stderr) and a JSON verdict (stdout): memory flat within ±``--tolerance`` %
(each process's last sample against its first after the warm-up minute), the run completed,
0 frames lost.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WARM_UP_S = 60.0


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.bench.soak", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1800.0,
                    help="simulated seconds of the lockstep run (default 1800)")
    ap.add_argument("--every", type=float, default=30.0, help="sampling period [s] (default 30)")
    ap.add_argument("--tolerance", type=float, default=5.0, help="memory band [%%] (default 5)")
    ap.add_argument("--out", metavar="DIR", help="run folder (default: a temporary one)")
    args = ap.parse_args(argv)
    run_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="hil-soak-")) / "soak"
    duration = args.duration
    print(f"soak: {duration:g} s lockstep, memory every {args.every:g} s", file=sys.stderr,
          flush=True)
    proc = _run(run_dir, duration)
    start = time.monotonic()
    samples: list[tuple[float, dict[str, float | None]]] = []
    pids: dict[str, int] = {}
    while proc.poll() is None:
        time.sleep(min(args.every, 5.0) if not pids else args.every)
        if not pids and (run_dir / "nodes.json").exists():
            pids = {"runner": proc.pid, **json.loads((run_dir / "nodes.json").read_text())}
        if pids:
            row = {n: rss_mb(p) for n, p in pids.items()}
            samples.append((time.monotonic() - start, row))
            print(f"  {samples[-1][0]:7.0f} s  " + "  ".join(
                f"{n} {v:6.1f} MB" for n, v in row.items() if v is not None), file=sys.stderr,
                flush=True)
    out, err = proc.communicate()
    m = json.loads(out) if out.strip() else {}
    # While the run runs: every process alive, past the warm-up (the end-of-run work is not a soak).
    running = [(t, r) for t, r in samples if all(v is not None for v in r.values())]
    steady = [(t, r) for t, r in running if t >= WARM_UP_S] or running
    ok = bool(steady) and m.get("exit_reason") == "completed" and m.get("frames_lost") == 0
    drift = {}
    for name in pids:
        vals = [r[name] for _, r in steady if r.get(name) is not None]
        if len(vals) >= 2:
            drift[name] = 100.0 * (vals[-1] / vals[0] - 1.0)
            ok = ok and abs(drift[name]) <= args.tolerance
    print(json.dumps({"ok": ok, "duration_s": duration, "wall_s": m.get("wall_s"),
                      "exit_reason": m.get("exit_reason"), "frames_logged": m.get("frames_logged"),
                      "frames_lost": m.get("frames_lost"), "memory_drift_pct": drift,
                      "samples": [{"t_s": round(t), **r} for t, r in samples]}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
