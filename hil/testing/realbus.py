"""The test bench on a real bus: the bench-side nodes in this process, the ECU elsewhere.

The plant, the stimulus and the runner's port stay on the in-process
:class:`~hil.testing.virtual.VirtualNetwork`, joined to the bus (``--bus``, or the embedded bus)
by its uplink; the ECU is a separate process — `hil ecu` started here for ``--ecu emulated``, or
whatever answers on the bus for ``--ecu external``. Two ways to pace the plant:

* ``lockstep``: tick k + 1 runs once the ECU_STATUS answering tick k has arrived (bounded by
  ``bench.lockstep_timeout``, counted), so the bench time k * tick is independent of
  the machine's load and the verdicts equal the in-process ones;
* ``realtime``: tick k at t0 + k * tick of the wall clock; the bench time is the wall clock.
"""

from __future__ import annotations

import atexit
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass

from hil.contract.enums import NodeState
from hil.nodes.plant import PlantNode
from hil.runtime.process import terminate
from hil.testing.virtual import Station, VirtualNetwork, settle, tick_all


@dataclass
class PaceStats:
    answer_timeouts: int = 0
    late_ticks: int = 0
    ticks: int = 0


def spawn_ecu(spec: str, clock: str, defect: str | None, log_path: str) -> subprocess.Popen:
    """`hil ecu` on ``spec`` in a session of its own, ending with this process (``--parent``)."""
    cmd = [sys.executable, "-m", "hil", "ecu", "--bus", spec, "--clock", clock,
           "--parent", str(os.getpid())] + (["--defect", defect] if defect else [])
    with open(log_path, "w") as fh:
        return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)


def wait_ecu_ready(network: VirtualNetwork, stations: list[Station], heartbeat: Callable[[], dict | None],
                   timeout: float, proc: subprocess.Popen | None) -> None:
    """Until the ECU's heartbeat says READY (or RUNNING: an external ECU left running), pumping
    the bus; ``RuntimeError`` with the reason otherwise."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        network.pull(0.05)
        settle(network, stations)
        hb = heartbeat()
        if hb is not None and hb["STATE"] in (NodeState.READY, NodeState.RUNNING):
            return
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"hil ecu exited with code {proc.returncode} before its READY heartbeat")
    raise RuntimeError(f"no READY heartbeat from the ECU within {timeout:g} s "
                       "(is it powered and on this bus?)")


def drive_bus(network: VirtualNetwork, stations: list[Station], plant: PlantNode, n_ticks: int,
              before_tick: Callable[[int], None], clock: str, answer_wait: float) -> PaceStats:
    """The plant's ticks against an ECU on the uplink (see the module doc)."""
    stats = PaceStats()
    period = plant.period
    for k in range(n_ticks):
        if clock == "realtime":       # the network's clock is the wall clock since the start
            due = k * period
            while (left := due - network.clock()) > 0:
                network.pull(min(left, 2e-4))
                settle(network, stations)
            if network.clock() - due > 0.5 * period:
                stats.late_ticks += 1
        else:
            network.now = k * period
        before_tick(k)
        tick_all(network, stations)
        settle(network, stations)
        if clock == "lockstep":
            waited = time.monotonic()
            # the ECU's answer to tick k (the stimulus is ours, and may be a fault's victim)
            while math.isnan(plant.status_times[plant.tick - 1]):
                if time.monotonic() - waited > answer_wait:
                    stats.answer_timeouts += 1
                    break
                network.pull(2e-4)
                settle(network, stations)
        stats.ticks += 1
        if plant.finished():
            break
    return stats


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
