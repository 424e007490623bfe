"""``hil bench latency``: the bench's control loop against the floor of the bus it runs on.

In one run, on the same kind of bus (``--bus``, default: a fresh embedded hub for each part):

* the floor: a bare python-can ping-pong with the bench's topology and frame sizes, no codec, no
  model. A "plant" peer sends a PLANT_STATE-sized frame every tick on absolute deadlines with the
  tick number in it; an "ECU" peer answers each one with an ECU_STATUS frame (hop 2), a
  "controller" peer answers each one with a GAP_CMD frame (the command path, on the bus at the
  same time), and a listener receives everything, as ``hil run``'s logger does. The latency is
  from just before the plant's send to the ECU answer received back at the plant: two hops, as
  in the bench.
* the bench: a short ``hil run`` in real time; its loop latency is measured the same way
  (PLANT_STATE k handed to the bus -> ECU_STATUS k received by the plant), with the codec, E2E,
  the scheduler, the ECU's valve loop and the controller's traffic in between.

``ratio_p50`` = bench p50 / floor p50 (target: <= 1.5). The first ``WARMUP`` ticks of the floor are
not counted (connections, caches).

``--options`` also runs the bench once per real-time variant (default, ``--gc disable``, ``--rt``,
``--rt --gc disable``; interleaved over ``--repeat`` rounds) and prints what each one changes in
tick lateness and loop latency, side by side, in the same session.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.config import Config
from hil.runtime.timing import percentiles
from hil.transport.connect import BusUnavailable, add_bus_arguments, bus_from_args

WARMUP = 200
TICK = struct.Struct("<I")
STOP_BYTE = 0xFF


def variants() -> dict[str, list[str]]:
    """The node options compared by ``--options`` (name -> node arguments)."""
    last = str(max(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else "0"
    return {"default": [], "gc-disable": ["--gc", "disable"], "rt": ["--rt"],
            "rt+gc-disable": ["--rt", "--gc", "disable"], f"rt+cpu{last}": ["--rt", "--cpu", last]}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--ticks", type=int, default=3000, help="floor: ping-pong ticks (default 3000)")
    p.add_argument("--duration", type=float, default=3.0,
                   help="bench: simulated seconds of the realtime run (default 3)")
    p.add_argument("--case", default="active2", help="bench case (default active2)")
    p.add_argument("--options", action="store_true",
                   help="also run the bench with each real-time option (--gc disable, --rt, both)")
    p.add_argument("--repeat", type=int, default=1, help="with --options: interleaved rounds (default 1)")
    p.add_argument("--out", metavar="DIR", help="keep the bench run folders here (default: a temp dir)")


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- the floor: bare python-can peers ---------------------------------------------------------

def _ids() -> dict[str, tuple[int, int]]:
    from hil.contract.codec import Codec, load_database
    codec = Codec(load_database())
    return {n: (codec.message(n).frame_id, codec.message(n).length)
            for n in ("PLANT_STATE", "GAP_CMD", "ECU_STATUS")}


def _frame(arb_id: int, length: int, tick: int, stop: bool = False):
    import can
    data = bytearray(length)
    TICK.pack_into(data, 0, tick)
    if stop:
        data[-1] = STOP_BYTE
    return can.Message(arbitration_id=arb_id, is_extended_id=False, is_fd=True, bitrate_switch=True,
                       data=data)


def peer(role: str, spec: str, ticks: int, period: float, out: str | None) -> int:
    """One floor peer (``python -m hil.benchmarks.latency ROLE SPEC TICKS PERIOD [OUT]``)."""
    from hil.config import load
    from hil.transport.connect import open_bus

    ids = _ids()
    ps, cmd, st = ids["PLANT_STATE"], ids["GAP_CMD"], ids["ECU_STATUS"]
    rx = {"plant": [st[0], cmd[0]], "ecu": [ps[0], cmd[0]], "controller": [ps[0], st[0]],
          "listener": None}[role]
    bus = open_bus(spec, load()["bus"], receive_ids=rx)
    print("ready", flush=True)
    try:
        if role == "plant":
            return _ping(bus, ps, st, ticks, period, out)
        answer = {"ecu": st, "controller": cmd}.get(role)
        frames = 0
        while True:
            msg = bus.recv(30.0)
            if msg is None:
                return 1
            frames += 1
            if msg.arbitration_id == ps[0]:
                stop = msg.data[-1] == STOP_BYTE
                if answer is not None:
                    bus.send(_frame(answer[0], answer[1], TICK.unpack_from(msg.data)[0], stop))
                if stop:
                    return 0
    finally:
        bus.shutdown()


def _ping(bus, ps: tuple[int, int], st: tuple[int, int], ticks: int, period: float,
          out: str | None) -> int:
    sent = np.full(ticks, np.nan)
    back = np.full(ticks, np.nan)
    lateness = np.zeros(ticks)
    k, t0 = 0, time.perf_counter()
    deadline = t0 + period
    last_rx = t0
    while True:
        now = time.perf_counter()
        if k < ticks and now >= deadline:
            msg = _frame(ps[0], ps[1], k)
            lateness[k] = now - deadline
            sent[k] = time.perf_counter()
            bus.send(msg)
            k, deadline = k + 1, deadline + period
            continue
        msg = bus.recv(max(deadline - now, 0.0) if k < ticks else 0.2)
        t = time.perf_counter()
        if msg is not None:
            last_rx = t
            if msg.arbitration_id == st[0]:
                j = TICK.unpack_from(msg.data)[0]
                if j < ticks and np.isnan(back[j]):
                    back[j] = t
        if k >= ticks and (np.all(~np.isnan(back)) or t - last_rx > 1.0):
            break
    bus.send(_frame(ps[0], ps[1], ticks, stop=True))
    lat = (back - sent)[WARMUP:]
    doc = {"latency_s": lat[~np.isnan(lat)].tolist(), "lost": int(np.isnan(lat).sum()),
           "late_ticks": int(np.count_nonzero(lateness > 0.5 * period))}
    Path(out).write_text(json.dumps(doc))
    return 0


def floor(spec: str | None, ticks: int, period: float, work: Path) -> dict:
    """The ping-pong with the bench's topology on ``spec`` (None: a fresh embedded hub)."""
    from hil.transport.hub import EmbeddedHub

    hub = None
    if spec is None:
        hub = EmbeddedHub().start()
        spec = f"remote:{hub.url}"
    procs: list[subprocess.Popen] = []
    out = work / "floor.json"
    try:
        def start(role: str) -> subprocess.Popen:
            p = subprocess.Popen([sys.executable, "-m", "hil.benchmarks.latency", role, spec, str(ticks),
                                  repr(period), str(out)], stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
            procs.append(p)
            line = p.stdout.readline().decode().strip()
            if line != "ready":
                raise RuntimeError(f"floor peer {role} did not start (exit {p.poll()})")
            return p
        for role in ("listener", "controller", "ecu"):
            start(role)
        ping = start("plant")
        ping.wait(timeout=ticks * period * 5 + 60)
        for p in procs:
            p.wait(timeout=10)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        if hub is not None:
            hub.stop()
    doc = json.loads(out.read_text())
    lat = np.array(doc["latency_s"])
    return {**percentiles(lat), "lost": doc["lost"], "late_ticks": doc["late_ticks"], "bus": spec}


# --- the bench -------------------------------------------------------------------------------

def bench_run(cfg: Config, spec: str | None, case: str, duration: float, out: Path,
              node_args: list[str]) -> dict:
    from hil.bench.runner import BenchRun, RunOptions

    opts = RunOptions(case=case, clock="realtime", duration=duration, bus=spec, out=out,
                      progress=False, extra_node_args=node_args)
    return BenchRun(cfg, opts).execute()


def _summary(m: dict) -> dict:
    plant = (m.get("nodes") or {}).get("plant") or {}
    return {"exit_reason": m["exit_reason"], "late_fraction": m.get("late_fraction"),
            "lateness_us": m.get("tick_lateness_us"), "loop_latency_us": m.get("loop_latency_us"),
            "loop_latency_from_tick_us": m.get("loop_latency_from_tick_us"),
            "processing_us": m.get("tick_processing_us"),
            "answer_timeouts": m.get("answer_timeouts"), "frames_lost": m.get("frames_lost"),
            "rt": plant.get("rt"), "gc": plant.get("gc")}


def _three(d: dict | None) -> dict:
    d = d or {}
    return {k: d.get(k) for k in ("p50", "p99", "max")}


def _fmt(d: dict | None) -> str:
    if not d or d.get("p50") is None:
        return f"{'-':>26}"
    return f"{d['p50']:7.0f} {d['p99']:8.0f} {d['max']:9.0f}"


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.bench.runner import RunError
    from hil.cli import UsageError, print_json

    try:
        spec, cfg["bus"] = bus_from_args(args, cfg["bus"])
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.case not in cfg["cases"]:
        raise UsageError(f"unknown case {args.case!r}; known: {', '.join(cfg['cases'])}")
    period = cfg["bench"]["tick"]
    tmp = tempfile.TemporaryDirectory(prefix="hil-bench-latency-")
    work = Path(args.out) if args.out else Path(tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    try:
        _say(f"hil bench latency: floor, bare python-can ping-pong, {args.ticks} ticks of "
             f"{period * 1e3:g} ms on {spec or 'the embedded hub'} ...")
        fl = floor(spec, args.ticks, period, work)
        table = variants() if args.options else {"default": []}
        runs: dict[str, list[dict]] = {v: [] for v in table}
        for r in range(args.repeat if args.options else 1):
            for v, node_args in table.items():
                _say(f"hil bench latency: bench, hil run {args.case} realtime {args.duration:g} s "
                     f"{' '.join(node_args) or '(default options)'} (round {r + 1}) ...")
                m = bench_run(cfg, spec, args.case, args.duration, work / f"run-{v}-{r}", node_args)
                if m["exit_reason"] != "completed":
                    raise RunError(f"bench run {v}: {m['exit_reason']}")
                runs[v].append(_summary(m))
    except (RunError, BusUnavailable, RuntimeError, subprocess.TimeoutExpired) as exc:
        _say(f"hil bench latency: {exc}")
        return 1
    finally:
        tmp.cleanup()
    bench = runs["default"][0]
    doc = {"floor_us": _three(fl), "bench_us": _three(bench["loop_latency_us"]),
           "ratio_p50": (bench["loop_latency_us"]["p50"] / fl["p50"]
                         if fl.get("p50") and bench["loop_latency_us"].get("p50") else None),
           "target_ratio_p50": 1.5,
           "floor": fl, "bench": bench, "hops": 2, "tick_us": period * 1e6}
    if args.options:
        doc["options"] = runs
    if args.json:
        print_json(doc)
        return 0
    where = fl["bus"] if spec else "the embedded hub"
    print(f"latency of the control loop (plant -> ECU -> plant, 2 hops), µs, on {where}")
    print(f"  {'':28}{'p50':>7} {'p99':>8} {'max':>9}")
    print(f"  {'floor (bare python-can)':28}{_fmt(fl)}   lost {fl['lost']}")
    print(f"  {'bench (hil run, realtime)':28}{_fmt(bench['loop_latency_us'])}   "
          f"late ticks {100 * (bench['late_fraction'] or 0):.1f} %")
    print(f"  {'bench, from the tick':28}{_fmt(bench['loop_latency_from_tick_us'])}   "
          "(plant physics included)")
    ratio = doc["ratio_p50"]
    print(f"  ratio p50 bench / floor     {ratio:.2f}  (target <= 1.5)" if ratio else "  ratio: -")
    if args.options:
        print("\nwhat the real-time options change (same session; µs; per round)")
        print(f"  {'variant':16}{'late %':>7}   {'lateness p50/p99/max':>26}   "
              f"{'loop latency p50/p99/max':>26}   {'gc':>3}  granted")
        for r in range(args.repeat):
            for v in table:
                s = runs[v][r]
                rt = s.get("rt") or {}
                granted = rt.get("policy", "?") + (f" prio {rt['priority']}" if rt.get("priority") else "") \
                    + (f" cpu {','.join(map(str, rt.get('cpus', [])))}")
                n_gc = (s.get("gc") or {}).get("collections", "?")
                print(f"  {v:16}{100 * (s['late_fraction'] or 0):7.1f}   {_fmt(s['lateness_us'])}   "
                      f"{_fmt(s['loop_latency_us'])}   {n_gc:>3}  {granted}")
    return 0


def main(argv: list[str] | None = None) -> int:
    a = sys.argv[1:] if argv is None else argv
    role, spec, ticks, period = a[0], a[1], int(a[2]), float(a[3])
    return peer(role, spec, ticks, period, a[4] if len(a) > 4 else None)


if __name__ == "__main__":
    sys.exit(main())
