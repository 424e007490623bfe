"""The ECU's UDS server (ISO 14229-1) on ISO-TP (ISO 15765-2): docs/diagnostics.md, ECU-D01..D19.

Written like the rest of the firmware: an RX handler (:meth:`UdsServer.frame`, from the ECU's
on_frame) and a tick handler (:meth:`UdsServer.tick`, from the ECU's on_tick), both on the
ECU's clock, so that the server works in virtual time, in lockstep and in real time alike.
ISO-TP is can-isotp's :class:`isotp.TransportLayerLogic`, driven by ``process()`` from those
two handlers with the frames the ECU received (no thread, no socket); requests are parsed and
responses built with udsoncan's :class:`~udsoncan.Request` and :class:`~udsoncan.Response`.
The only bytes put together here are each service's response data, in the layout the standard
gives it (udsoncan builds requests and parses responses, the client's side, not the server's).

The ISO-TP timers N_Bs/N_Cr and STmin are can-isotp's, on the wall clock (1 s); the UDS timers
(P2, P2*, S3, the security delay, the routine) are the ECU's, on its clock.

Request handling follows ISO 14229-1:2020 Figure 5 (general server response behaviour): the
service, then its session, then the minimum length, the sub-function and its session, then the
length of the whole request, then the service's own checks. A functional request gets no NRC
0x11, 0x12, 0x31, 0x7E or 0x7F (7.5); a positive response is suppressed when the request's
suppressPosRspMsgIndicationBit is set (not after an NRC 0x78).
"""

from __future__ import annotations

import struct
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import isotp
import udsoncan
from udsoncan import services as svc

from firmware_sim.dtc import DtcMemory
from hil.contract.diagnostics import Description, Did, Routine

Code = udsoncan.Response.Code
#: NRCs a server does not send to a functionally addressed request (ISO 14229-1:2020 7.5).
SUPPRESSED_FUNCTIONAL = frozenset({Code.ServiceNotSupported, Code.SubFunctionNotSupported,
                                   Code.RequestOutOfRange, Code.SubFunctionNotSupportedInActiveSession,
                                   Code.ServiceNotSupportedInActiveSession})
ALL_DTCS = 0xFFFFFF
DTC_FORMAT_ISO14229_1 = 0x01
#: RoutineControl routineStatusRecord status values.
ROUTINE_RUNNING, ROUTINE_PASSED, ROUTINE_FAILED = 0, 1, 2
#: The seeded ``late_response`` defect: every answer this many P2 after its request.
LATE_RESPONSE_P2 = 1.5
#: The seeded ``wrong_nrc`` defect: NRC requestOutOfRange sent as this code.
WRONG_NRC = Code.GeneralReject


class Nrc(Exception):
    """A negative response with ``code``."""

    def __init__(self, code: int) -> None:
        super().__init__(udsoncan.Response.Code.get_name(code))
        self.code = code


class EcuServices(Protocol):
    """What the server asks of the ECU it runs in."""

    def did_values(self, did: Did) -> dict[str, Any]:
        """The value of ``did`` now, by its fields."""

    def write_calibration(self, did: Did, values: dict[str, Any]) -> None:
        """Store calibration ``did`` (non-volatile: kept across a reset)."""

    def can_run_routine(self) -> bool:
        """True when a routine may actuate the valve (no run going on)."""

    def start_routine(self, routine: Routine) -> None:
        ...

    def stop_routine(self) -> None:
        ...

    def routine_result(self) -> dict[str, Any] | None:
        """The routine's result so far (status, steps_done, worst_error); None if never run."""

    def can_reset(self) -> bool:
        ...

    def restart(self, now: float) -> None:
        """ECUReset: the ECU restarts through INIT."""


class ServerDefects(Protocol):
    security_bypassed: bool
    wrong_nrc: bool
    late_response: bool


class IsoTpPort:
    """The ECU's two ISO-TP channels (physical and functional request, one response id) as
    can-isotp transport layers fed from the ECU's RX handler and sending through ``send``."""

    def __init__(self, desc: Description, ids: dict[str, int], send: Callable[[bytes], None]) -> None:
        self._send = send
        params = {"stmin": desc.stmin_ms, "blocksize": desc.block_size, "tx_padding": desc.padding,
                  "tx_data_length": desc.frame_length, "can_fd": True, "bitrate_switch": True,
                  "override_receiver_stmin": desc.stmin_ms / 1000.0, "max_frame_size": 4095}
        self.errors = 0
        self._rx: dict[str, deque[isotp.CanMessage]] = {}
        self.layers: dict[str, isotp.TransportLayerLogic] = {}
        for name in (desc.request_physical, desc.request_functional):
            queue: deque[isotp.CanMessage] = deque()
            self._rx[name] = queue
            address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=ids[desc.response],
                                    rxid=ids[name])
            self.layers[name] = isotp.TransportLayerLogic(
                rxfn=lambda timeout, q=queue: q.popleft() if q else None, txfn=self._tx,
                address=address, error_handler=self._error, params=params)
        self._ids = ids

    def _tx(self, msg: isotp.CanMessage) -> None:
        self._send(bytes(msg.data))

    def _error(self, exc: Exception) -> None:
        self.errors += 1

    def feed(self, name: str, data: bytes) -> None:
        self._rx[name].append(isotp.CanMessage(arbitration_id=self._ids[name], dlc=len(data),
                                               data=bytearray(data), is_fd=True))

    def busy(self) -> bool:
        """True while a channel has frames to take or a transfer is under way."""
        return any(self._rx[n] or layer.transmitting() or layer.is_rx_active()
                   for n, layer in self.layers.items())

    def process(self) -> list[tuple[str, bytes]]:
        """Run both layers; the complete requests received, by channel."""
        out = []
        for name, layer in self.layers.items():
            layer.process()
            while (pdu := layer.recv()) is not None:
                out.append((name, bytes(pdu)))
        return out

    def send(self, payload: bytes) -> None:
        self.layers[next(iter(self.layers))].send(payload)


class UdsServer:
    """The UDS application of the ECU: sessions, security, DIDs, DTCs, routines."""

    def __init__(self, desc: Description, ecu: EcuServices, dtcs: DtcMemory,
                 send: Callable[[bytes], None], ids: dict[str, int], defects: ServerDefects,
                 seed: int = 0x2545F491) -> None:
        self.desc, self.ecu, self.dtcs, self.defects = desc, ecu, dtcs, defects
        self.port = IsoTpPort(desc, ids, send)
        handlers: dict[type, Callable[[udsoncan.Request, float], bytes | None]] = {
            svc.DiagnosticSessionControl: self._session_control,
            svc.ECUReset: self._ecu_reset,
            svc.ClearDiagnosticInformation: self._clear,
            svc.ReadDTCInformation: self._read_dtc,
            svc.ReadDataByIdentifier: self._read_did,
            svc.SecurityAccess: self._security,
            svc.WriteDataByIdentifier: self._write_did,
            svc.RoutineControl: self._routine,
            svc.TesterPresent: self._tester_present,
            svc.ControlDTCSetting: self._dtc_setting,
        }
        # The services of the description, each with the sessions it is served in.
        self.handlers = {cls: (handlers[cls], frozenset(desc.sessions[n] for n in
                                                        desc.services[cls.request_id()].sessions))
                         for cls in handlers if cls.request_id() in desc.services}
        self._prng = seed or 1
        # Security: the attempt counter and the delay survive an ECUReset (no reset to get
        # around the delay); the unlocked state and the seed do not.
        self.failed_keys = 0
        self.delay_until = -1.0
        self.requests = 0
        self.responses = 0
        self._restart(0.0)

    def _restart(self, now: float) -> None:
        self.session = self.desc.sessions["default"]
        self.unlocked = False
        self.seed: int | None = None
        self.last_activity = now
        self.pending: tuple[udsoncan.Request, Routine, float] | None = None   # a start answered 0x78
        self.last_pending = now
        self.outbox: deque[tuple[float, bytes]] = deque()
        self.reset_after_send = False
        self.dtcs.enabled = True

    # --- RX and tick handlers ----------------------------------------------------------------
    def frame(self, name: str, data: bytes, now: float) -> None:
        """A diagnostic frame (DIAG_REQ_PHYS or DIAG_REQ_FUNC) arrived."""
        self.port.feed(name, data)
        self._process(now)

    def tick(self, now: float) -> None:
        """The ECU's period: ISO-TP transfers, answers due, the pending routine, S3."""
        if self.port.busy():
            self._process(now)
        if self.outbox:
            self._flush(now)
        if self.pending is not None:
            self._pending(now)
        elif (self.session != self.desc.sessions["default"]
              and now - self.last_activity > self.desc.s3):
            self._to_default()                                       # ECU-D03: S3 expired

    def _process(self, now: float) -> None:
        for channel, payload in self.port.process():
            self.requests += 1
            self.last_activity = now
            answer = self._serve(payload, channel == self.desc.request_functional, now)
            if answer is not None:
                self._queue(answer, now)
        if self.outbox:
            self._flush(now)

    def _queue(self, answer: bytes, now: float) -> None:
        due = now + LATE_RESPONSE_P2 * self.desc.p2 if self.defects.late_response else now
        self.outbox.append((due, answer))

    def _flush(self, now: float) -> None:
        while self.outbox and self.outbox[0][0] <= now:
            self.port.send(self.outbox.popleft()[1])
            self.responses += 1
            self.port.process()
        if self.reset_after_send and not self.outbox and not self.port.busy():
            self.reset_after_send = False
            self._restart(now)
            self.ecu.restart(now)                                    # ECU-D05

    # --- dispatch ----------------------------------------------------------------------------
    def _serve(self, payload: bytes, functional: bool, now: float) -> bytes | None:
        req = udsoncan.Request.from_payload(payload)
        service = req.service
        try:
            if self.pending is not None and service is not svc.TesterPresent:
                raise Nrc(Code.BusyRepeatRequest)
            entry = self.handlers.get(service) if service is not None else None
            if entry is None:
                raise Nrc(Code.ServiceNotSupported)
            handler, sessions = entry
            if self.session not in sessions:
                raise Nrc(Code.ServiceNotSupportedInActiveSession)
            if service.use_subfunction() and len(payload) < 2:
                raise Nrc(Code.IncorrectMessageLengthOrInvalidFormat)
            data = handler(req, now)
        except Nrc as exc:
            code = exc.code
            if code == Code.RequestOutOfRange and self.defects.wrong_nrc:
                code = WRONG_NRC
            if functional and exc.code in SUPPRESSED_FUNCTIONAL:
                return None
            if service is None:
                # No service class for this SID: the standard's three bytes, 7F SID 11.
                return bytes((0x7F, payload[0], Code.ServiceNotSupported)) if payload else None
            return udsoncan.Response(service, code).get_payload()
        if data is None or req.suppress_positive_response:
            return None
        return udsoncan.Response(service, Code.PositiveResponse, data).get_payload()

    @staticmethod
    def _length(payload_len: int, want: int) -> None:
        if payload_len != want:
            raise Nrc(Code.IncorrectMessageLengthOrInvalidFormat)

    @staticmethod
    def _size(req: udsoncan.Request) -> int:
        """The request's length in bytes, SID included."""
        return 1 + (1 if req.service.use_subfunction() else 0) + len(req.data or b"")

    # --- services ----------------------------------------------------------------------------
    def _session_control(self, req: udsoncan.Request, now: float) -> bytes:
        if req.subfunction not in self.desc.sessions.values():
            raise Nrc(Code.SubFunctionNotSupported)
        self._length(self._size(req), 2)
        default = self.desc.sessions["default"]
        if not (self.session == default and req.subfunction == default):
            self.unlocked, self.seed = False, None                    # ECU-D02: relocked
        if req.subfunction == default:
            self._to_default()
        self.session = req.subfunction
        return bytes((req.subfunction,)) + struct.pack(">HH", round(self.desc.p2 * 1000),
                                                        round(self.desc.p2_star * 100))

    def _to_default(self) -> None:
        self.session = self.desc.sessions["default"]
        self.unlocked, self.seed = False, None
        self.dtcs.enabled = True                                     # ControlDTCSetting ends
        if self.ecu.routine_result() is not None and self.ecu.routine_result()["status"] == ROUTINE_RUNNING:
            self.ecu.stop_routine()

    def _ecu_reset(self, req: udsoncan.Request, now: float) -> bytes:
        if req.subfunction not in (svc.ECUReset.ResetType.hardReset, svc.ECUReset.ResetType.softReset):
            raise Nrc(Code.SubFunctionNotSupported)
        self._length(self._size(req), 2)
        if not self.ecu.can_reset():
            raise Nrc(Code.ConditionsNotCorrect)
        self.reset_after_send = True
        return bytes((req.subfunction,))

    def _tester_present(self, req: udsoncan.Request, now: float) -> bytes:
        if req.subfunction != 0:
            raise Nrc(Code.SubFunctionNotSupported)
        self._length(self._size(req), 2)
        return b"\x00"

    def _dtc_setting(self, req: udsoncan.Request, now: float) -> bytes:
        kinds = svc.ControlDTCSetting.SettingType
        if req.subfunction not in (kinds.on, kinds.off):
            raise Nrc(Code.SubFunctionNotSupported)
        self._length(self._size(req), 2)
        self.dtcs.enabled = req.subfunction == kinds.on
        return bytes((req.subfunction,))

    def _security(self, req: udsoncan.Request, now: float) -> bytes:
        level = self.desc.security_level
        if req.subfunction not in (level, level + 1):
            raise Nrc(Code.SubFunctionNotSupported)
        n = self.desc.seed_bytes
        if req.subfunction == level:                                  # requestSeed
            self._length(self._size(req), 2)
            if now < self.delay_until:
                raise Nrc(Code.RequiredTimeDelayNotExpired)           # ECU-D08
            if self.unlocked:
                return bytes((level,)) + bytes(n)                     # unlocked: seed 0
            self.seed = self._next_seed()
            return bytes((level,)) + self.seed.to_bytes(n, "big")
        self._length(self._size(req), 2 + n)                          # sendKey
        if self.seed is None:
            raise Nrc(Code.RequestSequenceError)
        key = int.from_bytes(req.data, "big")
        expected = self.desc.key(self.seed)
        self.seed = None
        if key == expected or self.defects.security_bypassed:
            self.unlocked, self.failed_keys = True, 0
            return bytes((level + 1,))
        self.failed_keys += 1
        if self.failed_keys >= self.desc.max_attempts:
            self.failed_keys = 0
            self.delay_until = now + self.desc.security_delay
            raise Nrc(Code.ExceedNumberOfAttempts)
        raise Nrc(Code.InvalidKey)

    def _next_seed(self) -> int:
        """xorshift32: a new non-zero seed per requestSeed."""
        x = self._prng
        x ^= (x << 13) & 0xFFFFFFFF
        x ^= x >> 17
        x ^= (x << 5) & 0xFFFFFFFF
        self._prng = x
        return x

    def _secure(self, level: int) -> None:
        if level and not self.unlocked and not self.defects.security_bypassed:
            raise Nrc(Code.SecurityAccessDenied)

    def _read_did(self, req: udsoncan.Request, now: float) -> bytes:
        data = req.data or b""
        if len(data) < 2 or len(data) % 2:
            raise Nrc(Code.IncorrectMessageLengthOrInvalidFormat)
        out = b""
        for (did_id,) in struct.iter_unpack(">H", data):
            did = self.desc.dids.get(did_id)
            if did is not None:
                out += struct.pack(">H", did_id) + did.codec.encode(self.ecu.did_values(did))
        if not out:
            raise Nrc(Code.RequestOutOfRange)
        if len(out) + 1 > 4095:
            raise Nrc(Code.ResponseTooLong)
        return out

    def _write_did(self, req: udsoncan.Request, now: float) -> bytes:
        data = req.data or b""
        if len(data) < 3:
            raise Nrc(Code.IncorrectMessageLengthOrInvalidFormat)
        did_id = struct.unpack(">H", data[:2])[0]
        did = self.desc.dids.get(did_id)
        if did is None or not did.writable:
            raise Nrc(Code.RequestOutOfRange)
        if self.session != self.desc.sessions[did.write_session]:
            raise Nrc(Code.RequestOutOfRange)
        self._secure(did.write_security)
        if len(data) - 2 != len(did.codec):
            raise Nrc(Code.IncorrectMessageLengthOrInvalidFormat)
        values = did.codec.decode(data[2:])
        for (lo, hi), v in zip(did.ranges, values.values(), strict=False):
            if not lo <= v <= hi:                                     # NaN fails too
                raise Nrc(Code.RequestOutOfRange)
        self.ecu.write_calibration(did, values)
        return data[:2]

    def _clear(self, req: udsoncan.Request, now: float) -> bytes:
        data = req.data or b""
        self._length(len(data), 3)
        group = int.from_bytes(data, "big")
        if group != ALL_DTCS and self.dtcs.by_code(group) is None:
            raise Nrc(Code.RequestOutOfRange)
        self.dtcs.clear(None if group == ALL_DTCS else group)
        return b""

    def _read_dtc(self, req: udsoncan.Request, now: float) -> bytes:
        kinds = svc.ReadDTCInformation.Subfunction
        sub, data, avail = req.subfunction, req.data or b"", self.desc.dtc_availability
        if sub in (kinds.reportNumberOfDTCByStatusMask, kinds.reportDTCByStatusMask):
            self._length(len(data), 1)
            found = self.dtcs.matching(data[0], avail)
            if sub == kinds.reportNumberOfDTCByStatusMask:
                return struct.pack(">BBBH", sub, avail, DTC_FORMAT_ISO14229_1, len(found))
            return bytes((sub, avail)) + b"".join(r.code.to_bytes(3, "big") + bytes((r.status & avail,))
                                                  for r in found)
        if sub == kinds.reportSupportedDTCs:
            self._length(len(data), 0)
            return bytes((sub, avail)) + b"".join(r.code.to_bytes(3, "big") + bytes((r.status & avail,))
                                                  for r in self.dtcs.records.values())
        if sub in (kinds.reportDTCSnapshotRecordByDTCNumber, kinds.reportDTCExtendedDataRecordByDTCNumber):
            self._length(len(data), 4)
            record = self.dtcs.by_code(int.from_bytes(data[:3], "big"))
            number = data[3]
            snap = sub == kinds.reportDTCSnapshotRecordByDTCNumber
            wanted = self.desc.snapshot_record if snap else self.desc.extended_record
            if record is None or number not in (wanted, 0xFF):
                raise Nrc(Code.RequestOutOfRange)
            head = bytes((sub,)) + record.code.to_bytes(3, "big") + bytes((record.status & avail,))
            if snap:
                if record.snapshot is None:
                    return head
                body = b"".join(struct.pack(">H", d) + self.desc.dids[d].codec.encode(v)
                                for d, v in record.snapshot.items())
                return head + bytes((wanted, len(record.snapshot))) + body
            return head + bytes((wanted,)) + self.desc.extended_codec.encode(
                {"occurrences": record.occurrences})
        raise Nrc(Code.SubFunctionNotSupported)

    def _routine(self, req: udsoncan.Request, now: float) -> bytes | None:
        kinds = svc.RoutineControl.ControlType
        if req.subfunction not in (kinds.startRoutine, kinds.stopRoutine, kinds.requestRoutineResults):
            raise Nrc(Code.SubFunctionNotSupported)
        data = req.data or b""
        if len(data) < 2:
            raise Nrc(Code.IncorrectMessageLengthOrInvalidFormat)
        routine = self.desc.routines.get(struct.unpack(">H", data[:2])[0])
        if routine is None:
            raise Nrc(Code.RequestOutOfRange)
        self._secure(routine.security)
        self._length(len(data), 2)
        result = self.ecu.routine_result()
        if req.subfunction == kinds.startRoutine:
            if not self.ecu.can_run_routine():
                raise Nrc(Code.ConditionsNotCorrect)
            self.ecu.start_routine(routine)
            self.pending = (req, routine, now)                        # ECU-D15: answered 0x78
            self._respond_pending(req, now)
            return None
        if result is None:
            raise Nrc(Code.RequestSequenceError)
        if req.subfunction == kinds.stopRoutine:
            if result["status"] != ROUTINE_RUNNING:
                raise Nrc(Code.RequestSequenceError)
            self.ecu.stop_routine()
            result = self.ecu.routine_result()
        return bytes((req.subfunction,)) + data[:2] + routine.result.encode(result)

    def _respond_pending(self, req: udsoncan.Request, now: float) -> None:
        """NRC 0x78: the request is in work, the final answer within P2*."""
        self._queue(udsoncan.Response(req.service, Code.RequestCorrectlyReceived_ResponsePending)
                    .get_payload(), now)
        self.last_pending = now

    def _pending(self, now: float) -> None:
        req, routine, _ = self.pending
        self.last_activity = now
        result = self.ecu.routine_result()
        if result is not None and result["status"] != ROUTINE_RUNNING:
            self.pending = None
            data = bytes((req.subfunction,)) + struct.pack(">H", routine.id) + routine.result.encode(result)
            # The final answer after 0x78 is sent even when suppressPosRsp was asked.
            self._queue(udsoncan.Response(req.service, Code.PositiveResponse, data).get_payload(), now)
            self._flush(now)
        elif now - self.last_pending >= self.desc.pending_every:
            self._respond_pending(req, now)
            self._flush(now)
