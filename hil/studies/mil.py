"""The bench in one process (model-in-the-loop): the three nodes, one in-process bus.

Every frame goes through the codec (DBC quantization, E2E) and each node's receiver exactly as on
a real bus, in the order it was sent; the plant ticks in lockstep. Hence a lockstep bench run
must equal this, to float round-off, and a real-time run should come close.
"""

from __future__ import annotations

from collections import deque

import can

from hil.bench.recorder import Recorder
from hil.config import Config
from hil.contract.codec import Codec, Receiver, load_database
from hil.contract.enums import Clock, Command, scenario_of
from hil.nodes.controller import ControllerNode
from hil.nodes.ecu import emulated_ecu
from hil.nodes.plant import PlantNode
from hil.runtime.node import Node
from hil.studies.simulate import CaseResult


class LoopbackBus:
    """Delivers every frame to every other attached node, first sent first delivered.

    With ``quantize`` False the values skip the DBC (no scaling, no E2E): the bench as if the
    bus carried exact floats, to measure what the DBC's resolution costs.
    """

    def __init__(self, codec: Codec, on_frame=None, quantize: bool = True) -> None:
        self.codec = codec
        self.quantize = quantize
        self.nodes: list[tuple[Node, Receiver]] = []
        self.queue: deque[tuple[Node | None, can.Message]] = deque()
        self.monitor = Receiver(codec, ["PLANT_STATE", "GAP_CMD", "ECU_STATUS"])
        self.on_frame = on_frame
        self.now = 0.0

    def attach(self, node: Node) -> None:
        self.nodes.append((node, Receiver(self.codec, list(node.rx), policy=node.rx_policy)))
        node.send = lambda name, values, sender=node: self.post(sender, name, values)

    def post(self, sender: Node | None, name: str, values: dict) -> None:
        self.queue.append((sender, self.codec.encode(name, values) if self.quantize
                           else (name, dict(values))))

    def pump(self) -> None:
        while self.queue:
            sender, msg = self.queue.popleft()
            if not self.quantize:
                self._deliver_exact(sender, *msg)
                continue
            name = self.monitor.update(msg, self.now)
            if name is not None and self.on_frame is not None:
                self.on_frame(name, self.monitor.values(name))
            for node, rx in self.nodes:
                if node is sender:
                    continue
                accepted = rx.update(msg, self.now)
                if accepted is not None:
                    node.on_frame(accepted, rx.values(accepted), self.now)


    def _deliver_exact(self, sender: Node | None, name: str, values: dict) -> None:
        if self.on_frame is not None:
            self.on_frame(name, values)
        for node, _ in self.nodes:
            if node is not sender and name in node.rx:
                node.on_frame(name, values, self.now)


def run_bench_sim(cfg: Config, case: str, duration: float | None = None) -> Recorder:
    """The bench of ``cfg`` for one case, in one process; returns what a bus recorder would see."""
    plant = PlantNode(cfg, duration)
    nodes = [plant, ControllerNode(cfg), emulated_ecu(cfg, clock="lockstep")]
    recorder = Recorder(plant.n_ticks, plant.period)
    bus = LoopbackBus(Codec(load_database()), recorder.add, cfg["bench"]["quantize"])
    for node in nodes:
        bus.attach(node)
    for node in nodes:
        node.on_tick(0.0)          # power-up tick (the ECU leaves INIT)
    scenario = scenario_of(case)
    bus.post(None, "BENCH_CONTROL", {"COMMAND": Command.START, "SCENARIO": scenario,
                                      "CLOCK": Clock.LOCKSTEP})
    bus.pump()
    while not plant.finished():
        bus.now = plant.tick * plant.period
        plant.on_tick(bus.now)
        bus.pump()
    return recorder


def run_bench_case(cfg: Config, case: str) -> CaseResult:
    """One case of the single-process bench, shaped like the paper-step simulation's result."""
    recorder = run_bench_sim(cfg, case)
    return CaseResult(case, recorder.signals(), recorder.metrics())
