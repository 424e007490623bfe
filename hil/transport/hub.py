"""The embedded virtual bus: python-can-remote's server, fanning frames out between its peers.

Every client connection is a peer; a frame sent by one reaches every other peer whose filters
accept it (not itself), like a real bus. The hub runs in its own process (``python -m
hil.transport.hub``, started by :class:`EmbeddedHub`) so it never competes with a node for a GIL.
Bound to 127.0.0.1 unless told otherwise; port 0 picks a free port.

Upstream prints tracebacks when a peer drops (from the request handler and from the per-client
send thread). Here a connection is served by :class:`_Handler`, which ends it quietly and prints
one line: ``hub: peer HOST:PORT disconnected``.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from types import FrameType

import can
from can_remote.protocol import (
    BINARY_MESSAGE_TYPE,
    BINARY_MSG_STRUCT,
    IS_BRS,
    IS_EXTENDED_ID,
    IS_FD,
    RemoteProtocolBase,
)
from can_remote.server import ClientRequestHandler, RemoteServer
from can_remote.websocket import WebSocket, WebsocketClosed, get_accept_key

from hil.runtime.process import terminate

LOOPBACK = "127.0.0.1"
CHANNEL = "hil"
PROTOCOLS = ("can.binary+json.v1", "can.json.v1")
START_TIMEOUT = 10.0


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class _Peer:
    """One connected client: its websocket, protocol and acceptance filters."""

    def __init__(self, name: str, ws: WebSocket, config: dict) -> None:
        self.name, self.ws = name, ws
        self.protocol = RemoteProtocolBase(ws)
        self.binary = ws.protocol == PROTOCOLS[0]
        self.filters = [(f["can_id"], f["can_mask"], f.get("extended"))
                        for f in config.get("can_filters") or []]

    def wants(self, arbitration_id: int, extended: bool) -> bool:
        return not self.filters or any(
            (arbitration_id & mask) == (can_id & mask) and (ext is None or ext == extended)
            for can_id, mask, ext in self.filters)

    def forward(self, raw: bytearray | None, msg: can.Message) -> None:
        """Send a frame: the binary record as it came when both ends speak binary."""
        if raw is not None and self.binary:
            self.ws.send(raw)
        else:
            self.protocol.send_msg(msg)


def _decode_binary(raw: bytearray) -> can.Message | None:
    if not raw or raw[0] != BINARY_MESSAGE_TYPE:
        return None
    timestamp, arb_id, dlc, flags = BINARY_MSG_STRUCT.unpack_from(raw, 1)
    return can.Message(timestamp=timestamp, arbitration_id=arb_id, dlc=dlc,
                       is_extended_id=bool(flags & IS_EXTENDED_ID), is_fd=bool(flags & IS_FD),
                       bitrate_switch=bool(flags & IS_BRS), data=raw[15:])


class _Handler(ClientRequestHandler):
    def start_websocket(self) -> None:
        name = f"{self.client_address[0]}:{self.client_address[1]}"
        offered = [p.strip() for p in self.headers.get("Sec-WebSocket-Protocol", PROTOCOLS[1]).split(",")]
        chosen = PROTOCOLS[0] if PROTOCOLS[0] in offered else PROTOCOLS[1]
        self.send_response(101)
        self.send_header("Upgrade", "WebSocket")
        self.send_header("Connection", "Upgrade")
        self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
        self.send_header("Sec-WebSocket-Protocol", chosen)
        self.end_headers()
        _say(f"hub: peer {name} connected")
        server: HubServer = self.server
        reason, peer = "", None
        try:
            ws = WebSocket(None, chosen, sock=self.request)
            request = RemoteProtocolBase(ws).recv(START_TIMEOUT)
            if not isinstance(request, dict) or request.get("type") != "bus_request":
                raise ValueError("the peer did not ask for a bus")
            peer = _Peer(name, ws, request["payload"].get("config", {}))
            peer.protocol.send("bus_response", {"channel_info": f"hil embedded bus {CHANNEL}"})
            server.add(peer)
            self._relay(server, peer)
        except (OSError, WebsocketClosed):
            pass
        except Exception as exc:  # noqa: BLE001 - whatever the peer did, the hub keeps serving
            reason = f" ({type(exc).__name__}: {exc})"
        finally:
            if peer is not None:
                server.remove(peer)
        _say(f"hub: peer {name} disconnected{reason}")

    @staticmethod
    def _relay(server: HubServer, peer: _Peer) -> None:
        """Read the peer's frames and hand each to every other peer that accepts it, at once."""
        while True:
            data = peer.ws.read()
            if isinstance(data, bytearray):
                raw, msg = data, _decode_binary(data)
            else:
                event = json.loads(data)
                if event.get("type") != "message":
                    continue
                raw, msg = None, can.Message(**event["payload"])
            if msg is None:
                continue
            with server.wire:   # one frame on the wire at a time, as on a CAN bus
                for other in server.peers:
                    if other is not peer and other.wants(msg.arbitration_id, msg.is_extended_id):
                        try:
                            other.forward(raw, msg)
                        except (OSError, WebsocketClosed):
                            pass   # that peer's own reader notices and says so


class HubServer(RemoteServer):
    """python-can-remote's server with a direct fan-out between its peers.

    Upstream gives each peer a python-can ``virtual`` bus, a queue and a sender thread: three
    thread hand-offs and a deep copy per frame and receiver. Here the reader thread of the
    sending peer writes the frame straight to every accepting peer (binary records are passed on
    as they came), which halves the hub's CPU per frame and takes a hop's latency from ~160 µs
    towards the socket's own. Filters a client gives (``can_filters``) are applied here, so a
    node is not sent frames it does not read.
    """

    def __init__(self, host: str = LOOPBACK, port: int = 0, parent: int | None = None) -> None:
        super().__init__(host, port)
        self.RequestHandlerClass = _Handler
        self.parent = parent
        self.peers: tuple[_Peer, ...] = ()
        self._lock = threading.Lock()
        # Held while one frame is written to every peer: all peers see all frames in one order,
        # so a frame sent in answer to another always arrives after it, everywhere.
        self.wire = threading.Lock()

    def add(self, peer: _Peer) -> None:
        with self._lock:
            self.peers = (*self.peers, peer)

    def remove(self, peer: _Peer) -> None:
        with self._lock:
            self.peers = tuple(p for p in self.peers if p is not peer)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"ws://{host}:{port}/"

    def service_actions(self) -> None:
        """Between polls: end with the process that started us, if it is gone."""
        if self.parent is not None and os.getppid() != self.parent:
            raise KeyboardInterrupt

    def handle_error(self, request: object, client_address: tuple) -> None:
        exc = sys.exc_info()[1]
        _say(f"hub: peer {client_address[0]}:{client_address[1]} dropped "
             f"({type(exc).__name__}: {exc})")


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def serve(host: str, port: int, on_ready: Callable[[HubServer], None],
          parent: int | None = None) -> None:
    """Bind (``OSError`` if the address is bad or taken), call ``on_ready``, serve until Ctrl-C,
    SIGTERM or the end of process ``parent``, then close."""
    server = HubServer(host, port, parent)
    signal.signal(signal.SIGTERM, _interrupt)
    # One reader thread per peer shares one GIL: hand it over every 0.2 ms rather than every
    # 5 ms, so a frame waiting to be forwarded is not held up behind another peer's thread.
    sys.setswitchinterval(2e-4)
    try:
        on_ready(server)
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


class EmbeddedHub:
    """The hub in a child process: ``with EmbeddedHub() as hub: open_bus(None, cfg, hub.url)``."""

    def __init__(self, host: str = LOOPBACK, port: int = 0) -> None:
        self.host, self.port = host, port
        self.url = ""
        self._proc: subprocess.Popen[str] | None = None

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc else None

    def start(self) -> EmbeddedHub:
        cmd = [sys.executable, "-m", "hil.transport.hub", "--host", self.host, "--port", str(self.port),
               "--parent", str(os.getpid())]
        # Its own session: a Ctrl-C meant for the bench reaches the bench, which ends the hub last.
        self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, start_new_session=True)
        ready, _, _ = select.select([self._proc.stdout], [], [], START_TIMEOUT)
        line = self._proc.stdout.readline() if ready else ""
        if not line:
            self.stop()
            raise RuntimeError(f"embedded hub did not start within {START_TIMEOUT} s")
        self.url = json.loads(line)["url"]
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Terminate the hub process by its pid and wait for it."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            terminate(proc, timeout)
        finally:
            proc.stdout.close()

    def __enter__(self) -> EmbeddedHub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.transport.hub", description=__doc__.splitlines()[0])
    parser.add_argument("--host", default=LOOPBACK)
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--parent", type=int, help="end when process PARENT is gone")
    args = parser.parse_args(argv)

    def ready(server: HubServer) -> None:
        print(json.dumps({"url": server.url, "pid": os.getpid()}), flush=True)

    try:
        serve(args.host, args.port, ready, args.parent)
    except OSError as exc:
        _say(f"hub: cannot listen on {args.host}:{args.port}: {exc.strerror or exc}")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
