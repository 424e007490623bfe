"""What one 1 ms tick of the bench's frame exchange costs this machine, layer by layer.

The bench's target: at most 0.4 ms of CPU per 1 ms tick, all processes together. This measures,
side by side in one run, the same exchange as the bench (four processes; the plant ticks at
1 kHz and waits for ECU_STATUS and GAP_CMD; the ECU and the controller answer PLANT_STATE; a
listener reads everything) with nothing else done, on ever more of the bench's transport:

* ``C``: the exchange in C over loopback UDP (``cpu_floor.c``, built with ``cc``): the machine;
* ``python sockets``: the same in Python, plain sockets, no python-can;
* ``udp_multicast``: python-can's stock ``udp_multicast`` interface, as it comes (every member
  reads every frame, its own too, and filters in Python);
* ``udp_loopback, no lock``: the embedded bus (python-can records on the loopback multicast
  group, the kernel's id filter, ``can.Message`` both ways) without its send lock;
* ``udp_loopback``: the embedded bus as the bench uses it (one global frame order);
* ``work in one process``: the bench's own work per tick without any transport: its three nodes
  and their scheduler in one process, hot, in virtual time (``hil simulate --bench``).

Each process reports its CPU per tick from the OS (``getrusage``, from when all are ready to its
end), each Python process is started as the bench starts its nodes (a fresh interpreter).

    python benchmarks/cpu_floor.py [--ticks 5000] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROLES = ("plant", "ecu", "controller", "listener")
ANSWER = {"ecu": "ECU_STATUS", "controller": "GAP_CMD"}
READS = {"plant": ("ECU_STATUS", "GAP_CMD"), "ecu": ("PLANT_STATE", "GAP_CMD"),
         "controller": ("PLANT_STATE", "ECU_STATUS"), "listener": None}
NAMES = {"P": "PLANT_STATE", "E": "ECU_STATUS", "G": "GAP_CMD"}
END = 0xFFFFFFFF
TARGET_US = 400.0
LAYERS = ("C", "python sockets", "udp_multicast", "udp_loopback, no lock", "udp_loopback")
PYTHON_CAN = ("udp_multicast", "udp_loopback, no lock", "udp_loopback")
HERE = Path(__file__).resolve().parent


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class Sockets:
    """Plain loopback UDP: one datagram per frame and receiver, port = base + role's index."""

    def __init__(self, role: str, port: int) -> None:
        self.me = ROLES.index(role)
        self.base = port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port + self.me))

    def send(self, name: str, tick: int) -> None:
        frame = name[0].encode() + tick.to_bytes(4, "little")
        for i in range(len(ROLES)):
            if i != self.me:
                self.sock.sendto(frame, ("127.0.0.1", self.base + i))

    def close(self) -> None:
        self.sock.close()

    def recv(self) -> tuple[str, int]:
        b = self.sock.recv(16)
        return NAMES[chr(b[0])], int.from_bytes(b[1:5], "little")


class Bus:
    """A python-can bus: the stock ``udp_multicast``, or the embedded ``udp_loopback`` with or
    without its send lock."""

    def __init__(self, role: str, port: int, layer: str) -> None:
        import can

        from hil.contract.codec import Codec, load_database
        from hil.transport.multicast import DEFAULT_GROUP, LoopbackMulticastBus

        class Unlocked(LoopbackMulticastBus):
            def _lock(self) -> bool:      # every frame out at once: no global frame order
                return False

        codec = Codec(load_database())
        self.ids = {n: codec.message(n).frame_id for n in ("PLANT_STATE", "ECU_STATUS", "GAP_CMD")}
        self.names = {i: n for n, i in self.ids.items()}
        reads = READS[role]
        filters = None if reads is None else [{"can_id": self.ids[n], "can_mask": 0x7FF} for n in reads]
        if layer == "udp_multicast":
            self.bus = can.Bus(interface="udp_multicast", channel=DEFAULT_GROUP, port=port,
                               can_filters=filters)
        else:
            cls = LoopbackMulticastBus if layer == "udp_loopback" else Unlocked
            self.bus = cls(channel=DEFAULT_GROUP, port=port, can_filters=filters)
        self.message = can.Message

    def send(self, name: str, tick: int) -> None:
        self.bus.send(self.message(arbitration_id=self.ids[name], is_extended_id=False, is_fd=True,
                                   data=tick.to_bytes(4, "little") + bytes(12)))

    def close(self) -> None:
        self.bus.shutdown()

    def recv(self) -> tuple[str, int]:
        msg = self.bus.recv()
        return self.names[msg.arbitration_id], int.from_bytes(msg.data[:4], "little")


def role_main(role: str, layer: str, ticks: int, port: int) -> None:
    """One process of a Python layer: prints ``ready``, exchanges, prints its JSON result."""
    net = Sockets(role, port) if layer == "python sockets" else Bus(role, port, layer)
    print("ready", flush=True)
    if role == "plant":
        sys.stdin.readline()           # all are ready
    c0 = _cpu()
    result: dict = {}
    if role == "plant":
        hops, late = [], 0
        t0 = time.perf_counter()
        for k in range(ticks):
            deadline = t0 + (k + 1) * 1e-3
            if (wait := deadline - time.perf_counter()) > 0:
                time.sleep(wait)
            sent = time.perf_counter()
            late += sent - deadline > 0.5e-3
            net.send("PLANT_STATE", k)
            answers = set()
            while len(answers) < 2:
                name, tick = net.recv()
                if tick == k and name in READS["plant"]:
                    answers.add(name)
                    if name == "ECU_STATUS":
                        hops.append(time.perf_counter() - sent)
        result = {"p50_us": statistics.median(hops) * 1e6, "late_pct": 100.0 * late / ticks}
        net.send("PLANT_STATE", END)
    else:
        while True:
            name, tick = net.recv()
            if tick == END and name == "PLANT_STATE":
                break
            if name == "PLANT_STATE" and role in ANSWER:
                net.send(ANSWER[role], tick)
    result["cpu_us"] = (_cpu() - c0) / ticks * 1e6
    net.close()
    print(json.dumps(result), flush=True)


def _free_port(span: int) -> int:
    """A base port whose next ``span`` UDP ports are free right now."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + span >= 65536:
            continue
        with contextlib.ExitStack() as probes:
            try:
                for i in range(span):
                    probes.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)).bind(
                        ("127.0.0.1", base + i))
            except OSError:
                continue
        return base


def python_layer(layer: str, ticks: int) -> dict:
    port = _free_port(len(ROLES))
    procs = {}
    try:
        for role in ("ecu", "controller", "listener", "plant"):
            procs[role] = subprocess.Popen(
                [sys.executable, __file__, "--role", role, "--layer", layer, "--ticks", str(ticks),
                 "--port", str(port)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            if procs[role].stdout.readline().strip() != "ready":
                raise RuntimeError(f"{layer}: {role} did not start")
        procs["plant"].stdin.write("go\n")
        procs["plant"].stdin.flush()
        out = {role: json.loads(p.stdout.readline()) for role, p in procs.items()}
        for p in procs.values():
            p.wait(30)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    return {"cpu_us": {r: out[r]["cpu_us"] for r in ROLES}, "p50_us": out["plant"]["p50_us"],
            "late_pct": out["plant"]["late_pct"]}


def c_layer(ticks: int, work: Path) -> dict | str:
    """The C exchange, or why it was not measured."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return "no C compiler (cc) on this machine"
    exe = work / "cpu_floor"
    built = subprocess.run([cc, "-O2", "-o", str(exe), str(HERE / "cpu_floor.c")],
                           capture_output=True, text=True)
    if built.returncode != 0:
        return f"cc failed: {built.stderr.strip().splitlines()[-1:]}"
    words = subprocess.run([str(exe), str(ticks), str(_free_port(len(ROLES)))], capture_output=True,
                           text=True, check=True, timeout=ticks * 1e-3 * 5 + 30).stdout.split()
    values = dict(zip(words[::2], map(float, words[1::2]), strict=True))
    return {"cpu_us": {r: values[r] for r in ROLES}, "p50_us": values["p50"], "late_pct": values["late"]}


def in_process_work(seconds: float = 3.0) -> float:
    """CPU per tick [µs] of the bench's nodes and scheduler in one process, virtual time, hot."""
    from hil.config import load
    from hil.studies.mil import run_bench_sim

    cfg = load()
    run_bench_sim(cfg, "active2", 0.5)         # numba and caches warm
    c0 = _cpu()
    run_bench_sim(cfg, "active2", seconds)
    return (_cpu() - c0) / (seconds / cfg.bench.tick) * 1e6


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ticks", type=int, default=5000)
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.add_argument("--role", choices=ROLES, help=argparse.SUPPRESS)
    p.add_argument("--layer", help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.role:
        role_main(args.role, args.layer, args.ticks, args.port)
        return 0
    results: dict[str, dict | str] = {}
    with tempfile.TemporaryDirectory() as work:
        for layer in LAYERS:
            print(f"cpu_floor: {layer}, {args.ticks} ticks ...", file=sys.stderr, flush=True)
            results[layer] = (c_layer(args.ticks, Path(work)) if layer == "C"
                              else python_layer(layer, args.ticks))
    print("cpu_floor: the bench's work in one process ...", file=sys.stderr, flush=True)
    work_us = in_process_work()
    doc = {"ticks": args.ticks, "load": os.getloadavg()[0], "target_us": TARGET_US,
           "layers": results, "in_process_work_us": work_us}
    if args.json:
        print(json.dumps(doc))
        return 0
    c = results["C"]
    ref = c["cpu_us"] if isinstance(c, dict) else None
    print(f"CPU per 1 ms tick of the bench's exchange, four processes, µs (load {doc['load']:.2f}); "
          f"target for the whole bench {TARGET_US:.0f}")
    print(f"  {'layer':24s} {'total':>6s} {'vs C':>5s}  {'p50 hop':>7s} {'late %':>6s}  per process")
    for layer, r in results.items():
        if isinstance(r, str):
            print(f"  {layer:24s} not measured: {r}")
            continue
        total = sum(r["cpu_us"].values())
        ratio = f"{total / sum(ref.values()):5.2f}" if ref else "    -"
        each = ", ".join(f"{k} {v:.0f}" for k, v in r["cpu_us"].items())
        print(f"  {layer:24s} {total:6.0f} {ratio}  {r['p50_us']:7.0f} {r['late_pct']:6.2f}  {each}")
    print(f"  {'work in one process':24s} {work_us:6.0f}          the bench's nodes and scheduler, "
          "no transport, hot")
    print("  lower bounds for the whole bench, the exchange plus the work in one process:")
    for label, layers in (("no python-can (python sockets)", ("python sockets",)),
                          ("the fastest python-can bus", PYTHON_CAN)):
        best = min(layers, key=lambda n: sum(results[n]["cpu_us"].values()))
        total = sum(results[best]["cpu_us"].values()) + work_us
        print(f"    {label:32s} {total:6.0f}  ({best}; {TARGET_US:.0f} asked)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
