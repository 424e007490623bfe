"""What the machine gives a real-time loop right now: a bare 1 kHz sleep loop, nothing else.

A process that only sleeps to absolute deadlines is late when the machine is (other processes,
the kernel, the hypervisor): no ECU process can do better than this loop did under the same
scheduling. :func:`probe` runs it in a fresh process with the emulated ECU's policy (`hil ecu
--rt`: SCHED_FIFO at the ECU's priority on the ECU's CPU, :func:`hil.runtime.realtime.rt_cpus`;
otherwise SCHED_OTHER), and :class:`LoopLatency` turns its late wake-ups into the number of
timing violations an ECU may show in as many cycles (:meth:`LoopLatency.allowance`);
``hil bench latency`` prints its late fraction as "bare %".

``python -m hil.testing.machine TICKS PERIOD [--rt] [--cpu N]`` is that process: it prints the
result as one JSON document.

:class:`MachineWatch` is the same loop kept running beside the runs of a session
(``python -m hil.testing.machine 0 PERIOD --watch ...``), one SCHED_FIFO priority above the ECU on
the ECU's CPU, so that the ECU's own work never delays it: it records every wake-up later than
:data:`STALL_MIN` as a stall of the machine (from its deadline to when it woke, epoch seconds)
and, asked for a report between two runs, gives the stalls and late wake-ups since the last one
(:class:`RunMachine`). :func:`machine_share` takes from each ECU answer's latency the time the
machine was stalled while the answer was due: what is left is the ECU's. The acceptance suite
judges its real-time timing requirements with that, and allows what the watch's late wake-ups
during the same run give.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import time
from collections.abc import Collection, Mapping
from dataclasses import asdict, dataclass, replace

from hil.runtime import realtime
from hil.runtime.timing import TimingStats

#: The probe's late fraction, scaled by this, is what the ECU may get: a 2000-tick probe sees a
#: handful of late wake-ups (a Poisson count of 8 has a relative spread of 35 %), and the ECU
#: does more per tick than sleeping (socket wake-up, decode, valve loop, send). Measured with
#: `hil test --clock realtime --rt` at load 5.5: the ECU's late answers in 350 cycles were up to
#: 4x what the probe's late fraction gave for as many (2 against 0.5).
MARGIN = 4.0
#: Late wake-ups allowed on top: a probe that saw none does not show the machine has none.
SPARE = 1
#: The watch beside the runs wakes twice per tick: a stall long enough to make an answer late
#: (0.8 ms or more beside its ~0.2 ms of work) then always holds one of its deadlines.
WATCH_PER_TICK = 2
#: A wake-up of the watch later than this [s] is recorded as a stall. Near its own noise (the
#: 99th percentile of its lateness, SCHED_FIFO on the 2-core VM at load 1.5: 0.17 ms), so short
#: stalls are kept; one of them inside a normal answer takes out far less than the tick that
#: makes an answer late.
STALL_MIN = 150e-6


@dataclass(frozen=True)
class LoopLatency:
    """Wake-ups of a bare sleep loop: how many, how many late, how late."""

    ticks: int
    late: int
    period: float         #: [s]
    p99_s: float          #: lateness past the deadline, 99th percentile [s]
    worst_s: float        #: the worst lateness [s]
    policy: str           #: SCHED_FIFO or SCHED_OTHER, as granted
    cpus: tuple[int, ...]
    #: CPU the loop's process spent per wake-up (from the OS), when measured (:func:`bare_loop`):
    #: what a process costs here only to wake at 1 kHz, before any work
    cpu_us_per_tick: float | None = None

    @property
    def late_fraction(self) -> float:
        return self.late / self.ticks if self.ticks else 0.0

    def allowance(self, cycles: int, per_late: int = 1) -> int:
        """Violations a loop like this one may show in ``cycles`` cycles: the late wake-ups it
        would have had in as many (:data:`MARGIN` times its late fraction, rounded down, plus
        :data:`SPARE`), each costing ``per_late`` violations."""
        return per_late * (int(MARGIN * self.late_fraction * cycles) + SPARE)

    def as_dict(self) -> dict:
        return {**asdict(self), "cpus": list(self.cpus), "late_fraction": self.late_fraction}


def _granted() -> tuple[str, tuple[int, ...]]:
    policy = "SCHED_FIFO" if (hasattr(os, "sched_getscheduler")
                              and os.sched_getscheduler(0) == os.SCHED_FIFO) else "SCHED_OTHER"
    cpus = tuple(sorted(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else ()
    return policy, cpus


def bare_loop(ticks: int, period: float) -> LoopLatency:
    """``ticks`` wake-ups of a loop in this process that only sleeps to its absolute deadlines
    (it blocks, as an ECU waiting for its next frame does; :func:`hil.runtime.timing.bare_tick_loop`
    busy-waits), late by the runtime's rule (:data:`~hil.runtime.timing.LATE_FRACTION`: the ECU's
    answer, some 0.3-0.5 ms of bus and work after its wake-up, then misses the tick)."""
    stats = TimingStats(period, ticks)
    cpu = time.process_time()
    deadline = time.perf_counter() + period
    for _ in range(ticks):
        time.sleep(max(deadline - time.perf_counter(), 0.0))
        stats.record_tick(time.perf_counter() - deadline, 0.0)
        deadline += period
    return replace(_latency(stats, period),
                   cpu_us_per_tick=(time.process_time() - cpu) / ticks * 1e6)


def _latency(stats: TimingStats, period: float) -> LoopLatency:
    s = stats.summary()
    return LoopLatency(s.ticks, s.late_ticks, period, (s.lateness_us["p99"] or 0.0) * 1e-6,
                       (s.lateness_us["max"] or 0.0) * 1e-6, *_granted())


def watch_loop(period: float) -> None:
    """The watch's loop in this process: a sleep to each absolute deadline, in a ``select()`` on
    stdin (as the ECU sleeps in one on its socket); each line on stdin prints the report of the
    wake-ups since the previous one (JSON: a :class:`LoopLatency` and ``stalls``), end of file
    ends it."""
    stats, stalls = TimingStats(period, 1 << 16), []
    epoch = time.time() - time.perf_counter()
    deadline = time.perf_counter() + period
    while True:
        ready, _, _ = select.select([sys.stdin], [], [], max(deadline - time.perf_counter(), 0.0))
        if ready:
            if not sys.stdin.readline():
                return
            print(json.dumps({**_latency(stats, period).as_dict(), "stalls": stalls}), flush=True)
            stats, stalls = TimingStats(period, 1 << 16), []
            deadline = time.perf_counter() + period
            continue
        now = time.perf_counter()
        if now < deadline:
            continue
        late = now - deadline
        stats.record_tick(late, 0.0)
        if late > STALL_MIN:
            stalls.append((epoch + deadline, epoch + now))
        deadline += period * (1 + int(late / period))   # a stall's missed deadlines are one wake-up


@dataclass(frozen=True)
class RunMachine:
    """The machine during one run, as the watch beside it saw it: its wake-ups and the stalls
    (from, to) [s] on the run's bench time."""

    loop: LoopLatency
    stalls: tuple[tuple[float, float], ...]
    #: Other real-time processes that could run on the ECU's CPU at its priority or above
    #: (:func:`rivals`), seen after the run.
    rivals: tuple[str, ...] = ()

    def stalled(self, start: float, end: float) -> float:
        """Seconds of ``[start, end]`` the machine was stalled."""
        return sum(max(0.0, min(end, b) - max(start, a)) for a, b in self.stalls)

    def describe(self) -> str:
        """One line: the watch during the run, as the verdict notes quote it."""
        worst = max((b - a for a, b in self.stalls), default=0.0)
        return (f"the machine during the run: its {1e-3 / self.loop.period:g} kHz watch "
                f"({self.loop.policy}) late in {100 * self.loop.late_fraction:.2g} % of "
                f"{self.loop.ticks} wake-ups, {len(self.stalls)} stalls, worst {worst * 1e3:.2g} ms")

    def as_dict(self) -> dict:
        return {"loop": self.loop.as_dict(), "stalls_s": [list(s) for s in self.stalls],
                "rivals": list(self.rivals)}


#: ``/proc/PID/stat`` after the command's closing parenthesis: the indexes of flags,
#: rt_priority and policy (fields 9, 40 and 41 of proc(5)).
_FLAGS, _RT_PRIORITY, _POLICY = 6, 37, 38
_PF_KTHREAD = 0x00200000
_REALTIME = {getattr(os, "SCHED_FIFO", 1), getattr(os, "SCHED_RR", 2)}


def rivals(cpu: int, priority: int, ours: Collection[int]) -> tuple[str, ...]:
    """The user processes other than ``ours`` scheduled SCHED_FIFO or SCHED_RR at ``priority``
    or above that may run on ``cpu``, each as ``"PID NAME prio P"``.

    While one of them runs, the ECU's CPU is not its own, and the watch cannot show it: it runs one
    priority above the ECU, and a SCHED_FIFO process is not preempted by one of its own
    priority (seen: a second real-time `hil test` session's ECU on the same CPU stopped this
    one's answering for 53 ms while the watch saw nothing). Kernel threads are left out."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) in ours:
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                head, _, rest = f.read().rpartition(")")
            fields = rest.split()
            if (int(fields[_POLICY]) not in _REALTIME or int(fields[_RT_PRIORITY]) < priority
                    or int(fields[_FLAGS]) & _PF_KTHREAD
                    or cpu not in os.sched_getaffinity(int(entry))):
                continue
        except (OSError, ValueError, IndexError):
            continue                  # gone meanwhile, or not ours to read
        found.append(f"{entry} {head.partition('(')[2]} prio {fields[_RT_PRIORITY]}")
    return tuple(found)


def machine_share(asked: Mapping[int, float], answers: Mapping[int, float],
                  machine: RunMachine) -> dict[int, float]:
    """Each answer's latency [s] (``answers``: tick -> latency after its question at
    ``asked[tick]``) less the time the machine was stalled between the question and the answer:
    the ECU's own share of it."""
    return {k: max(0.0, v - machine.stalled(asked[k], asked[k] + v)) for k, v in answers.items()}


class MachineWatch:
    """The watch process (:func:`watch_loop`) of a session, beside the emulated ECU: scheduled
    as ``hil ecu --rt --cpu`` is, one priority above it (``rt``), or as a plain process."""

    def __init__(self, period: float, rt: bool = False, ecu_pid: int | None = None) -> None:
        cpus = realtime.rt_cpus() if rt else None
        self.ecu_priority = realtime.priority("ecu")
        self.ecu_cpu = cpus[0] if cpus else None
        self.ecu_pid = ecu_pid
        cmd = [sys.executable, "-m", "hil.testing.machine", "0", repr(period), "--watch",
               "--priority", str(self.ecu_priority + 1)]
        cmd += (["--rt"] if rt else []) + (["--cpu", str(cpus[0])] if cpus else [])
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     start_new_session=True)

    def report(self, epoch: float = 0.0) -> RunMachine:
        """The wake-ups and stalls since the last report, the stalls on a time base whose 0 is
        ``epoch`` (epoch seconds); ``RuntimeError`` if the watch is gone."""
        try:
            self.proc.stdin.write("\n")
            self.proc.stdin.flush()
            doc = json.loads(self.proc.stdout.readline())
        except (OSError, ValueError) as exc:
            raise RuntimeError(f"the machine watch failed: {exc}") from None
        loop = LoopLatency(**{**{k: doc[k] for k in LoopLatency.__dataclass_fields__},
                              "cpus": tuple(doc["cpus"])})
        others = () if self.ecu_cpu is None else rivals(
            self.ecu_cpu, self.ecu_priority, {os.getpid(), self.proc.pid, self.ecu_pid or 0})
        return RunMachine(loop, tuple((a - epoch, b - epoch) for a, b in doc["stalls"]), others)

    def close(self) -> None:
        from hil.runtime.process import terminate

        try:
            self.proc.stdin.close()
            self.proc.wait(2.0)
        except (OSError, subprocess.TimeoutExpired):
            terminate(self.proc, 2.0)


def probe(seconds: float, period: float, rt: bool = False) -> LoopLatency:
    """:func:`bare_loop` for ``seconds`` in a process of its own, scheduled as the emulated ECU
    is (``rt``: as `hil ecu --rt --cpu` on the ECU's CPU of :func:`~hil.runtime.realtime.rt_cpus`;
    a refused SCHED_FIFO warns on stderr and the result says SCHED_OTHER).
    ``RuntimeError`` if that process fails."""
    ticks = max(int(round(seconds / period)), 1)
    cpus = realtime.rt_cpus() if rt else None
    cmd = [sys.executable, "-m", "hil.testing.machine", str(ticks), repr(period)]
    cmd += (["--rt"] if rt else []) + (["--cpu", str(cpus[0])] if cpus else [])
    try:
        done = subprocess.run(cmd, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
                              timeout=5 * seconds + 30, check=True)
        doc = json.loads(done.stdout)
    except (OSError, subprocess.SubprocessError, ValueError) as exc:
        raise RuntimeError(f"the bare-loop probe failed: {exc}") from None
    return LoopLatency(**{**{k: doc[k] for k in LoopLatency.__dataclass_fields__},
                          "cpus": tuple(doc["cpus"])})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.testing.machine")
    p.add_argument("ticks", type=int)
    p.add_argument("period", type=float)
    p.add_argument("--rt", action="store_true")
    p.add_argument("--cpu")
    p.add_argument("--watch", action="store_true", help="run until stdin ends, report per line")
    p.add_argument("--priority", type=int, help="SCHED_FIFO priority with --rt (default: the ECU's)")
    a = p.parse_args(argv)
    # the emulated ECU's policy, as `hil ecu --rt --cpu N` applies it
    base = realtime.BASE_PRIORITY if a.priority is None else a.priority - realtime.PRIORITY_OFFSET["ecu"]
    realtime.apply("ecu", a.rt, realtime.parse_cpus(a.cpu) if a.cpu else None, base,
                   warn=lambda text: print(f"hil machine watch: warning: {text}", file=sys.stderr))
    if a.watch:
        watch_loop(a.period)
    else:
        print(json.dumps(bare_loop(a.ticks, a.period).as_dict()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
