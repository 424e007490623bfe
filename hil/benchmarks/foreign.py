"""``hil bench foreign``: what each bench process absorbs of foreign traffic, per kind, side by side.

One bench run per clock (``--clocks``, lockstep and real time), the runner in this process (as
``hil bench latency`` runs it), on an embedded bus of its own. Once the plant runs, the run goes
through phases: a quiet one, then for each kind of ``--kinds`` a flood of ``--rate`` datagrams a
second for ``--phase`` seconds (:mod:`hil.benchmarks.flood`, a process of its own) followed by a
quiet one. At each phase's edges the CPU time of every bench process (``/proc/PID/stat``), the
plant ticks the runner has read and the plant's late ticks (its heartbeat) are taken.

What a process pays for one foreign datagram of a kind is its CPU time during that kind's flood
beyond what the same run's quiet phases cost it per plant tick, times the ticks of the flood
phase, divided by the datagrams sent (µs per datagram: ``cpu_us``); what it could absorb with a
whole CPU to itself is 1 / that (``absorb_per_s``). A process whose kernel filter drops the kind
pays nothing measurable (the CPU clock's 10 ms steps bound it: ``resolution_us``). The pace of
the bench (plant ticks per second) and its late ticks (from the plant's heartbeats, 100 ms apart)
are given per phase: the quiet phases are the same run's floor.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

from hil.bench.foreign import describe
from hil.benchmarks import flood
from hil.benchmarks.latency import cpu_seconds
from hil.config import Config
from hil.transport.connect import embedded_bus

PROCESSES = ("runner", "plant", "controller", "ecu")
#: After a flood ends, its phase lasts this much longer [s]: what was still queued is read in it.
DIGEST = 0.3
CLK_TCK = os.sysconf("SC_CLK_TCK")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate", type=float, default=5000.0,
                   help="datagrams or frames per second of each flood (default 5000)")
    p.add_argument("--phase", type=float, default=2.0, help="seconds of each flood (default 2)")
    p.add_argument("--calm", type=float, default=1.5,
                   help="seconds of quiet before and after each flood (default 1.5)")
    p.add_argument("--kinds", default="garbage,foreign-id",
                   help=f"comma-separated, of {', '.join(flood.KINDS)} (default garbage,foreign-id; "
                        "dbc-id fails the run by design)")
    p.add_argument("--clocks", default="lockstep,realtime", help="default lockstep,realtime")
    p.add_argument("--case", default="active2")


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class _Phases:
    """Drives the phases of one run from a thread; each edge is a sample of every process."""

    def __init__(self, run, spec: str, out: Path, kinds: list[str], rate: float, phase: float,
                 quiet: float) -> None:
        self.run, self.spec, self.out = run, spec, out
        self.kinds, self.rate, self.phase, self.quiet = kinds, rate, phase, quiet
        self.samples: list[dict] = []       # {"at", "label", "cpu": {proc: s}, "ticks", "late"}
        self.sent: dict[str, dict] = {}
        self.error: str | None = None
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._drive, daemon=True)

    def _sample(self, label: str) -> None:
        pids = {"runner": os.getpid(), **json.loads((self.out / "nodes.json").read_text())}
        hb = self.run.control.heartbeat.get("HEARTBEAT_PLANT", {})
        self.samples.append({"at": time.monotonic(), "label": label,
                             "cpu": {n: cpu_seconds(p) for n, p in pids.items()},
                             "ticks": self.run.stream.last_plant_tick,
                             "late": int(hb.get("LATE_TICKS", 0))})

    def _wait(self, seconds: float) -> bool:
        return not self._stop.wait(seconds)

    def _drive(self) -> None:
        try:
            while self.run.stream is None or self.run.stream.last_plant_tick < 0:
                if not self._wait(0.05):
                    return
            self._wait(0.5)                    # past the start's own work
            self._sample("quiet")
            for kind in self.kinds:
                if not self._wait(self.quiet):
                    return
                proc = flood.start(self.spec, kind, self.rate, self.phase)
                try:
                    first = proc.stdout.readline()      # {"start": ...}: sending begins now
                    if not first:
                        self.error = f"the {kind} flood did not start: {proc.stderr.read()[-500:]}"
                        return
                    self._sample("start " + kind)
                    last = proc.stdout.readline()
                    self._wait(DIGEST)
                    self._sample(kind)
                    self.sent[kind] = json.loads(last)
                finally:
                    from hil.runtime.process import terminate
                    terminate(proc)
                    for pipe in (proc.stdout, proc.stderr):
                        pipe.close()
            self._wait(self.quiet)
            self._sample("quiet")
        except Exception as exc:  # noqa: BLE001 - reported with the run's table, the run goes on
            self.error = f"{type(exc).__name__}: {exc}"

    def stop(self) -> None:
        self._stop.set()
        self.thread.join()

    def table(self) -> dict:
        """Per kind and process ``cpu_us`` and ``absorb_per_s``; per phase the pace and late ticks."""
        s = self.samples
        # Quiet spans: from each sample that ends a flood (or the first) to the next flood's start.
        quiet = [(a, b) for a, b in zip(s, s[1:], strict=False)
                 if not a["label"].startswith("start ")]
        floods = {b["label"]: (a, b) for a, b in zip(s, s[1:], strict=False)
                  if a["label"].startswith("start ")}
        q_ticks = sum(b["ticks"] - a["ticks"] for a, b in quiet)
        q_secs = sum(b["at"] - a["at"] for a, b in quiet)
        q_late = sum(b["late"] - a["late"] for a, b in quiet)
        per_tick = {p: sum(b["cpu"][p] - a["cpu"][p] for a, b in quiet) / q_ticks
                    for p in PROCESSES if q_ticks} if q_ticks else {}
        out = {"quiet": {"ticks_per_s": q_ticks / q_secs if q_secs else None,
                         "late_pct": min(100.0, 100.0 * q_late / q_ticks) if q_ticks else None,
                         "cpu_us_per_tick": {p: v * 1e6 for p, v in per_tick.items()}},
               "kinds": {}}
        for kind, (a, b) in floods.items():
            ticks, secs = b["ticks"] - a["ticks"], b["at"] - a["at"]
            n = self.sent.get(kind, {}).get("sent") or 0
            row = {"sent": n, "ticks_per_s": ticks / secs if secs else None,
                   "late_pct": min(100.0, 100.0 * (b["late"] - a["late"]) / ticks) if ticks else None,
                   "resolution_us": 1e6 / CLK_TCK / n if n else None, "cpu_us": {}, "absorb_per_s": {}}
            for p in PROCESSES:
                if p not in per_tick or not n:
                    continue
                extra = (b["cpu"][p] - a["cpu"][p]) - per_tick[p] * ticks
                us = extra / n * 1e6
                row["cpu_us"][p] = us
                row["absorb_per_s"][p] = 1e6 / us if us > row["resolution_us"] else None
            out["kinds"][kind] = row
        return out


def measure(cfg: Config, clock: str, args: argparse.Namespace, kinds: list[str], work: Path) -> dict:
    from hil.bench.session import BenchRun, RunOptions

    span = args.calm + len(kinds) * (args.phase + args.calm + 0.5) + 2.0
    # Lockstep runs at ~1.4 x real time on the 2-core VM, slower under a flood: a duration of
    # twice the span's wall time leaves room; real time takes the span plus the start.
    duration = round(span * (2.0 if clock == "lockstep" else 1.0) + 1.0)
    with embedded_bus() as bus:
        opts = RunOptions(case=args.case, clock=clock, duration=duration, bus=bus.spec,
                          out=work / clock, progress=False, mf4=False)
        run = BenchRun(cfg, opts)
        phases = _Phases(run, bus.spec, work / clock, kinds, args.rate, args.phase, args.calm)
        phases.thread.start()
        try:
            m = run.execute()
        finally:
            phases.stop()
    return {"clock": clock, "duration_s": duration, "exit_reason": m.exit_reason,
            "frames_lost": m.frames_lost, "late_fraction": m.late_fraction,
            "runner_dropped": m.bus_counts.get("runner", {}).get("dropped"),
            "foreign": m.foreign, "error": phases.error, **phases.table()}


def _cell(v: float | None, fmt: str = "8.1f") -> str:
    return "-".rjust(int(fmt.split(".")[0])) if v is None else format(v, fmt)


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.cli import UsageError, print_json

    kinds = [k for k in args.kinds.split(",") if k]
    clocks = [c for c in args.clocks.split(",") if c]
    if bad := [k for k in kinds if k not in flood.KINDS]:
        raise UsageError(f"--kinds: unknown {', '.join(bad)}; known: {', '.join(flood.KINDS)}")
    if bad := [c for c in clocks if c not in ("lockstep", "realtime")]:
        raise UsageError(f"--clocks: unknown {', '.join(bad)}; known: lockstep, realtime")
    results = []
    with tempfile.TemporaryDirectory(prefix="hil-bench-foreign-") as tmp:
        for clock in clocks:
            _say(f"hil bench foreign: {clock} run, {', '.join(kinds)} at {args.rate:g}/s for "
                 f"{args.phase:g} s each, {args.calm:g} s quiet around each ...")
            with contextlib.redirect_stdout(sys.stderr):
                results.append(measure(cfg, clock, args, kinds, Path(tmp)))
    if args.json:
        print_json({"rate": args.rate, "phase_s": args.phase, "quiet_s": args.calm, "runs": results})
        return 0 if results else 1
    print(f"hil bench foreign: {args.rate:g}/s of each kind for {args.phase:g} s; µs of CPU per "
          "datagram beyond the same run's quiet phases (per plant tick), from /proc; absorbs: "
          "datagrams/s on a whole CPU (-: within the CPU clock's resolution, ±)")
    head = "".join(f"{p + ' µs':>15}" for p in PROCESSES)
    for r in results:
        q = r["quiet"]
        late = "-" if r["late_fraction"] is None else f"{100 * r['late_fraction']:.1f} %"
        print(f"\n{r['clock']} ({r['duration_s']:g} s): {r['exit_reason']}, late ticks {late}; "
              f"{describe(r['foreign'])}")
        if r["error"]:
            print(f"  phases: {r['error']}")
        print(f"  {'phase':<12}{'sent':>7}{'ticks/s':>9}{'late %':>8}{head}")
        print(f"  {'quiet':<12}{'':>7}{_cell(q['ticks_per_s'], '9.0f')}{_cell(q['late_pct'], '8.2f')}"
              + "".join(f"{_cell(q['cpu_us_per_tick'].get(p), '11.1f')}/tck" for p in PROCESSES))
        for kind, row in r["kinds"].items():
            print(f"  {kind:<12}{row['sent']:>7}{_cell(row['ticks_per_s'], '9.0f')}"
                  f"{_cell(row['late_pct'], '8.2f')}"
                  + "".join(f"{_cell(row['cpu_us'].get(p), '15.1f')}" for p in PROCESSES)
                  + f"   (± {row['resolution_us'] or 0:.1f})")
            print(f"  {'  absorbs /s':<36}" + "".join(
                f"{_cell(row['absorb_per_s'].get(p), '15.0f'):>15}" for p in PROCESSES))
        print(f"  runner's socket dropped {r['runner_dropped']}, frames lost {r['frames_lost']}; "
              f"foreign {json.dumps({k: v['count'] for k, v in r['foreign'].items()})}")
    return 0 if results else 1
