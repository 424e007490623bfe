"""``inprocess``: a python-can bus between the nodes of one process (the single-process bench).

Every :class:`InProcessBus` opened on the same channel hears every frame the others send, in one
global order (the order of the ``send`` calls, taken under one lock per channel), never its own
(unless ``receive_own_messages``). Delivery is immediate: a frame sent is in every peer's queue
when ``send`` returns, so a driver that steps the nodes in turn sees a bus with zero latency.
Registered as python-can interface ``inprocess`` (``can.Bus(interface="inprocess",
channel="bench")``, ``--bus inprocess:bench``); useful within one process only.

The timestamp a frame is sent with is kept (the sender's clock, virtual time on a virtual clock);
a frame without one (0) gets ``time.time()``. Each peer receives its own copy.
"""

from __future__ import annotations

import copy
import threading
import time
from collections import deque
from typing import Any, ClassVar

import can


class InProcessBus(can.BusABC):
    """One node's end of an in-process channel."""

    _channels: ClassVar[dict[str, list[InProcessBus]]] = {}
    _lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, channel: Any = "default", receive_own_messages: bool = False,
                 can_filters: can.typechecking.CanFilters | None = None, **kwargs: Any) -> None:
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self.channel_info = f"in-process channel {channel!r}"
        self._channel = str(channel)
        self._own = receive_own_messages
        self._queue: deque[can.Message] = deque()
        self._arrived = threading.Condition()
        with self._lock:
            self._channels.setdefault(self._channel, []).append(self)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        stamp = msg.timestamp or time.time()
        with self._lock:
            peers = self._channels.get(self._channel)
            if peers is None or self not in peers:
                raise can.CanOperationError(f"{self.channel_info}: bus is shut down")
            for peer in peers:
                if peer is not self or self._own:
                    peer._put(copy.copy(msg), stamp)

    def _put(self, msg: can.Message, stamp: float) -> None:
        msg.timestamp, msg.channel = stamp, self._channel
        with self._arrived:
            self._queue.append(msg)
            self._arrived.notify()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # Filtered here, so that a frame nobody wants never ends a zero-timeout read early.
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._arrived:
            while True:
                while self._queue:
                    msg = self._queue.popleft()
                    if self._matches_filters(msg):
                        return msg, True
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None, True
                self._arrived.wait(left)

    def shutdown(self) -> None:
        with self._lock:
            peers = self._channels.get(self._channel, [])
            if self in peers:
                peers.remove(self)
            if not peers:
                self._channels.pop(self._channel, None)
        super().shutdown()
