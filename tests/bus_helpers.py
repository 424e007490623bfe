"""Node processes for the multi-process bus tests.

``python tests/bus_helpers.py node ROLE SPEC TICKS``: one node on the bus SPEC. ``plant`` sends
PLANT_STATE at 1 kHz (absolute deadlines), ``controller`` answers each PLANT_STATE with GAP_CMD,
``ecu`` answers each GAP_CMD with ECU_STATUS (TICK echoed). Prints ``ready`` once connected, then
one JSON line: receiver stats, out-of-order ticks, frames per message, and for the plant the
round trip (PLANT_STATE k → GAP_CMD k) and loop (→ ECU_STATUS k) latencies, and the bus's own
counts (frames the kernel dropped, datagrams refused, sends without the lock).

``python tests/bus_helpers.py measure [TICKS]``: a fresh embedded bus + the three nodes, prints
the summary.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter

from hil.config import load
from hil.contract.codec import Codec, Receiver, load_database
from hil.transport.connect import embedded_bus, open_bus

ANSWERS = {"controller": ("PLANT_STATE", "GAP_CMD"), "ecu": ("GAP_CMD", "ECU_STATUS")}
WATCHED = ["PLANT_STATE", "GAP_CMD", "ECU_STATUS"]
LAST_SEEN = {"plant": "ECU_STATUS", "controller": "ECU_STATUS", "ecu": "GAP_CMD"}  # own frames never return
IDLE_LIMIT = 3.0
#: How long a node waits for its first frame: the others may still be starting (imports on a
#: loaded machine take seconds); the idle limit counts only once frames have come.
START_LIMIT = 60.0


def percentile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


def _values(codec: Codec, name: str, tick: int) -> dict[str, float]:
    values = codec.initial_values(name)
    values.update(TICK=tick)
    if name == "PLANT_STATE":
        values.update(YS=1e-3 * (tick % 100), VX=-1e-4 * (tick % 50))
    return values


def run_node(role: str, spec: str, ticks: int) -> dict:
    codec = Codec(load_database())
    rx = Receiver(codec, WATCHED)
    bus = open_bus(spec, load().bus)
    print("ready", flush=True)
    last_tick: dict[str, int] = {}
    out_of_order, frames = 0, Counter()
    sent_at: dict[int, float] = {}
    rtt, loop = [], []
    period, k = 1e-3, 0
    deadline = t_last = time.perf_counter()
    done = False
    while not done:
        now = time.perf_counter()
        if role == "plant" and k < ticks and now >= deadline:
            bus.send(codec.encode("PLANT_STATE", _values(codec, "PLANT_STATE", k)))
            sent_at[k] = now
            k, deadline = k + 1, deadline + period
            continue
        wait = deadline - now if role == "plant" and k < ticks else 0.2
        msg = bus.recv(max(wait, 0.0))
        now = time.perf_counter()
        if msg is None:
            idle = IDLE_LIMIT if frames else START_LIMIT
            done = now - t_last > idle or (role == "plant" and k >= ticks and now - t_last > 0.5)
            continue
        t_last = now
        name = rx.update(msg, now)
        if name is None:
            continue
        frames[name] += 1
        tick = rx.values(name)["TICK"]
        out_of_order += name in last_tick and tick <= last_tick[name]
        last_tick[name] = tick
        if role == "plant" and tick in sent_at:
            (rtt if name == "GAP_CMD" else loop).append(now - sent_at[tick])
        trigger, answer = ANSWERS.get(role, (None, None))
        if name == trigger:
            bus.send(codec.encode(answer, _values(codec, answer, tick)))
        done = last_tick.get(LAST_SEEN[role]) == ticks - 1
    bus.shutdown()
    rx_stats = rx.stats()
    rx_stats.pop("per_message")
    report = {"role": role, "stats": rx_stats, "out_of_order": out_of_order, "frames": dict(frames),
              "bus": {k: getattr(bus, k, None) for k in ("dropped", "rejected", "unordered")}}
    if role == "plant":
        report.update(rtt_ms=[percentile(rtt, 0.5) * 1e3, percentile(rtt, 0.99) * 1e3],
                      loop_ms=[percentile(loop, 0.5) * 1e3, percentile(loop, 0.99) * 1e3])
    return report


def run_bench(spec: str, ticks: int, timeout: float = 60.0) -> dict[str, dict]:
    """Start controller, ecu, then plant as separate processes; their reports by role.
    Each process is ended by its pid if it overruns."""
    procs = {}
    try:
        for role in ("controller", "ecu", "plant"):
            p = subprocess.Popen([sys.executable, __file__, "node", role, spec, str(ticks)],
                                 stdout=subprocess.PIPE, text=True)
            procs[role] = p
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError(f"{role} did not connect")
        reports = {}
        for role, p in procs.items():
            out, _ = p.communicate(timeout=timeout)
            reports[role] = json.loads(out.strip().splitlines()[-1])
        return reports
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()


def main(argv: list[str]) -> int:
    if argv[0] == "node":
        print(json.dumps(run_node(argv[1], argv[2], int(argv[3]))), flush=True)
        return 0
    ticks = int(argv[1]) if len(argv) > 1 else 5000
    with embedded_bus() as bus:
        print(json.dumps(run_bench(bus.spec, ticks), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
