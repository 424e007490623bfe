"""The embedded bus: python-can's ``udp_multicast`` wire format, kept on this machine's loopback.

Every frame is one UDP datagram to a multicast group (python-can's own msgpack record, so a stock
``-i udp_multicast`` peer reads and writes the same frames); the kernel hands each datagram to
every member's socket. There is no hub process and no server: nothing listens on a TCP port,
nothing serves files, and a member that stops reading only fills its own socket buffer — the
kernel drops frames for that member alone (counted in :attr:`LoopbackMulticastBus.dropped`),
every other member goes on at full speed.

Unlike the stock interface, the socket is pinned to the loopback interface (sent with
``IP_MULTICAST_IF`` 127.0.0.1, TTL 0, joined on 127.0.0.1), so frames never leave the machine
and no network route is needed. Registered with python-can as the interface ``udp_loopback``:
``python -m can.logger -i udp_loopback -c 239.74.163.2 --bus-kwargs port=PORT`` joins a running bench.

One global frame order: the kernel hands a loopback datagram to every member within the
``sendto`` that sent it, but two members sending at the same instant from two CPUs can reach
two other members in different orders (a few in 10 000 frames, measured by ``hil bench
latency``). So every member takes one lock around its ``sendto`` — an ``flock`` on
:func:`lock_path` of the group and port — and frames are serialized as arbitration serializes
them on a CAN bus (measured: no frame out of order). A member that holds the lock longer than
:data:`LOCK_WAIT` (stopped in mid-send) is passed over: the frame goes out unlocked and is
counted in :attr:`~LoopbackMulticastBus.unordered`. Stock ``udp_multicast`` peers take no lock.

Received datagrams are bounded before anything is allocated (a fixed receive buffer of
:data:`MAX_DATAGRAM` bytes); a datagram that does not unpack into a valid CAN frame (longer than
64 bytes, DLC ≠ length, bad flags, bad id) is refused and counted in :attr:`~LoopbackMulticastBus.
rejected` (and its peak rate), never raised to the reader, and the receive goes on to the next
datagram at once: a refused, filtered-out or own datagram costs a reader one short step, never
the frames behind it (python-can's ``recv(0)`` would pass a None on as "nothing more"). With id
filters, the kernel drops what is no python-can record of those ids before it wakes the member.
Acceptance filters of simple ``(id, mask)`` form are applied to the unpacked record before a
:class:`can.Message` is built. A received frame's ``timestamp`` is the kernel's receive time
(``SO_TIMESTAMPNS``, epoch seconds), not the time it was read: a reader may take its frames in
batches. ``send_periodic`` is python-can's own (a thread per task).
"""

from __future__ import annotations

import ctypes
import fcntl
import ipaddress
import os
import select
import signal
import socket
import struct
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from types import FrameType
from typing import Any

import can
import msgpack
from can.interfaces.udp_multicast.utils import pack_message
from can.typechecking import CanFilters

from hil.transport.rate import RateCount

LOOPBACK = "127.0.0.1"
DEFAULT_GROUP = "239.74.163.2"
DEFAULT_PORT = 43113
#: Largest datagram read: a 64-byte CAN FD frame packs into ~250 bytes.
MAX_DATAGRAM = 1024
RCVBUF = 1 << 20
#: Datagrams one receive call reads past that are no frame for the reader (refused, filtered out,
#: its own) before it returns None: more than a reader's socket holds between two of its reads at
#: any rate it can absorb (``hil bench foreign``), and a bound on one call under a flood it cannot.
MAX_SKIPPED = 512
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_OVFL = struct.Struct("@I")
#: The kernel's receive time of each datagram (``struct timespec``, CLOCK_REALTIME): a reader
#: that takes its frames in batches keeps each frame's own time in ``msg.timestamp``.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
#: Longest wait for the bus's send lock before a frame goes out without it (counted): longer
#: than a lock holder is descheduled on a loaded machine, short against a stalled member.
LOCK_WAIT = 20e-3
#: Poll interval of a waiter that cannot block on the lock (see ``LoopbackMulticastBus._lock``).
LOCK_POLL = 50e-6
#: How long a waiter first yields its CPU (to the holder, when they share one) before it blocks.
LOCK_SPIN = 30e-6
_REALTIME = (getattr(os, "SCHED_FIFO", -1), getattr(os, "SCHED_RR", -1))
_TRUNC = int(socket.MSG_TRUNC)
SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)
_MESSAGE_KEYS = frozenset(("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                           "is_error_frame", "channel", "dlc", "data", "is_fd", "bitrate_switch",
                           "error_state_indicator"))


def lock_path(group: str, port: int) -> str:
    """The file whose lock every member takes around a send (see the module's docstring)."""
    return os.path.join(tempfile.gettempdir(), f"hil-udp_loopback-{group}-{port}.lock")


def _open_lock(path: str) -> int:
    """The lock file, created 0600; refused if it is a link or another user's (who could then
    hold the lock and delay every send by :data:`LOCK_WAIT`)."""
    fd = os.open(path, os.O_CREAT | os.O_RDWR | os.O_NOFOLLOW, 0o600)
    if os.fstat(fd).st_uid != os.geteuid():
        os.close(fd)
        raise PermissionError(f"{path} belongs to another user")
    return fd


def free_port() -> int:
    """A UDP port no socket on this machine is bound to right now (one bus per run)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


# --- the kernel's receive filter ------------------------------------------------------------
# A classic BPF program on the member's socket (it sees the UDP header, then the datagram): drop
# this member's own frames (their source port is its send socket's) and, given a set of standard
# ids, every datagram but python-can records of an id in it. A record is judged only as python-can's
# pack_message lays it out (map of 11, "timestamp" float64 first, then "arbitration_id"): what a
# stock udp_multicast peer sends. A member with id filters (a node) thus gets neither foreign ids
# nor datagrams that are no such record (garbage): the kernel takes the first cut and wakes a
# node only for frames it reads; the runner, which reads every id, takes them in Python, refusing
# and counting what is no CAN frame.
_LDH, _LDB, _JEQ, _JGE, _RET = 0x28, 0x30, 0x15, 0x35, 0x06
_UDP = 8                                    # the record starts after the UDP header
_LAYOUT = ((0, 0x8B), (1, 0xA9), (11, 0xCB), (20, 0xAE))   # map(11), fixstr 9, float64, fixstr 14
_ID = 35                                    # the arbitration_id value's first byte
_WIDTH = ((0xCC, _LDB, 0x80, 0x100), (0xCD, _LDH, 0x100, 0x10000))   # uint8, uint16


def bpf_program(own_port: int, ids: Iterable[int] | None) -> list[tuple[int, int, int, int]]:
    """The filter as ``(code, jt, jf, k)``; jumps are resolved from the labels ``"accept"``,
    ``"drop"`` and ``"wide"`` (targets) written in place of jt/jf."""
    prog: list[tuple[int, Any, Any, int]] = [(_LDH, 0, 0, 0), (_JEQ, "drop", 0, own_port)]
    if ids is not None:
        ids = sorted(set(ids))
        for offset, byte in _LAYOUT:
            prog += [(_LDB, 0, 0, _UDP + offset), (_JEQ, 0, "drop", byte)]
        prog += [(_LDB, 0, 0, _UDP + _ID), (_JGE, "wide", 0, 0x80)]
        prog += [(_JEQ, "accept", 0, i) for i in ids if i < 0x80] + [(_RET, 0, 0, 0)]
        prog.append(("wide", 0, 0, 0))
        for j, (marker, load, lo, hi) in enumerate(_WIDTH):
            prog += [(_JEQ, 0, f"next{j}", marker), (_LDB if load == _LDB else _LDH, 0, 0, _UDP + _ID + 1)]
            prog += [(_JEQ, "accept", 0, i) for i in ids if lo <= i < hi] + [(_RET, 0, 0, 0)]
            prog.append((f"next{j}", 0, 0, 0))
    prog += [("accept", 0, 0, 0), (_RET, 0, 0, 0xFFFFFFFF), ("drop", 0, 0, 0), (_RET, 0, 0, 0)]
    # Labels are the rows whose code is a string; they take no place in the program.
    where, n = {}, 0
    for row in prog:
        if isinstance(row[0], str):
            where[row[0]] = n
        else:
            n += 1
    out, pc = [], 0
    for code, jt, jf, k in prog:
        if isinstance(code, str):
            continue
        # At "wide" the accumulator still holds the value's first byte: its msgpack marker.
        jt = where[jt] - pc - 1 if isinstance(jt, str) else jt
        jf = where[jf] - pc - 1 if isinstance(jf, str) else jf
        out.append((code, jt, jf, k))
        pc += 1
    return out


def attach_filter(sock: socket.socket, program: list[tuple[int, int, int, int]]) -> None:
    """Attach a classic BPF program to ``sock`` (Linux); the kernel copies it."""
    rows = b"".join(struct.pack("HBBI", *row) for row in program)
    buf = ctypes.create_string_buffer(rows)
    sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER,
                    struct.pack("HL", len(program), ctypes.addressof(buf)))


# --- the send lock's bounded wait ---------------------------------------------------------------
class _LockTimeout(Exception):
    """Raised by the ``SIGALRM`` handler into a blocking ``flock`` that waited :data:`LOCK_WAIT`."""


class _Alarm:
    armed = False     # True only while a blocking flock waits: a late SIGALRM then does nothing


def _on_alarm(signum: int, frame: FrameType | None) -> None:
    if _Alarm.armed:
        raise _LockTimeout


def _alarm_usable() -> bool:
    """True in the main thread of a process whose ``SIGALRM`` is ours or unused (installed then),
    not blocked, and whose real-time interval timer is not running."""
    if threading.get_ident() != threading.main_thread().ident:
        return False
    if signal.SIGALRM in signal.pthread_sigmask(signal.SIG_BLOCK, []):
        return False
    handler = signal.getsignal(signal.SIGALRM)
    if handler is not _on_alarm:
        if handler is not signal.SIG_DFL or signal.getitimer(signal.ITIMER_REAL) != (0.0, 0.0):
            return False
        signal.signal(signal.SIGALRM, _on_alarm)
    return True


def _wait_blocking(fd: int) -> bool:
    """A blocking ``flock`` of ``fd``, given up after :data:`LOCK_WAIT` (False: not held)."""
    got = False
    try:
        _Alarm.armed = True
        signal.setitimer(signal.ITIMER_REAL, LOCK_WAIT)
        fcntl.flock(fd, fcntl.LOCK_EX)
        got = True
    except _LockTimeout:
        # The alarm may have come just after flock returned: do not keep a lock we gave up on.
        fcntl.flock(fd, fcntl.LOCK_UN)
        got = False
    finally:
        _Alarm.armed = False
        signal.setitimer(signal.ITIMER_REAL, 0.0)
    return got


def _try_lock(fd: int) -> bool:
    """Take the lock of ``fd`` if it is free now."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


def _retry(fd: int, seconds: float, pause: Callable[[], None]) -> bool:
    """Try the lock of ``fd`` after each ``pause()`` for at most ``seconds``: True if taken."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pause()
        if _try_lock(fd):
            return True
    return False


def _yield_briefly(fd: int) -> bool:
    """Try the lock of ``fd`` while yielding the CPU for at most :data:`LOCK_SPIN` (not as a
    real-time task, whose yield gives way to no lower priority): True if taken."""
    return os.sched_getscheduler(0) not in _REALTIME and _retry(fd, LOCK_SPIN, os.sched_yield)


def _wait_polling(fd: int) -> bool:
    """Try the lock of ``fd`` every :data:`LOCK_POLL` for at most :data:`LOCK_WAIT`."""
    return _retry(fd, LOCK_WAIT, lambda: time.sleep(LOCK_POLL))


class LoopbackMulticastBus(can.BusABC):
    """A CAN bus between the processes of this machine: one multicast group on the loopback.

    :param channel: IPv4 multicast group (``239.0.0.0/8``: administratively scoped).
    :param port: UDP port; one port per bench run keeps two runs apart.
    :param fd: accept CAN FD frames (always carried; ``False`` refuses to send them).
    :param receive_buffer: the socket's receive buffer [bytes] (the kernel doubles it, within
        ``net.core.rmem_max``): how many frames wait for a reader that is late.
    """

    def __init__(self, channel: str = DEFAULT_GROUP, port: int = DEFAULT_PORT, fd: bool = True,
                 receive_own_messages: bool = False, receive_buffer: int = RCVBUF,
                 **kwargs: Any) -> None:
        group = ipaddress.IPv4Address(channel)
        if not group.is_multicast:
            raise can.CanInitializationError(f"udp_loopback: {channel} is not an IPv4 multicast group")
        if receive_own_messages:
            raise can.CanInterfaceNotImplementedError("udp_loopback: receive_own_messages")
        self.group, self.port, self._fd = str(group), int(port), fd
        kwargs.pop("bitrate", None)
        kwargs.pop("data_bitrate", None)
        self.channel_info = f"udp multicast {self.group}:{self.port} on loopback"
        self._sock = self._open(int(receive_buffer))
        # Frames go out of a socket of their own, so that its port tells this member's own
        # frames apart when they come back to the group's socket.
        self._tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK))
        self._tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        self._tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self._tx.bind((LOOPBACK, 0))
        self._own = self._tx.getsockname()
        try:
            self._lock_fd = _open_lock(lock_path(self.group, self.port))
        except OSError as exc:
            self._sock.close()
            self._tx.close()
            raise can.CanInitializationError(f"udp_loopback: cannot use the bus's lock: {exc}") from exc
        #: Frames sent without the bus's lock because another member held it too long.
        self.unordered = 0
        self._buf = bytearray(MAX_DATAGRAM)
        self._view = memoryview(self._buf)
        self._ancillary = socket.CMSG_SPACE(_OVFL.size) + socket.CMSG_SPACE(_TIMESPEC.size)
        self._ids: frozenset[int] | None = None
        self._kernel_drops = 0
        self._sent = 0
        #: Datagrams refused (too long, not a python-can record, or not a valid CAN frame) and
        #: their peak rate, on their kernel receive times.
        self.refused = RateCount()
        super().__init__(channel=self.group, **kwargs)

    def _open(self, receive_buffer: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer)
            sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            sock.setblocking(False)
            loop = socket.inet_aton(LOOPBACK)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, loop)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            # Bound to the group, not to any address: datagrams for other groups on this port
            # (Linux delivers those too, IP_MULTICAST_ALL) are not ours.
            sock.bind((self.group, self.port))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                            socket.inet_aton(self.group) + loop)
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(
                f"udp_loopback: cannot join {self.group}:{self.port} on {LOOPBACK}: {exc}") from exc
        return sock

    @property
    def dropped(self) -> int | None:
        """Frames the kernel dropped for this member because it did not read them in time, as
        of the last frame read. The kernel counts the frames its filter drops with them: this
        member's own (subtracted here) and, with id filters, the ids it does not read — so with
        id filters it is None, and the E2E counters count what a node lost of what it reads."""
        return None if self._ids is not None else max(0, self._kernel_drops - self._sent)

    @property
    def rejected(self) -> int:
        """Datagrams refused: too long, not a python-can record, or not a valid CAN frame."""
        return self.refused.count

    @property
    def rejected_peak_per_s(self) -> float:
        """The most datagrams refused within one second."""
        return self.refused.peak_per_s

    def _refuse(self, stamp: float) -> None:
        self.refused.add(stamp)

    @property
    def protocol(self) -> can.CanProtocol:
        return can.CanProtocol.CAN_FD if self._fd else can.CanProtocol.CAN_20

    def fileno(self) -> int:
        return self._sock.fileno()

    def _apply_filters(self, filters: CanFilters | None) -> None:
        """Standard-id filters with the full 11-bit mask become a set, applied in the kernel
        (:func:`bpf_program`) and again before a Message is built; anything else falls back to
        python-can's filtering of the Message. The kernel drops this member's own frames too."""
        self._ids = None
        if filters and all(f.get("can_mask") == 0x7FF and not f.get("extended") for f in filters):
            self._ids = frozenset(int(f["can_id"]) for f in filters)
        try:
            attach_filter(self._sock, bpf_program(self._own[1], self._ids))
        except OSError:
            pass      # no socket filters here: the same checks run in Python

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # The socket never blocks; the wait is select()'s, which keeps a sub-millisecond timeout
        # (a socket timeout is a poll() rounded up to whole milliseconds: a node waiting 0.3 ms
        # for its next tick would wake 1 ms later, and its tick would be late).
        if timeout is None or timeout > 0:
            try:
                readable, _, _ = select.select([self._sock], [], [], timeout)
            except OSError as exc:
                raise can.CanOperationError(f"udp_loopback: receive failed: {exc}") from exc
            if not readable:
                return None, False
        # A datagram that is no frame for this member (refused, filtered out, its own) costs one
        # read: the next one is read at once. Returning None for it would tell the reader "no
        # more frames" (python-can's recv(0) passes the None on), and a reader that takes its
        # frames in batches would leave the rest of the batch in the socket behind each one.
        for _ in range(MAX_SKIPPED):
            try:
                nbytes, ancdata, flags, sender = self._sock.recvmsg_into([self._view], self._ancillary)
            except BlockingIOError:
                return None, False
            except OSError as exc:
                raise can.CanOperationError(f"udp_loopback: receive failed: {exc}") from exc
            stamp = None
            for level, kind, data in ancdata:
                if level != socket.SOL_SOCKET:
                    continue
                if kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(data)
                    stamp = sec + nsec * 1e-9
                elif kind == SO_RXQ_OVFL and len(data) >= _OVFL.size:
                    self._kernel_drops = _OVFL.unpack_from(data)[0]
            if sender == self._own:
                continue
            stamp = stamp or time.time()
            msg = self._unpack(nbytes, flags, stamp)
            if msg is not None:
                # Filtered here when the filters are a set of ids; otherwise python-can filters it.
                return msg, self._ids is not None
        return None, False

    def _unpack(self, nbytes: int, flags: int, stamp: float) -> can.Message | None:
        """The frame in the receive buffer, or None (counted) if it is not one we accept."""
        if flags & _TRUNC or nbytes >= MAX_DATAGRAM:
            self._refuse(stamp)
            return None
        try:
            record = msgpack.unpackb(self._view[:nbytes], raw=False)
            if not isinstance(record, dict) or not _MESSAGE_KEYS.issuperset(record):
                raise ValueError("not a python-can record")
            if self._ids is not None and (record.get("is_extended_id")
                                          or record.get("arbitration_id") not in self._ids):
                return None
            record["timestamp"] = stamp
            msg = can.Message(check=True, **record)
        except (ValueError, TypeError, msgpack.UnpackException):
            self._refuse(stamp)
            return None
        if msg.is_fd and not self._fd:
            return None
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd and not self._fd:
            raise can.CanOperationError("udp_loopback: CAN FD frame on a bus opened with fd=False")
        try:
            data = pack_message(msg)
            locked = self._lock()
            try:
                self._tx.sendto(data, (self.group, self.port))
                self._sent += 1
            finally:
                if locked:
                    fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
        except OSError as exc:
            raise can.CanOperationError(f"udp_loopback: send failed: {exc}") from exc

    def _lock(self) -> bool:
        """Take the bus's send lock, waiting at most :data:`LOCK_WAIT`: a member stopped while
        it holds the lock must not stall the others (the frame then goes out unordered).

        A holder is inside one ``sendto`` (some 10-20 µs, but its own frame's receivers may
        preempt it): the waiter first yields its CPU for at most :data:`LOCK_SPIN`, then sleeps
        in the kernel: a blocking ``flock``, woken the moment the holder unlocks, with a one-shot
        ``ITIMER_REAL`` armed for :data:`LOCK_WAIT` only while it blocks (its ``SIGALRM`` ends
        the wait). A waiter the timer cannot reach (another thread than the main
        one, e.g. ``send_periodic``'s, or a process that uses or blocks ``SIGALRM``) polls every
        :data:`LOCK_POLL` instead. The yield is short because a longer one costs the waiters'
        CPU (a 300 µs spin: 20-30 % of the controller's and the ECU's profile samples); it is
        there because blocking at once makes the bench's ticks later on an idle machine (late
        ticks 14-20 % against 5-11 % with the yield first).
        """
        if _try_lock(self._lock_fd) or _yield_briefly(self._lock_fd):
            return True
        got = _wait_blocking(self._lock_fd) if _alarm_usable() else _wait_polling(self._lock_fd)
        if not got:
            self.unordered += 1
        return got

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()
        self._tx.close()
        os.close(self._lock_fd)

