"""The test bench on a real bus: the bench-side nodes in this process, the ECU elsewhere.

The runner, the plant and the stimulus run as in process — each under its
:class:`~hil.runtime.node.Runtime` on the in-process bus, driven by a
:class:`~hil.runtime.virtual.VirtualBench` — and one more port of that bus is bridged to the real
one (``--bus``, or the embedded bus): every local frame goes out, every frame from outside comes
in. The ECU is a separate process — `hil ecu` started here for ``--ecu emulated``, or whatever
answers on the bus for ``--ecu external``. The driver's idle hook paces the bench:

* ``lockstep``: before the clock moves past plant tick k, it waits for the ECU_STATUS answering
  tick k (bounded by ``bench.lockstep_timeout``, counted), so the bench time k * tick is
  independent of the machine's load and the verdicts equal the in-process ones;
* ``realtime``: the clock moves to a deadline when the wall clock gets there (frames that come
  before are handled at their arrival); the bench time is the wall clock since the start.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import can

from hil.bench.faults import FaultEvent, ProcessHandle
from hil.bench.observers import FrameLog
from hil.contract.codec import Codec, Receiver
from hil.contract.enums import NodeState
from hil.runtime.clock import VirtualClock
from hil.runtime.node import Node
from hil.runtime.process import terminate
from hil.transport.inprocess import InProcessBus

if TYPE_CHECKING:
    from hil.bench.faults import Fault
    from hil.testing.bench import Bench


@dataclass
class PaceStats:
    answer_timeouts: int = 0
    late_ticks: int = 0
    ticks: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def spawn_ecu(spec: str, clock: str, defect: str | None, log_path: str) -> subprocess.Popen:
    """`hil ecu` on ``spec`` in a session of its own, ending with this process (``--parent``)."""
    cmd = [sys.executable, "-m", "hil", "ecu", "--bus", spec, "--clock", clock,
           "--parent", str(os.getpid())] + (["--defect", defect] if defect else [])
    with open(log_path, "w") as fh:
        return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)


def wait_ecu_ready(uplink: can.BusABC, receiver: Receiver, timeout: float,
                   proc: subprocess.Popen | None) -> None:
    """Until the ECU's heartbeat says READY (or RUNNING: an external ECU left running);
    ``RuntimeError`` with the reason otherwise."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = uplink.recv(0.05)
        if msg is not None and receiver.update(msg, 0.0) == "HEARTBEAT_ECU":
            if receiver.values("HEARTBEAT_ECU")["STATE"] in (NodeState.READY, NodeState.RUNNING):
                return
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"hil ecu exited with code {proc.returncode} before its READY heartbeat")
    raise RuntimeError(f"no READY heartbeat from the ECU within {timeout:g} s "
                       "(is it powered and on this bus?)")


class Pacer:
    """The idle hook of a bench on a real bus (see the module doc): brings the bus's frames in
    through ``bridge`` and decides when the virtual clock may move."""

    def __init__(self, clock: VirtualClock, uplink: can.BusABC, bridge: can.BusABC, plant: Node,
                 codec: Codec, mode: str, answer_wait: float) -> None:
        self.clock, self.uplink, self.bridge, self.plant = clock, uplink, bridge, plant
        self.codec = codec
        self.answered: set[int] = set()     # the TICKs of the ECU_STATUS frames that came in
        self.mode, self.answer_wait = mode, answer_wait
        self.stats = PaceStats()
        self.t0 = time.perf_counter() - clock.now()     # real time: the wall clock's bench time 0
        self._given_up = -1                              # lockstep: the last tick waited for in vain
        self._until: float | None = None
        self._ticks = 0                                  # real time: the plant ticks judged
        self._reached = clock.now()

    def pull(self, timeout: float) -> bool:
        """The bus's frames onto the in-process bus: waits up to ``timeout`` for the first."""
        msg = self.uplink.recv(max(timeout, 0.0))
        came = msg is not None
        while msg is not None:
            decoded = self.codec.decode(msg)
            if decoded is not None and decoded[0] == "ECU_STATUS":
                self.answered.add(int(decoded[1]["TICK"]))
            self.bridge.send(msg)
            msg = self.uplink.recv(0.0)
        return came

    def forward(self, msg: can.Message, sent: float) -> None:
        """A local frame out on the bus (a tap on the bridge)."""
        self.uplink.send(can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                                     is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
                                     data=msg.data, timestamp=time.time()))

    def __call__(self, now: float, later: float) -> bool:
        return self._realtime(now, later) if self.mode == "realtime" else self._lockstep()

    def _realtime(self, now: float, later: float) -> bool:
        if self.plant.tick != self._ticks:       # the plant ticked at ``now``: was it late?
            self._ticks = self.plant.tick
            if self._reached - now > 0.5 * self.plant.period:
                self.stats.late_ticks += 1
        while (left := later - (time.perf_counter() - self.t0)) > 0:
            if self.pull(min(left, 2e-4)):
                self.clock.advance_to(min(time.perf_counter() - self.t0, later))
                return True
        self._reached = time.perf_counter() - self.t0    # the wall clock got to ``later`` then
        return self.pull(0.0)

    def _lockstep(self) -> bool:
        k = self.plant.tick - 1      # the tick just sent (its runtime may have ended with it)
        while k > self._given_up and k not in self.answered:
            if self._until is None:
                self._until = time.monotonic() + self.answer_wait
            if time.monotonic() > self._until:
                self.stats.answer_timeouts += 1
                self._given_up = k
                break
            if self.pull(2e-4):
                return True
        self._until = None
        return self.pull(0.0)


def run_on_bus(bench: Bench, nodes: dict[str, Node], node_faults: list[Fault], log: FrameLog,
               events: list[FaultEvent], stack: contextlib.ExitStack) -> PaceStats:
    """One run of ``bench`` against the ECU on its bus (see the module doc); fills ``log`` and
    ``events``, returns how well the bench kept its pace."""
    lk = bench._link()
    lk.drain()
    if not lk.ready:
        try:
            wait_ecu_ready(lk.uplink, Receiver(bench.codec, ["HEARTBEAT_ECU"]), 60.0, lk.proc)
        except RuntimeError as exc:
            from hil.testing.bench import BenchError

            raise BenchError(str(exc)) from None
        lk.ready = True
    driver, _, channel = bench._bench_side(
        nodes, node_faults, events, stack, ProcessHandle(lk.proc) if lk.proc is not None else None)
    bridge = InProcessBus(channel)
    stack.callback(bridge.shutdown)
    plant = nodes["plant"]
    wait = bench.cfg["bench"]["lockstep_timeout" if bench.clock != "realtime" else "realtime_wait"]
    pacer = Pacer(driver.clock, lk.uplink, bridge, plant, bench.codec, bench.clock, wait)
    driver.tap(bridge, pacer.forward)
    driver.idle = pacer
    bench._start(driver, channel, log, stack)
    pacer.t0 = time.perf_counter() - driver.clock.now()
    limit = 1.0 + plant.n_ticks * (plant.period + wait)
    driver.run(until=plant.finished, max_time=limit)
    pacer.stats.ticks = plant.tick
    return pacer.stats


class Link:
    """The bus to the ECU, kept for every run of a session: a fresh embedded bus (without ``spec``),
    the uplink and, for the emulated ECU, its `hil ecu` process — started once, since an ECU
    process takes seconds to start; the ECU keeps running between runs (each run's START finds
    it RUNNING) and gets BENCH_CONTROL stop only from :meth:`close`."""

    def __init__(self, spec: str | None, cfg_bus: dict, ecu: str, clock: str, defect: str | None,
                 scenario: int) -> None:
        from hil.transport.connect import embedded_bus, open_bus

        self.embedded = embedded_bus() if spec is None else None
        self.spec = spec or self.embedded.spec
        try:
            self.uplink = open_bus(self.spec, cfg_bus)
        except BaseException:
            if self.embedded is not None:
                self.embedded.stop()
            raise
        self.proc = None
        if ecu == "emulated":
            self.log = tempfile.NamedTemporaryFile(prefix="hil-ecu-", suffix=".log", delete=False).name
            self.proc = spawn_ecu(self.spec, "realtime" if clock == "realtime" else "lockstep",
                                  defect, self.log)
        self.ready = False
        self.scenario = scenario     # BENCH_CONTROL.SCENARIO of the session's stop

    def drain(self) -> None:
        """Drop what the bus carried between runs."""
        while self.uplink.recv(0.0) is not None:
            pass

    def close(self) -> None:
        """BENCH_CONTROL stop for the ECU, then end what this link started."""
        from hil.contract.codec import Codec, load_database
        from hil.contract.enums import Clock, Command

        self.uplink.send(Codec(load_database()).encode(
            "BENCH_CONTROL", {"COMMAND": Command.STOP, "SCENARIO": self.scenario,
                              "CLOCK": Clock.LOCKSTEP}))
        if self.proc is not None:
            try:
                self.proc.wait(3.0)
            except subprocess.TimeoutExpired:
                terminate(self.proc, 2.0)
        self.uplink.shutdown()
        if self.embedded is not None:
            self.embedded.stop()


_LINKS: dict[tuple, Link] = {}


def link(key: tuple, make: Callable[[], Link]) -> Link:
    """The session's link for ``key`` (bus, ecu, clock, defect), made on first use."""
    if key not in _LINKS:
        _LINKS[key] = make()
        atexit.register(close_all)
    return _LINKS[key]


def close_all() -> None:
    """Stop every ECU of this session and close its bus (pytest's session end, exit)."""
    while _LINKS:
        _, lk = _LINKS.popitem()
        lk.close()
