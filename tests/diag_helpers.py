"""An emulated ECU and a tester wired frame to frame in one process, on a hand-driven clock:
the requests go through the tester's ISO-TP into the ECU's RX handler, the ECU's DIAG_RESP frames
into the tester's (docs/diagnostics.md)."""

from __future__ import annotations

import udsoncan
from test_ecu import CFG, TICK, RecordingValve, gap_cmd, plant_state

from firmware_sim.defects import CLEAN, Defects
from firmware_sim.ecu import EcuNode, EcuParams
from hil.contract.codec import PDU
from hil.contract.diagnostics import load_description
from hil.diag.link import TesterLink, interpret
from hil.nodes.ecu import EcuParts, emulated_ecu

DESC = load_description()
S = udsoncan.services
Code = udsoncan.Response.Code


class GainsValve(RecordingValve):
    """The recording valve with PID gains to calibrate."""

    def __init__(self) -> None:
        super().__init__()
        self.pid = (1.0, 2.0, 3.0)

    def gains(self):
        return self.pid

    def set_gains(self, kp, ki, kd):
        self.pid = (kp, ki, kd)


class Wire:
    """ECU + tester; ``t`` is the clock [s], advanced by :meth:`wait` one ECU tick at a time."""

    def __init__(self, defects: Defects = CLEAN, simulated: bool = False) -> None:
        if simulated:
            self.ecu = emulated_ecu(EcuParts.of(CFG), "lockstep", defects)
        else:
            self.ecu = EcuNode(EcuParams(TICK, CFG.bench.safe_after_cycles, False), GainsValve(), defects)
        self.t = 0.0
        self.sent: list = []
        self.answers: list[tuple[float, bytes]] = []
        self.ecu.send = self._ecu_sent
        self.tester = TesterLink(lambda name, data: self.ecu.on_frame(name, {PDU: data}, self.t))
        self.ecu.on_tick(self.t)                     # leaves INIT

    def _ecu_sent(self, name, values):
        self.sent.append((self.t, name, dict(values)))
        if name == "DIAG_RESP":
            self.tester.frame(values[PDU])

    def _collect(self):
        self.answers += [(self.t, a) for a in self.tester.process()]

    def wait(self, seconds: float) -> None:
        for _ in range(round(seconds / TICK)):
            self.t += TICK
            self.ecu.on_tick(self.t)
            self._collect()

    def raw(self, payload: bytes, functional: bool = False, wait: float = 0.0) -> list[bytes]:
        """Send ``payload`` as a request; the answers that came by ``wait`` seconds later."""
        start = len(self.answers)
        name = DESC.request_functional if functional else DESC.request_physical
        self.tester.layers[name].send(payload)
        self.tester.layers[name].process()
        self._collect()
        self.wait(wait)
        return [a for _, a in self.answers[start:]]

    def ask(self, req: udsoncan.Request, functional: bool = False, wait: float = 0.0):
        """``req``'s answers parsed (:func:`hil.diag.link.interpret`)."""
        return [interpret(req, a) for a in self.raw(req.get_payload(), functional, wait)]

    def one(self, req: udsoncan.Request, **kw) -> udsoncan.Response:
        got = self.ask(req, **kw)
        assert len(got) == 1, got
        return got[0]

    def extended(self) -> None:
        assert self.one(udsoncan.Request(S.DiagnosticSessionControl, 3)).positive

    def unlock(self) -> None:
        seed = self.one(udsoncan.Request(S.SecurityAccess, 1))
        assert seed.positive, seed
        key = DESC.key(int.from_bytes(seed.data[1:], "big"))
        assert self.one(udsoncan.Request(S.SecurityAccess, 2, data=key.to_bytes(4, "big"))).positive

    def start_run(self) -> None:
        from test_ecu import START
        self.ecu.on_frame("BENCH_CONTROL", START, self.t)

    def run(self, ticks, command=gap_cmd, vx=0.05):
        """PLANT_STATE then GAP_CMD per tick (``command(k)`` None: none), the clock advancing."""
        for k in ticks:
            self.t += TICK
            self.ecu.on_frame("PLANT_STATE", plant_state(k, vx), self.t)
            cmd = command(k)
            if cmd is not None:
                self.ecu.on_frame("GAP_CMD", cmd, self.t)
            self.ecu.on_tick(self.t)
            self._collect()


def nrc(resp: udsoncan.Response) -> int | None:
    """The NRC of a negative answer, None for a positive one."""
    return None if resp.positive else resp.code
