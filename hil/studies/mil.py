"""The bench in one process (model-in-the-loop): the bench's nodes and scheduler, virtual time.

The plant, the controller and the emulated ECU run exactly as in ``hil run`` — each its own
:class:`~hil.runtime.node.Runtime` and codec, every frame through the DBC (quantization, E2E) and
each node's receiver — on an in-process python-can bus (:mod:`hil.transport.inprocess`), driven
on a virtual clock (:class:`~hil.runtime.virtual.VirtualBench`). The runner node
(:class:`hil.nodes.runner.RunnerNode`, following the heartbeats) sends BENCH_CONTROL as the
bench runner does (START once every heartbeat says READY, then cyclically; STOP when the plant
has stopped) and records what the bus carries. Hence a lockstep bench run
must equal this, to float round-off, and a real-time run should come close.

``bench.quantize: false`` gives the bench as if the bus carried exact floats, to measure what the
DBC's resolution costs: frames are still encoded and checked (E2E), but each carries the exact
values it was made from (:class:`ExactFrame`) and the receivers take those.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import can

from hil.bench.recorder import Recorder
from hil.config import Config
from hil.contract.codec import Codec, load_database
from hil.contract.enums import scenario_of
from hil.nodes.controller import ControllerNode, ControllerParts
from hil.nodes.ecu import EcuParts, emulated_ecu
from hil.nodes.plant import PlantNode, PlantParts
from hil.nodes.runner import RunnerNode
from hil.runtime.clock import VirtualClock
from hil.runtime.node import Runtime
from hil.runtime.virtual import VirtualBench
from hil.studies.simulate import CaseResult
from hil.transport.inprocess import InProcessBus


class ExactFrame(can.Message):
    """A frame that also carries the exact values it was encoded from (a copy keeps them)."""

    __slots__ = ("exact",)

    def __copy__(self) -> ExactFrame:
        out = ExactFrame(timestamp=self.timestamp, arbitration_id=self.arbitration_id,
                         is_extended_id=self.is_extended_id, is_fd=self.is_fd,
                         bitrate_switch=self.bitrate_switch, channel=self.channel, data=self.data)
        out.exact = self.exact
        return out


class ExactCodec(Codec):
    """The DBC codec, except that a frame's values are the exact ones it was encoded from."""

    def encode(self, name: str, values: dict[str, float]) -> can.Message:
        msg = super().encode(name, values)
        out = ExactFrame(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                         is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, data=msg.data)
        out.exact = dict(values)
        return out

    def decode(self, msg: can.Message) -> tuple[str, dict[str, Any]] | None:
        decoded = super().decode(msg)
        if decoded is None or not isinstance(msg, ExactFrame):
            return decoded
        return decoded[0], {**decoded[1], **msg.exact}

    def receive(self, name: str, msg: can.Message, counts: Counter[str]) -> dict[str, Any] | None:
        if not isinstance(msg, ExactFrame):
            return super().receive(name, msg, counts)
        decoded = self.decode(msg)
        return None if decoded is None else self.clamp(name, decoded[1], counts, tolerance_steps=1.0)


class SingleProcessBench:
    """The bench of ``cfg`` for one case on one virtual clock, built and ready to :meth:`run`.

    ``runtimes`` by DBC node name (PLANT, CONTROLLER, ECU, RUNNER); ``bench`` is the driver (a
    test injects stalls through :attr:`VirtualBench.before_instant`)."""

    def __init__(self, cfg: Config, case: str, duration: float | None = None) -> None:
        codec_type = Codec if cfg.bench.quantize else ExactCodec
        db = load_database()
        self.clock = VirtualClock()
        self.plant = PlantNode(PlantParts.of(cfg), duration)
        self.recorder = Recorder(self.plant.n_ticks, self.plant.period)
        runner = RunnerNode(codec_type(db), scenario_of(case), follow_heartbeats=True,
                            recorder=self.recorder)
        nodes = [self.plant, ControllerNode(ControllerParts.of(cfg)),
                 emulated_ecu(EcuParts.of(cfg), clock="lockstep"), runner]
        channel = f"mil-{id(self)}"
        self.answer_wait = cfg.bench.lockstep_timeout
        self.runtimes = {node.name: Runtime(node, InProcessBus(channel), codec_type(db), self.clock,
                                            answer_wait=self.answer_wait,
                                            tick_gated=node is self.plant)
                         for node in nodes}
        self.bench = VirtualBench(self.clock, list(self.runtimes.values()))

    def run(self) -> Recorder:
        """Until the plant, the controller and the ECU have stopped; what the runner recorded."""
        nodes = [rt for name, rt in self.runtimes.items() if name != RunnerNode.name]
        limit = 10.0 + self.plant.n_ticks * (self.plant.period + self.answer_wait)
        try:
            self.bench.run(until=lambda: all(rt.done() for rt in nodes), max_time=limit)
        finally:
            for rt in self.runtimes.values():
                rt.bus.shutdown()
        return self.recorder


def run_bench_sim(cfg: Config, case: str, duration: float | None = None) -> Recorder:
    """The bench of ``cfg`` for one case, in one process; returns what a bus recorder would see."""
    return SingleProcessBench(cfg, case, duration).run()


def run_bench_case(cfg: Config, case: str) -> CaseResult:
    """One case of the single-process bench, shaped like the paper-step simulation's result."""
    recorder = run_bench_sim(cfg, case)
    return CaseResult(case, recorder.signals(), recorder.metrics())
