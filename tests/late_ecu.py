"""A seeded defect outside the firmware, for the lockstep tests: the emulated ECU whose ECU_STATUS
answering PLANT_STATE k leaves only when PLANT_STATE k + LATE has come — an ECU that answers LATE
ticks late, which in lockstep (the plant waits for each answer before its next tick) never
answers in time.

    python tests/late_ecu.py SPEC LATE PARENT_PID

It runs on bus SPEC as `hil ecu --clock lockstep` would, until BENCH_CONTROL stop or until the
process PARENT_PID is gone.
"""

from __future__ import annotations

import sys
from collections import deque
from typing import Any

from hil.config import load
from hil.contract.codec import Codec, load_database
from hil.nodes.ecu import EcuParts, emulated_ecu
from hil.runtime.node import Runtime
from hil.transport.connect import open_bus


def late(runtime: Runtime, ticks: int) -> None:
    """Hold each ECU_STATUS of ``runtime``'s node until ``ticks`` more have been produced."""
    node, send = runtime.node, runtime.node.send
    held: deque[dict[str, Any]] = deque()

    def out(name: str, values: dict[str, Any]) -> None:
        if name != "ECU_STATUS":
            send(name, values)
            return
        held.append(values)
        if len(held) > ticks:
            send(name, held.popleft())

    node.send = out


def main(spec: str, ticks: int, parent: int) -> None:
    cfg = load()
    codec = Codec(load_database())
    node = emulated_ecu(EcuParts.of(cfg), "lockstep")
    bus = open_bus(spec, cfg.bus, receive_ids=[codec.message(n).frame_id for n in node.rx])
    try:
        runtime = Runtime(node, bus, codec, clock="lockstep")
        late(runtime, ticks)
        print(f"late ECU: ready on {spec}, answers {ticks} ticks late", file=sys.stderr, flush=True)
        runtime.run(max_seconds=300.0, parent=parent)
    finally:
        bus.shutdown()


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
