"""Foreign traffic on a bench's bus, as a second tool on the same machine might send it by mistake.

A process of its own (``python -m hil.benchmarks.flood``, or :func:`start` from a test or a
benchmark), so that the process it floods pays nothing for the sending. It waits for the run to
start (``--after-start S``: S seconds after the plant's heartbeat first says RUNNING), then sends
``--rate`` datagrams or frames a second for ``--seconds``, paced by ``time.sleep`` of 1 ms with
the frames due sent in between (bursts of rate / 1000, as a plain sleep-paced sender does).

Kinds (:data:`KINDS`):

* ``garbage``: random 40-byte datagrams (no python-can record; the embedded bus only);
* ``foreign-id``: CAN frames of standard ids the DBC does not define, random 8 bytes;
* ``dbc-id``: CAN frames of the DBC's ids with their DBC length and random data: a sender the
  DBC does not name (their E2E check fails but 1 in 256);
* ``mixed``: garbage, python-can records of foreign ids and a msgpack header announcing a
  4 G-element array, in turn.

On the embedded bus the frames go out of a plain UDP socket to the bus's group and port
(``IP_MULTICAST_IF`` 127.0.0.1, TTL 0: nothing leaves the loopback), without the bus's send lock,
as a stock ``udp_multicast`` peer sends; on any other python-can bus (``vcan0``) through
python-can. On stdout it prints one JSON line as it begins sending (``{"start": epoch}``) and
one at the end: what it sent, over how long (:func:`sent`).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import subprocess
import sys
import time
from collections.abc import Callable

import can
from can.interfaces.udp_multicast.utils import pack_message

KINDS = ("garbage", "foreign-id", "dbc-id", "mixed")
#: A msgpack header announcing an array of 4 G elements (and 5 bytes of it).
HUGE_ARRAY = b"\xdd\xff\xff\xff\xff" + bytes(5)
PACE = 1e-3


def foreign_ids(dbc_ids: set[int]) -> list[int]:
    """Every standard id the DBC leaves free."""
    return [i for i in range(0x800) if i not in dbc_ids]


def payloads(kind: str, dbc: dict[int, int], seed: int = 0) -> Callable[[], can.Message | bytes]:
    """A source of what ``kind`` sends: raw datagrams (bytes) or CAN frames; ``dbc`` maps the
    DBC's ids to their lengths."""
    rnd = random.Random(seed)
    free = foreign_ids(set(dbc))
    ids = sorted(dbc)

    def frame(arbitration_id: int, length: int) -> can.Message:
        return can.Message(arbitration_id=arbitration_id, is_extended_id=False, is_fd=length > 8,
                           bitrate_switch=length > 8, data=rnd.randbytes(length))

    if kind == "garbage":
        return lambda: os.urandom(40)
    if kind == "foreign-id":
        return lambda: frame(rnd.choice(free), 8)
    if kind == "dbc-id":
        def dbc_frame() -> can.Message:
            i = rnd.choice(ids)
            return frame(i, dbc[i])
        return dbc_frame
    if kind == "mixed":
        turn = iter(range(1 << 62))

        def mixed() -> can.Message | bytes:
            k = next(turn) % 3
            return os.urandom(40) if k == 0 else frame(rnd.choice(free), 8) if k == 1 else HUGE_ARRAY
        return mixed
    raise ValueError(f"unknown kind {kind!r}; known: {', '.join(KINDS)}")


class _Sender:
    """Sends datagrams or frames on the bus ``spec``: raw UDP on the embedded bus, else python-can."""

    def __init__(self, spec: str) -> None:
        from hil.transport.connect import parse_spec

        interface, channel = parse_spec(spec)
        self.bus: can.BusABC | None = None
        self.sock: socket.socket | None = None
        if interface in ("udp_loopback", "udp_multicast"):
            group, _, port = channel.partition(":")
            self.to = (group, int(port))
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        else:
            from hil.config import load
            from hil.transport.connect import open_bus

            self.bus = open_bus(spec, load().bus)

    def prepare(self, item: can.Message | bytes) -> can.Message | bytes | None:
        """What :meth:`send` sends for ``item``: on the embedded bus its datagram; elsewhere the
        frame, or None for a raw datagram (there are none on another bus)."""
        if self.sock is not None:
            return item if isinstance(item, bytes) else pack_message(item)
        return item if isinstance(item, can.Message) else None

    def send(self, item: can.Message | bytes | None) -> None:
        if self.sock is not None:
            self.sock.sendto(item, self.to)
        elif item is not None:
            self.bus.send(item)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        if self.bus is not None:
            self.bus.shutdown()


def wait_for_start(spec: str, timeout: float) -> bool:
    """Wait until the plant's heartbeat on ``spec`` says RUNNING; False after ``timeout``."""
    from hil.config import load
    from hil.contract.codec import Codec, load_database
    from hil.contract.enums import NodeState
    from hil.transport.connect import open_bus

    codec = Codec(load_database())
    hb = codec.message("HEARTBEAT_PLANT")
    end = time.monotonic() + timeout
    with open_bus(spec, load().bus, receive_ids=[hb.frame_id]) as bus:
        while time.monotonic() < end:
            msg = bus.recv(0.2)
            if msg is None or msg.arbitration_id != hb.frame_id:
                continue
            got = codec.decode(msg)
            if got is not None and int(got[1]["STATE"]) == NodeState.RUNNING:
                return True
    return False


#: Distinct items a flood cycles through, made before it starts: sending is then one ``sendto``.
POOL = 4096


def flood(spec: str, kind: str, rate: float, seconds: float, seed: int = 0,
          announce: bool = False) -> dict:
    """Send ``rate`` items a second of ``kind`` for ``seconds`` on ``spec``; what was sent
    (``announce``: first print a JSON line ``{"start": epoch}`` as the sending begins)."""
    from hil.contract.codec import Codec, load_database

    codec = Codec(load_database())
    dbc = {m.frame_id: m.length for m in codec.db.messages}
    sender = _Sender(spec)
    source = payloads(kind, dbc, seed)
    pool = [sender.prepare(source()) for _ in range(POOL)]
    sent = 0
    if announce:
        print(json.dumps({"start": time.time()}), flush=True)
    t0 = time.perf_counter()
    try:
        while True:
            elapsed = time.perf_counter() - t0
            if elapsed >= seconds:
                break
            due = min(int(elapsed * rate) + 1, int(seconds * rate))
            while sent < due:
                sender.send(pool[sent % POOL])
                sent += 1
            time.sleep(PACE)
    finally:
        sender.close()
    wall = time.perf_counter() - t0
    return {"kind": kind, "sent": sent, "seconds": wall, "rate": sent / wall if wall else 0.0}


def sent(stdout: str) -> dict:
    """What a flood process sent, from its stdout (its last line)."""
    return json.loads(stdout.strip().splitlines()[-1])


def start(spec: str, kind: str, rate: float, seconds: float, after_start: float | None = None,
          delay: float = 0.0) -> subprocess.Popen:
    """The flood as a process of its own (end it by its pid; its stdout is its JSON line)."""
    args = [sys.executable, "-m", "hil.benchmarks.flood", "--bus", spec, "--kind", kind,
            "--rate", f"{rate:g}", "--seconds", f"{seconds:g}", "--delay", f"{delay:g}"]
    if after_start is not None:
        args += ["--after-start", f"{after_start:g}"]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.benchmarks.flood", description=__doc__.split("\n")[0])
    p.add_argument("--bus", required=True, help="the bus spec (udp_loopback:GROUP:PORT, vcan0)")
    p.add_argument("--kind", choices=KINDS, default="garbage")
    p.add_argument("--rate", type=float, required=True, help="items per second")
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--after-start", type=float, metavar="S",
                   help="begin S s after the plant's heartbeat first says RUNNING")
    p.add_argument("--delay", type=float, default=0.0, help="begin after this many seconds")
    p.add_argument("--start-timeout", type=float, default=120.0)
    args = p.parse_args(argv)
    if args.after_start is not None:
        if not wait_for_start(args.bus, args.start_timeout):
            print("flood: the run did not start", file=sys.stderr)
            return 1
        time.sleep(args.after_start)
    time.sleep(args.delay)
    print(json.dumps(flood(args.bus, args.kind, args.rate, args.seconds, announce=True)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
