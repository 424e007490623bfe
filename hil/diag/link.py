"""The tester's side of ISO-TP on a node's frames: requests built with udsoncan's
:class:`~udsoncan.Request`, answers parsed with :class:`~udsoncan.Response` (and each service's
``interpret_response``), ISO-TP by can-isotp's :class:`isotp.TransportLayerLogic` driven from
the owner's handlers, so that it runs on any clock (the bench's tester node in virtual time, the
tests). ``hil diag`` on a real bus uses udsoncan's own client instead (:mod:`hil.diag.client`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import isotp
import udsoncan

from hil.contract.codec import load_database
from hil.contract.diagnostics import Description, load_description

Send = Callable[[str, bytes], None]


class TesterLink:
    """Physical and functional request channels and the response channel of one ECU.

    ``send(message, data)`` puts a frame on the bus; :meth:`frame` takes each DIAG_RESP frame
    received; :meth:`process` runs the transport layers and returns the complete answers."""

    def __init__(self, send: Send, desc: Description | None = None) -> None:
        self.desc = desc or load_description()
        db = load_database()
        ids = {n: db.get_message_by_name(n).frame_id
               for n in (self.desc.request_physical, self.desc.request_functional, self.desc.response)}
        params = {"tx_data_length": self.desc.frame_length, "tx_padding": self.desc.padding,
                  "can_fd": True, "bitrate_switch": True, "stmin": 0, "blocksize": 0}
        self._rx: deque[isotp.CanMessage] = deque()
        self._send = send
        self.errors = 0
        self.layers = {}
        for name in (self.desc.request_physical, self.desc.request_functional):
            address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=ids[name],
                                    rxid=ids[self.desc.response])
            # Only the physical channel reads the answers (a functional request's answer comes
            # on the same response id).
            rx = self._rx if name == self.desc.request_physical else deque()
            self.layers[name] = isotp.TransportLayerLogic(
                rxfn=lambda timeout, q=rx: q.popleft() if q else None,
                txfn=lambda msg, n=name: self._send(n, bytes(msg.data)),
                address=address, error_handler=self._error, params=params)
        self.response_id = ids[self.desc.response]

    def _error(self, exc: Exception) -> None:
        self.errors += 1

    def frame(self, data: bytes) -> None:
        """A DIAG_RESP frame arrived."""
        self._rx.append(isotp.CanMessage(arbitration_id=self.response_id, dlc=len(data),
                                         data=bytearray(data), is_fd=True))

    def request(self, req: udsoncan.Request, functional: bool = False) -> None:
        self.send(req.get_payload(), functional)

    def send(self, payload: bytes, functional: bool = False) -> None:
        """A request as its bytes (any SID, well formed or not: a tester's tests need both)."""
        name = self.desc.request_functional if functional else self.desc.request_physical
        self.layers[name].send(payload)
        self.layers[name].process()

    def busy(self) -> bool:
        """True while frames wait to be taken or a transfer is under way."""
        return bool(self._rx) or any(layer.transmitting() or layer.is_rx_active()
                                     for layer in self.layers.values())

    def process(self) -> list[bytes]:
        """Run the layers; the complete answers (payloads) received."""
        out = []
        for layer in self.layers.values():
            layer.process()
            while (pdu := layer.recv()) is not None:
                out.append(bytes(pdu))
        return out


def interpret(req: udsoncan.Request, payload: bytes, desc: Description | None = None) -> udsoncan.Response:
    """The answer ``payload`` to ``req`` parsed as udsoncan's client does: a
    :class:`udsoncan.Response`; for ReadDataByIdentifier and ReadDTCInformation its
    ``service_data`` filled by the service's ``interpret_response`` (positive answers)."""
    desc = desc or load_description()
    resp = udsoncan.Response.from_payload(payload)
    if not resp.valid or not resp.positive:
        return resp
    if req.service is udsoncan.services.ReadDataByIdentifier:
        data = req.data or b""
        dids = [int.from_bytes(data[i:i + 2], "big") for i in range(0, len(data) - 1, 2)]
        req.service.interpret_response(resp, didlist=dids, didconfig=desc.did_codecs())
    elif req.service is udsoncan.services.ReadDTCInformation:
        req.service.interpret_response(resp, subfunction=req.subfunction,
                                       extended_data_size=len(desc.extended_codec),
                                       didconfig=desc.did_codecs())
    return resp
