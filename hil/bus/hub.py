"""The embedded virtual bus: python-can-remote's server over python-can's ``virtual`` interface.

Every client connection gets its own ``virtual`` bus instance on one channel, so a frame sent by one
node reaches every other node (not itself), like a real bus. The hub runs in its own process
(``python -m hil.bus.hub``, started by :class:`EmbeddedHub`) so it never competes with a node for
a GIL. Bound to 127.0.0.1 unless told otherwise; port 0 picks a free port.

Upstream prints tracebacks when a peer drops (from the request handler and from the per-client send
thread). Here the connection is served by :class:`_Handler` / :class:`_Protocol`, which end the
connection quietly, release its virtual bus, and print one line: ``hub: peer HOST:PORT
disconnected``.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
from collections.abc import Callable
from types import FrameType

from can_remote.server import ClientRequestHandler, RemoteServer, RemoteServerProtocol
from can_remote.websocket import WebSocket, WebsocketClosed, get_accept_key

LOOPBACK = "127.0.0.1"
CHANNEL = "hil"
PROTOCOLS = ("can.binary+json.v1", "can.json.v1")
START_TIMEOUT = 10.0


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class _Protocol(RemoteServerProtocol):
    def _send_to_client(self) -> None:
        """Forward bus frames to the peer until either side stops; always release the bus."""
        try:
            while self.running:
                msg = self.bus.recv(0.5)
                if msg is not None:
                    self.send_msg(msg)
        except (OSError, WebsocketClosed):
            self.running = False
        finally:
            self.bus.shutdown()


class _Handler(ClientRequestHandler):
    def start_websocket(self) -> None:
        peer = f"{self.client_address[0]}:{self.client_address[1]}"
        offered = [p.strip() for p in self.headers.get("Sec-WebSocket-Protocol", PROTOCOLS[1]).split(",")]
        chosen = PROTOCOLS[0] if PROTOCOLS[0] in offered else PROTOCOLS[1]
        self.send_response(101)
        self.send_header("Upgrade", "WebSocket")
        self.send_header("Connection", "Upgrade")
        self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
        self.send_header("Sec-WebSocket-Protocol", chosen)
        self.end_headers()
        _say(f"hub: peer {peer} connected")
        reason = ""
        try:
            _Protocol(self.server.config, WebSocket(None, chosen, sock=self.request)).run()
        except Exception as exc:  # noqa: BLE001 - whatever the peer did, the hub keeps serving
            reason = f" ({type(exc).__name__}: {exc})"
        _say(f"hub: peer {peer} disconnected{reason}")


class HubServer(RemoteServer):
    """RemoteServer on the ``virtual`` interface with quiet peer handling."""

    def __init__(self, host: str = LOOPBACK, port: int = 0) -> None:
        super().__init__(host, port, interface="virtual", channel=CHANNEL)
        self.RequestHandlerClass = _Handler

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"ws://{host}:{port}/"

    def handle_error(self, request: object, client_address: tuple) -> None:
        exc = sys.exc_info()[1]
        _say(f"hub: peer {client_address[0]}:{client_address[1]} dropped "
             f"({type(exc).__name__}: {exc})")


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def serve(host: str, port: int, on_ready: Callable[[HubServer], None]) -> None:
    """Bind (``OSError`` if the address is bad or taken), call ``on_ready``, serve until Ctrl-C or
    SIGTERM, then close."""
    server = HubServer(host, port)
    signal.signal(signal.SIGTERM, _interrupt)
    # Two threads per peer share one GIL: hand it over every 0.2 ms rather than every 5 ms, so
    # a frame waiting to be forwarded is not held up behind another peer's thread.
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
        cmd = [sys.executable, "-m", "hil.bus.hub", "--host", self.host, "--port", str(self.port)]
        self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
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
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    os.kill(proc.pid, signal.SIGKILL)
                    proc.wait()
        finally:
            proc.stdout.close()

    def __enter__(self) -> EmbeddedHub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.bus.hub", description=__doc__.splitlines()[0])
    parser.add_argument("--host", default=LOOPBACK)
    parser.add_argument("--port", type=int, default=0)
    args = parser.parse_args(argv)

    def ready(server: HubServer) -> None:
        print(json.dumps({"url": server.url, "pid": os.getpid()}), flush=True)

    try:
        serve(args.host, args.port, ready)
    except OSError as exc:
        _say(f"hub: cannot listen on {args.host}:{args.port}: {exc.strerror or exc}")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
