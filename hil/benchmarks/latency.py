"""``hil bench latency``: each embedded bus option, its floor and the bench on it, side by side.

In one run, for every bus option (:data:`OPTIONS`; ``--bus SPEC`` measures that bus alone):

* the floor: a bare python-can ping-pong with the bench's topology and frame sizes, no codec, no
  model. A "plant" peer sends a PLANT_STATE-sized frame every tick on absolute deadlines with the
  tick number in it; an "ECU" peer answers each one with an ECU_STATUS frame (hop 2), a
  "controller" peer answers each one with a GAP_CMD frame (the command path, on the bus at the
  same time), and a listener receives everything, as ``hil run``'s logger does. The latency is
  from just before the plant's send to the ECU answer received back at the plant: two hops, as
  in the bench. Every peer records the frames it received: ``lost`` counts the frames some peer
  should have had and did not, ``order_violations`` the frames a peer saw in another order than
  the listener (0: one global frame order).
* the bare loop: a 1 kHz sleep loop alone, just before the bench: its late ticks are what the
  machine gives any real-time loop now.
* the bench: a short ``hil run`` in real time; its loop latency is measured the same way
  (PLANT_STATE k handed to the bus -> ECU_STATUS k received by the plant), with the codec, E2E,
  the scheduler, the ECU's valve loop and the controller's traffic in between. CPU per tick of
  every process of the bench (runner, nodes, a bus process if the option has one) comes from the OS
  (``/proc/PID/stat``, user + system), over the middle of the run, divided by the plant ticks run
  meanwhile (``cpu_us_per_tick``; a bench that falls behind runs fewer ticks per millisecond) and
  by its wall time (``cpu_us_per_ms``).

``ratio_p50`` = bench p50 / floor p50 (target: <= 1.2). ``fastest`` is the option with the lowest
floor p50 among those that lost no frame and kept one global order: the embedded bus
(:func:`hil.transport.connect.embedded_bus`) was chosen from these numbers, against
python-can-remote's hub (its figures are in docs/performance.md). The first ``WARMUP``
ticks of the floor are not counted (connections, caches).

``--options`` also runs the bench once per real-time variant (default, ``--gc disable``, ``--rt``,
``--rt --gc disable``, ``--rt --cpu LAST``; interleaved over ``--repeat`` rounds) on the first bus
option. A bench run that fails (on a bus option or in a variant) is reported in the table with
its reason and the benchmark goes on; it exits 1 only when no bus option was measured.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from hil.config import Config
from hil.runtime.timing import percentiles
from hil.transport.connect import (
    NO_SOCKETCAN,
    BusUnavailable,
    add_bus_arguments,
    bus_from_args,
    embedded_bus,
    socketcan_available,
)
from hil.transport.multicast import DEFAULT_GROUP, free_port

WARMUP = 200
TICK = struct.Struct("<I")
STOP_BYTE = 0xFF
TARGET_RATIO = 1.2
#: The embedded bus options compared side by side (name -> what it is).
OPTIONS = {
    "udp_loopback": "the embedded bus: python-can udp_multicast frames, pinned to the loopback",
    "udp_multicast": "python-can's stock udp_multicast interface (its own routing)",
    "socketcan": "SocketCAN's vcan0 (python-can's socketcan interface; the kernel's CAN_RAW)",
}
#: The default of ``--buses``: the embedded bus against python-can's stock one (SocketCAN where
#: asked for: ``--buses udp_loopback,socketcan``; on a host without it, in tools/vcan-guest).
DEFAULT_BUSES = ("udp_loopback", "udp_multicast")


def variants() -> dict[str, list[str]]:
    """The node options compared by ``--options`` (name -> node arguments)."""
    last = str(max(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else "0"
    return {"default": [], "gc-disable": ["--gc", "disable"], "rt": ["--rt"],
            "rt+gc-disable": ["--rt", "--gc", "disable"], f"rt+cpu{last}": ["--rt", "--cpu", last]}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--buses", default=",".join(DEFAULT_BUSES),
                   help=f"bus options to compare, comma-separated, of {', '.join(OPTIONS)} "
                        f"(default: {','.join(DEFAULT_BUSES)})")
    p.add_argument("--ticks", type=int, default=3000, help="floor: ping-pong ticks (default 3000)")
    p.add_argument("--duration", type=float, default=3.0,
                   help="bench: simulated seconds of the realtime run (default 3)")
    p.add_argument("--loop", type=float, default=3.0,
                   help="bare 1 kHz loop before each bench run: seconds (default 3)")
    p.add_argument("--case", default="active2", help="bench case (default active2)")
    p.add_argument("--rt", action="store_true",
                   help="the floor's peers, the bare loop and the bench's nodes SCHED_FIFO, as "
                        "`hil run --rt` schedules the nodes: like compared with like")
    p.add_argument("--options", action="store_true",
                   help="also run the bench with each real-time option (--gc disable, --rt, both)")
    p.add_argument("--repeat", type=int, default=1, help="with --options: interleaved rounds (default 1)")
    p.add_argument("--out", metavar="DIR", help="keep the bench run folders here (default: a temp dir)")


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- the bus options -------------------------------------------------------------------------

def multicast_device(group: str) -> str:
    """The network device this machine's routes send ``group`` out of (``ip route get``)."""
    try:
        done = subprocess.run(["ip", "-j", "route", "get", group], capture_output=True, text=True,
                              timeout=5, check=True)
        return str(json.loads(done.stdout)[0]["dev"])
    except (OSError, subprocess.SubprocessError, ValueError, LookupError) as exc:
        raise BusUnavailable(f"cannot tell where {group} is routed (ip route get: {exc})") from None


@contextlib.contextmanager
def bus_option(name: str) -> Iterator[str]:
    """The spec of a fresh bus of option ``name``; :class:`BusUnavailable` (with why) if it
    cannot run on this machine."""
    if name == "udp_loopback":
        with embedded_bus() as bus:
            yield bus.spec
    elif name == "udp_multicast":
        device = multicast_device(DEFAULT_GROUP)
        if device != "lo":
            raise BusUnavailable(
                f"python-can's udp_multicast would send out of {device}, off this machine (its "
                "multicast route); measured only where that route is the loopback "
                "(`ip route add 224.0.0.0/4 dev lo`, e.g. in a network namespace)")
        yield f"udp_multicast:{DEFAULT_GROUP}:{free_port()}"
    elif name == "socketcan":
        if not socketcan_available():
            raise BusUnavailable(NO_SOCKETCAN + " (tools/vcan-guest runs it in a guest that has it)")
        yield "vcan0"
    else:
        raise ValueError(f"--buses: unknown bus option {name!r}; known: {', '.join(OPTIONS)}")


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


def _receivers() -> dict[str, list[int] | None]:
    ids = _ids()
    ps, cmd, st = ids["PLANT_STATE"][0], ids["GAP_CMD"][0], ids["ECU_STATUS"][0]
    return {"plant": [st, cmd], "ecu": [ps, cmd], "controller": [ps, st], "listener": None}


def peer(role: str, spec: str, ticks: int, period: float, out: str, rt: bool = False) -> int:
    """One floor peer (``python -m hil.benchmarks.latency ROLE SPEC TICKS PERIOD OUT [rt]``);
    writes the frames it received, in order, to ``OUT.ROLE.json``. With ``rt`` the plant, ECU and
    controller peers take the SCHED_FIFO priority of their bench node (`hil run --rt`); the
    listener, like the bench's runner, stays SCHED_OTHER."""
    from hil.config import load
    from hil.runtime import realtime
    from hil.transport.connect import open_bus

    ids = _ids()
    ps, cmd, st = ids["PLANT_STATE"], ids["GAP_CMD"], ids["ECU_STATUS"]
    bus = open_bus(spec, load().bus, receive_ids=_receivers()[role])
    if rt and role in realtime.PRIORITY_OFFSET:
        realtime.apply(role, True, warn=_say)
    print("ready", flush=True)
    seen: list[tuple[int, int]] = []
    try:
        if role == "plant":
            return _ping(bus, ps, st, ticks, period, out, seen)
        answer = {"ecu": st, "controller": cmd}.get(role)
        while True:
            msg = bus.recv(30.0)
            if msg is None:
                return 1
            seen.append((msg.arbitration_id, TICK.unpack_from(msg.data)[0]))
            if msg.arbitration_id == ps[0]:
                stop = msg.data[-1] == STOP_BYTE
                if answer is not None:
                    bus.send(_frame(answer[0], answer[1], TICK.unpack_from(msg.data)[0], stop))
                if stop:      # the last answers of the others may still be on their way
                    while (msg := bus.recv(0.5)) is not None:
                        seen.append((msg.arbitration_id, TICK.unpack_from(msg.data)[0]))
                    return 0
    finally:
        Path(f"{out}.{role}.json").write_text(json.dumps(seen))
        bus.shutdown()


def _ping(bus, ps: tuple[int, int], st: tuple[int, int], ticks: int, period: float,
          out: str, seen: list[tuple[int, int]]) -> int:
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
            j = TICK.unpack_from(msg.data)[0]
            seen.append((msg.arbitration_id, j))
            if msg.arbitration_id == st[0] and j < ticks and np.isnan(back[j]):
                # at the bus's receive time stamp, as the bench's plant takes its answers
                # (hil.runtime.node.Runtime): the frame's age when read is not the loop's
                back[j] = t - max(0.0, time.time() - msg.timestamp)
        if k >= ticks and (np.all(~np.isnan(back)) or t - last_rx > 1.0):
            break
    bus.send(_frame(ps[0], ps[1], ticks, stop=True))
    while (msg := bus.recv(0.3)) is not None:      # the last tick's command, still on its way
        seen.append((msg.arbitration_id, TICK.unpack_from(msg.data)[0]))
    lat = (back - sent)[WARMUP:]
    doc = {"latency_s": lat[~np.isnan(lat)].tolist(),
           "late_ticks": int(np.count_nonzero(lateness > 0.5 * period))}
    Path(f"{out}.result.json").write_text(json.dumps(doc))
    return 0


def order_check(seen: dict[str, list[tuple[int, int]]], ticks: int) -> tuple[int, int]:
    """``(lost, order_violations)`` of the floor from what each peer received.

    Lost: frames of ticks ``0..ticks-1`` a peer's filters accept that it did not get (the
    listener accepts all three kinds). Order: for each peer, the listener's sequence restricted
    to the frames both have; every position where the peer's own sequence differs counts.
    """
    ids = _ids()
    kinds = [ids[n][0] for n in ("PLANT_STATE", "GAP_CMD", "ECU_STATUS")]
    rx = _receivers()
    lost = violations = 0
    reference = [f for f in seen.get("listener", []) if f[1] < ticks]
    for role, frames in seen.items():
        accepted = set(rx[role] or kinds)
        got = [f for f in frames if f[1] < ticks]
        lost += len(accepted) * ticks - len(set(got))
        if role == "listener":
            continue
        mine = set(got)
        ref = [f for f in reference if f in mine]
        own = [f for f in got if f in set(ref)]
        violations += sum(a != b for a, b in zip(ref, own, strict=False))
    return lost, violations


def _start(args: list[str]) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "hil.benchmarks.latency", *args],
                         stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
    return p


def _ready(role: str, p: subprocess.Popen) -> None:
    if p.stdout.readline().decode().strip() != "ready":
        raise RuntimeError(f"floor peer {role} did not start (exit {p.poll()})")


def floor(spec: str, ticks: int, period: float, work: Path, rt: bool = False) -> dict:
    """The ping-pong with the bench's topology on ``spec``; ``cpu_us_per_tick``: the CPU each peer
    spent from the moment all were ready to its exit (from the OS), per tick of the ping-pong."""
    procs: dict[str, subprocess.Popen] = {}
    out = str(work / "floor")
    extra = ["rt"] if rt else []
    cpu: dict[str, float] = {}
    try:
        # The answering peers start together (their start-up is import time), the plant once
        # they all listen.
        for role in ("listener", "controller", "ecu"):
            procs[role] = _start([role, spec, str(ticks), repr(period), out, *extra])
        for role, p in procs.items():
            _ready(role, p)
        procs["plant"] = _start(["plant", spec, str(ticks), repr(period), out, *extra])
        _ready("plant", procs["plant"])
        start = {role: cpu_seconds(p.pid) for role, p in procs.items()}
        for role, p in procs.items():
            end = _cpu_at_exit(p, ticks * period * 5 + 60 if role == "plant" else 10)
            if end is not None and start[role] is not None:
                cpu[role] = (end - start[role]) / ticks * 1e6
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    doc = json.loads(Path(f"{out}.result.json").read_text())
    seen = {r: [tuple(f) for f in json.loads(Path(f"{out}.{r}.json").read_text())]
            for r in ("plant", "ecu", "controller", "listener")}
    lost, violations = order_check(seen, ticks)
    lat = np.array(doc["latency_s"])
    if cpu:
        cpu["total"] = sum(cpu.values())
    return {**percentiles(lat), "lost": lost, "order_violations": violations,
            "late_ticks": doc["late_ticks"], "bus": spec, "cpu_us_per_tick": cpu}


def _cpu_at_exit(p: subprocess.Popen, timeout: float) -> float | None:
    """The CPU seconds of ``p`` once it has exited, read before it is reaped (None: unknown)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if os.waitid(os.P_PID, p.pid, os.WEXITED | os.WNOWAIT | os.WNOHANG) is not None:
                cpu = cpu_seconds(p.pid)
                p.wait()
                return cpu
        except ChildProcessError:
            return None
        time.sleep(0.02)
    raise subprocess.TimeoutExpired(p.args, timeout)


def bare_loop(seconds: float, period: float, rt: bool = False) -> dict:
    """Late ticks of a bare 1 kHz sleep loop in a process of its own, now
    (:func:`hil.testing.machine.probe`; ``rt``: SCHED_FIFO as the emulated ECU)."""
    from hil.testing.machine import probe

    return probe(seconds, period, rt=rt).as_dict()


# --- CPU per tick from the OS ------------------------------------------------------------------

def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of process ``pid`` so far (``/proc/PID/stat``), None if gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuSampler:
    """Samples, five times a second in a thread, the CPU time of the runner (this process) and of
    the pids the run lists in ``nodes.json``, and the plant ticks run so far (``ticks()``, None
    before the run)."""

    def __init__(self, out: Path, ticks: Callable[[], int | None] = lambda: None) -> None:
        self.out, self.ticks = out, ticks
        self.samples: dict[str, list[tuple[float, float]]] = {}
        self.tick_samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> CpuSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        pids: dict[str, int] = {}
        while not self._stop.wait(0.2):
            if not pids and (self.out / "nodes.json").exists():
                with contextlib.suppress(OSError, ValueError):
                    pids = {"runner": os.getpid(),
                            **json.loads((self.out / "nodes.json").read_text())}
            now = time.monotonic()
            for name, pid in pids.items():
                cpu = cpu_seconds(pid)
                if cpu is not None:
                    self.samples.setdefault(name, []).append((now, cpu))
            ticks = self.ticks()
            if ticks is not None and ticks >= 0:
                self.tick_samples.append((now, ticks))

    def _window(self, duration: float) -> tuple[float, float] | None:
        """The middle 70 % of the run (which ends when the last node does)."""
        nodes = [s for n, s in self.samples.items() if n != "runner" and s]
        if not nodes:
            return None
        end = max(s[-1][0] for s in nodes)
        return end - 0.85 * duration, end - 0.15 * duration

    def per_tick(self, duration: float) -> dict[str, float]:
        """µs of CPU per plant tick run, for each process, over the middle of the run: a bench
        that falls behind runs fewer ticks per millisecond, so per millisecond of wall time
        (:meth:`per_ms`) it would look cheaper than it is. Empty without tick samples."""
        window = self._window(duration)
        inside = [x for x in self.tick_samples if window and window[0] <= x[0] <= window[1]]
        if len(inside) < 2 or inside[-1][1] <= inside[0][1]:
            return {}
        (t0, k0), (t1, k1) = inside[0], inside[-1]
        return self._rates(t0, t1, 1e6 / (k1 - k0))

    def per_ms(self, duration: float) -> dict[str, float]:
        """µs of CPU per millisecond of wall time, for each process, over the middle of the run."""
        window = self._window(duration)
        return self._rates(*window, None) if window else {}

    def _rates(self, lo: float, hi: float, per_tick: float | None) -> dict[str, float]:
        out = {}
        for name, s in self.samples.items():
            inside = [x for x in s if lo <= x[0] <= hi]
            if len(inside) >= 2 and inside[-1][0] > inside[0][0]:
                (t0, c0), (t1, c1) = inside[0], inside[-1]
                out[name] = (c1 - c0) * per_tick if per_tick is not None else (c1 - c0) / (t1 - t0) * 1e3
        out["total"] = sum(out.values())
        return out


# --- the bench -------------------------------------------------------------------------------

def bench_run(cfg: Config, spec: str | None, case: str, duration: float, out: Path,
              node_args: list[str], cpu: CpuSampler | None = None) -> dict:
    """A real-time ``hil run``'s metrics; ``cpu`` is given the plant ticks the runner has read."""
    from hil.bench.session import BenchRun, RunOptions

    # No bus.mf4: python-can's MF4Writer takes ~0.5 ms per frame after the run, for a file
    # nobody reads here.
    opts = RunOptions(case=case, clock="realtime", duration=duration, bus=spec, out=out,
                      progress=False, extra_node_args=node_args, mf4=False)
    run = BenchRun(cfg, opts)
    if cpu is not None:
        cpu.ticks = lambda: run.stream.last_plant_tick if run.stream is not None else None
    return run.execute().to_dict()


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


def measure(name: str, cfg: Config, args: argparse.Namespace, spec: str | None, work: Path,
            node_args: list[str]) -> dict:
    """Floor, bare loop and bench (with CPU per tick) on one bus."""
    period = cfg.bench.tick
    from hil.bench.session import RunError
    _say(f"hil bench latency: {name}: floor, bare python-can ping-pong, {args.ticks} ticks on {spec} ...")
    fl = floor(spec, args.ticks, period, work, args.rt)
    _say(f"hil bench latency: {name}: bare 1 kHz loop, {args.loop:g} s ...")
    loop = bare_loop(args.loop, period, args.rt)
    _say(f"hil bench latency: {name}: bench, hil run {args.case} realtime {args.duration:g} s "
         f"{' '.join(node_args) or '(default options)'} ...")
    with CpuSampler(work / "run") as cpu:
        m = bench_run(cfg, spec, args.case, args.duration, work / "run", node_args, cpu)
    if m["exit_reason"] != "completed":
        raise RunError(f"bench run on {name}: {m['exit_reason']}")
    bench = _summary(m)
    p50 = (bench["loop_latency_us"] or {}).get("p50")
    late = bench["late_fraction"]
    return {"bus": spec, "floor_us": _three(fl), "floor": fl, "bare_loop": loop,
            "bench_us": _three(bench["loop_latency_us"]), "bench": bench,
            "ratio_p50": p50 / fl["p50"] if p50 and fl.get("p50") else None,
            "late_vs_bare": (late / loop["late_fraction"] if late is not None and loop["late_fraction"]
                             else None),
            "cpu_us_per_tick": cpu.per_tick(args.duration),
            "cpu_us_per_ms": cpu.per_ms(args.duration)}


def fastest(results: dict[str, dict]) -> str | None:
    """The option with the lowest floor p50 (the bus's own latency: the bench's p50 on top of it
    is the scheduler's and the machine's) among those that lost nothing and kept one order."""
    ok = {n: r["floor_us"]["p50"] for n, r in results.items()
          if "error" not in r and r["floor"]["lost"] == 0 and r["floor"]["order_violations"] == 0
          and not r["bench"]["frames_lost"] and r["floor_us"]["p50"] is not None}
    return min(ok, key=ok.get) if ok else None


def run(args: argparse.Namespace, cfg: Config) -> int:
    from hil.bench.session import RunError
    from hil.cli import UsageError, print_json

    try:
        spec, bus = bus_from_args(args, cfg.bus)
        cfg = dataclasses.replace(cfg, bus=bus)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.case not in cfg.cases:
        raise UsageError(f"unknown case {args.case!r}; known: {', '.join(cfg.cases)}")
    names = [spec] if spec else [n.strip() for n in args.buses.split(",") if n.strip()]
    unknown = [n for n in names if n not in OPTIONS and n != spec]
    if unknown:
        raise UsageError(f"--buses: unknown bus option {unknown[0]!r}; known: {', '.join(OPTIONS)}")
    tmp = tempfile.TemporaryDirectory(prefix="hil-bench-latency-")
    root = Path(args.out) if args.out else Path(tmp.name)
    results: dict[str, dict] = {}
    options: dict[str, list[dict]] = {}
    try:
        for name in names:
            work = root / name.replace(":", "_").replace("/", "_")
            work.mkdir(parents=True, exist_ok=True)
            try:
                ctx = contextlib.nullcontext(spec) if spec else bus_option(name)
                with ctx as bus_spec:
                    results[name] = measure(name, cfg, args, bus_spec, work,
                                            ["--rt"] if args.rt else [])
                    if args.options and not options:
                        options = _options(name, cfg, args, bus_spec, work)
            except BusUnavailable as exc:
                _say(f"hil bench latency: {name}: not measured: {exc}")
                results[name] = {"error": str(exc)}
            except RunError as exc:     # this option's bench failed: the others still run
                _say(f"hil bench latency: {name}: {exc}")
                results[name] = {"error": str(exc), "failed": True}
    except (RuntimeError, subprocess.TimeoutExpired, OSError) as exc:
        _say(f"hil bench latency: {exc}")
        return 1
    finally:
        tmp.cleanup()
    best = fastest(results)
    doc = {"buses": results, "fastest": best, "default": "udp_loopback",
           "target_ratio_p50": TARGET_RATIO, "hops": 2, "tick_us": cfg.bench.tick * 1e6}
    if options:
        doc["options"] = options
    # Exit 1 when a bench failed and none was measured on any option.
    measured = any("error" not in r for r in results.values())
    code = 1 if not measured and any(r.get("failed") for r in results.values()) else 0
    if args.json:
        print_json(doc)
        return code
    _print(doc, args)
    return code


def _options(name: str, cfg: Config, args: argparse.Namespace, spec: str, work: Path) -> dict:
    """Each variant's summary per round, or ``{"error": why}`` for a run that did not complete:
    one failed variant is reported, the others still run."""
    from hil.bench.session import RunError
    table = variants()
    runs: dict[str, list[dict]] = {v: [] for v in table}
    for r in range(args.repeat):
        for v, node_args in table.items():
            _say(f"hil bench latency: {name}: bench with {' '.join(node_args) or 'default options'} "
                 f"(round {r + 1}) ...")
            try:
                m = bench_run(cfg, spec, args.case, args.duration, work / f"run-{v}-{r}", node_args)
            except RunError as exc:    # a variant that cannot start is a result too
                m = {"exit_reason": str(exc)}
            if m["exit_reason"] != "completed":
                _say(f"hil bench latency: {name}: bench with {v} failed: {m['exit_reason']}")
                runs[v].append({"error": m["exit_reason"]})
                continue
            runs[v].append(_summary(m))
    return runs


def _print(doc: dict, args: argparse.Namespace) -> None:
    policy = "SCHED_FIFO (--rt)" if args.rt else "SCHED_OTHER"
    print("control loop latency (plant -> ECU -> plant, 2 hops), µs, per bus option, one session;"
          f" floor, bare loop and bench {policy}")
    print(f"  {'bus':14}{'':9}{'p50':>7} {'p99':>8} {'max':>9}  {'ratio':>5}  lost order  late %  "
          f"bare %  CPU µs per plant tick run, per process")
    for name, r in doc["buses"].items():
        if "error" in r:
            print(f"  {name:14}not measured: {r['error']}")
            continue
        fl, b, cpu = r["floor"], r["bench"], r["cpu_us_per_tick"]
        lost = fl["lost"] + (b["frames_lost"] or 0)
        parts = ", ".join(f"{k} {v:.0f}" for k, v in cpu.items() if k != "total")
        per_ms = r["cpu_us_per_ms"].get("total", float("nan"))
        fcpu = fl.get("cpu_us_per_tick") or {}
        fparts = ", ".join(f"{k} {v:.0f}" for k, v in fcpu.items() if k != "total")
        ftotal = f"total {fcpu['total']:.0f} ({fparts})" if fcpu else "-"
        print(f"  {name:14}{'floor':9}{_fmt(fl)}  {'':5}  {'':4} {'':5}  {'':6}  {'':6}  {ftotal}")
        bare_cpu = r["bare_loop"].get("cpu_us_per_tick")
        if bare_cpu is not None:
            print(f"  {'':14}{'bare':9}{'':26}  {'':5}  {'':4} {'':5}  {'':6}  "
                  f"{100 * r['bare_loop']['late_fraction']:6.1f}  {bare_cpu:.0f} (one process "
                  "that only wakes at 1 kHz)")
        ratio = f"{r['ratio_p50']:5.2f}" if r["ratio_p50"] else "    -"
        order = fl["order_violations"]
        print(f"  {'':14}{'bench':9}{_fmt(b['loop_latency_us'])}  {ratio}  {lost:4d} {order:5d}"
              f"  {100 * (b['late_fraction'] or 0):6.1f}  {100 * r['bare_loop']['late_fraction']:6.1f}"
              f"  total {cpu.get('total', float('nan')):.0f} ({parts}); {per_ms:.0f} per ms of wall")
    print(f"  fastest that lost nothing, one order: {doc['fastest'] or '-'}; default: {doc['default']}"
          f"; target ratio p50 <= {doc['target_ratio_p50']}")
    if doc.get("options"):
        print("\nwhat the real-time options change (same session; µs; per round)")
        print(f"  {'variant':16}{'late %':>7}   {'lateness p50/p99/max':>26}   "
              f"{'loop latency p50/p99/max':>26}   {'gc':>3}  granted")
        for v, rounds in doc["options"].items():
            for s in rounds:
                if "error" in s:
                    print(f"  {v:16}failed: {s['error']}")
                    continue
                rt = s.get("rt") or {}
                granted = rt.get("policy", "?") + (f" prio {rt['priority']}" if rt.get("priority") else "") \
                    + (f" cpu {','.join(map(str, rt.get('cpus', [])))}")
                n_gc = (s.get("gc") or {}).get("collections", "?")
                print(f"  {v:16}{100 * (s['late_fraction'] or 0):7.1f}   {_fmt(s['lateness_us'])}   "
                      f"{_fmt(s['loop_latency_us'])}   {n_gc:>3}  {granted}")


def main(argv: list[str] | None = None) -> int:
    a = sys.argv[1:] if argv is None else argv
    role, spec, ticks, period = a[0], a[1], int(a[2]), float(a[3])
    return peer(role, spec, ticks, period, a[4], rt=a[5:] == ["rt"])


if __name__ == "__main__":
    sys.exit(main())
