"""The bus log and the recording of a bench run, streamed to disk as the run goes.

* :class:`BusLog`: every frame the runner sends (Tx) or receives (Rx), stamped on one monotonic
  bench time base (``perf_counter`` from the run's start; the log's absolute time is the wall
  clock at that start plus it), so the log is in timestamp order whatever the senders' clocks. A
  received frame is logged at the time its bus received it when the bus stamps it on this
  machine's clock (udp_loopback, SocketCAN: the kernel), else at the time the runner read it.
  During the run a binary frame record (``bus.asc.frames``) flushed every cyclic control period;
  at the end the log, ASC or BLF by the file's suffix, written from it by python-can's
  ``can.Logger`` (:func:`convert_record`). Observers (``observe(fn)``) see each frame with its
  bench time.
* :class:`SignalStream`: the decoded signals per plant tick, held in a short window only (frames
  of a tick arrive within a few ticks of each other) and written to ``signals.csv`` and
  ``signals.mf4`` as the window moves on; the metrics are summed on the way, so memory does not
  grow with the duration.
* :func:`write_bus_mf4`: the bus log as ASAM MDF4 (python-can's MF4Writer on asammdf) with the DBC
  attached, so asammdf / CANape decode it by name, on the same time base.
"""

from __future__ import annotations

import csv
import functools
import struct
import time
from collections.abc import Callable, Iterator
from datetime import datetime
from importlib import resources
from pathlib import Path
from typing import Any

import can
import numpy as np

from hil.bench.recorder import COLUMNS, MESSAGES
from hil.contract.codec import DBC_FILE, Codec
from hil.supervision.supervisor import MODE_ACTIVE

Observer = Callable[[can.Message, float], None]
#: How far back a received frame's own timestamp may lie to be logged at it [s] (the runner reads
#: in batches, :data:`hil.bench.session.RX_BATCH`, and falls behind on a loaded machine).
RX_STAMP_WINDOW = 1.0
#: Recorded columns that are whole numbers (written as integers, missing = empty cell).
INTEGER_COLUMNS = ("tick", "mode", "ecu_state", "ecu_fault")


#: One record of the live frame record (:class:`BusLog`): bench time [s], arbitration id,
#: flags (``FLAGS``), length of what follows (the frame's data, or an event's UTF-8 text), DLC
#: (a remote frame has one and no data).
RECORD = struct.Struct("<dIHHB")
#: The flag bits of a record, in this order: can.Message's booleans, and a text event.
FLAGS = ("is_rx", "is_extended_id", "is_fd", "bitrate_switch", "error_state_indicator",
         "is_remote_frame", "is_error_frame")
EVENT = 1 << len(FLAGS)
#: The record's header: its format and the wall clock at bench time 0 (the epoch of its times).
HEADER = struct.Struct("<8sd")
MAGIC = b"hilrec1\0"
#: The live frame record beside the bus log, while the run goes (removed once converted).
RECORD_SUFFIX = ".frames"


def record_path(log: Path) -> Path:
    """The live frame record of the bus log ``log`` (``bus.asc`` -> ``bus.asc.frames``)."""
    return log.with_name(log.name + RECORD_SUFFIX)


class BusLog:
    """The bus log on the bench time base; every frame logged from the runner's point of view.

    While the run goes each frame is one fixed binary record (:data:`RECORD`, a few hundred
    nanoseconds, against several microseconds to format an ASC line) in ``bus.asc.frames``,
    flushed at every :meth:`flush` (each cyclic control period), so a node that dies loses
    nothing; :meth:`close` writes the log (ASC or BLF by the suffix, python-can's ``can.Logger``)
    from it and removes it. Should the runner itself be killed, the record stays and
    :func:`convert_record` turns it into the log (its header holds the epoch of its times)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.record = record_path(path)
        self.file = open(self.record, "wb")  # noqa: SIM115  (closed in close())
        self.t0 = time.perf_counter()
        self.epoch = time.time()          # wall clock at bench time 0
        self.file.write(HEADER.pack(MAGIC, self.epoch))
        self.file.flush()
        self.frames = 0
        self.first: float | None = None   # bench time of the first frame logged
        self.last = 0.0
        self.observers: list[Observer] = []

    def now(self) -> float:
        """Bench time [s]: monotonic, from the start of the run."""
        return time.perf_counter() - self.t0

    def observe(self, fn: Observer) -> None:
        """Call ``fn(msg, bench_time)`` for every frame logged (fault injection, verdicts)."""
        self.observers.append(fn)

    def log(self, msg: can.Message, is_rx: bool) -> float:
        """Log ``msg`` now; a received frame at the time its bus received it (``msg.timestamp``)
        if that lies within :data:`RX_STAMP_WINDOW` before now on this time base (a bus whose
        timestamps are on another clock is logged at the time it is read). Returns its bench time."""
        t = self.now()
        if is_rx and t - RX_STAMP_WINDOW <= msg.timestamp - self.epoch <= t:
            t = msg.timestamp - self.epoch
        t = max(t, self.last)
        self.last = t
        if self.first is None:
            self.first = t
        msg.timestamp, msg.is_rx = self.epoch + t, is_rx
        data = msg.data
        # one write: a signal (Ctrl-C raises in the runner) cannot fall between header and data
        self.file.write(RECORD.pack(t, msg.arbitration_id, _flags(msg), len(data), msg.dlc) + data)
        self.frames += 1
        for fn in self.observers:
            fn(msg, t)
        return t

    def mark(self, text: str) -> None:
        """An event line in the log (a fault's edge), now on the bench time base."""
        raw = text.encode()
        self.file.write(RECORD.pack(max(self.now(), self.last), 0, EVENT, len(raw), 0) + raw)

    def flush(self) -> None:
        self.file.flush()

    def close(self) -> None:
        """Write the bus log from the record, then remove the record."""
        self.file.close()
        convert_record(self.record, self.path)
        self.record.unlink()


def _flags(msg: can.Message) -> int:
    return (msg.is_rx | msg.is_extended_id << 1 | msg.is_fd << 2 | msg.bitrate_switch << 3
            | msg.error_state_indicator << 4 | msg.is_remote_frame << 5 | msg.is_error_frame << 6)


@functools.cache
def _booleans(flags: int) -> dict[str, bool]:
    """can.Message's booleans of a record's ``flags``."""
    return {f: bool(flags >> i & 1) for i, f in enumerate(FLAGS)}


def read_record(path: Path) -> Iterator[can.Message | tuple[str, float]]:
    """The frames (``can.Message``, timestamps on the wall clock) and events (text, timestamp)
    of a frame record, in the order they were logged; a record cut short (the runner killed
    mid-write) ends at its last whole entry."""
    with open(path, "rb") as fh:       # entry by entry: memory does not grow with the run
        head = fh.read(HEADER.size)
        if len(head) < HEADER.size:    # killed before its first flush: no frame
            return
        magic, epoch = HEADER.unpack(head)
        if magic != MAGIC:
            raise ValueError(f"{path}: not a frame record of hil run")
        while len(entry := fh.read(RECORD.size)) == RECORD.size:
            t, arb_id, flags, n, dlc = RECORD.unpack(entry)
            body = fh.read(n)
            if len(body) < n:
                return
            if flags & EVENT:
                yield body.decode(errors="replace"), epoch + t
            else:
                yield can.Message(timestamp=epoch + t, arbitration_id=arb_id, data=body, dlc=dlc,
                                  check=False, **_booleans(flags))


def convert_record(record: Path, log: Path) -> int:
    """Write the bus log ``log`` (any format ``can.Logger`` writes) from the frame ``record``;
    returns the frames written."""
    n = 0
    with can.Logger(str(log)) as writer:
        event = getattr(writer, "log_event", None)
        for item in read_record(record):
            if isinstance(item, can.Message):
                writer.on_message_received(item)
                n += 1
            elif event is not None:
                event(*item)
    return n


def _integer_cell(v: float) -> str:
    return str(int(v))


def _units(codec: Codec) -> dict[str, str]:
    units = {"t": "s", "tick": ""}
    for (msg, sig), col in COLUMNS.items():
        units[col] = codec.message(msg).get_signal_by_name(sig).unit or ""
    return units


#: The signals' live record beside ``signals.csv`` while the run goes (removed once written).
ROWS_SUFFIX = ".rows"


class SignalStream:
    """Signals per plant tick: a window of ``3 * chunk`` ticks in memory, the rest on disk.

    While the run goes the window's rows leave it as raw float64 (``signals.csv.rows``, one row
    of ``columns`` per tick from tick 0, flushed with each chunk): formatting them (``repr`` of
    every cell, asammdf's blocks) cost the runner 16-36 ms per 1 000 ticks, in the loop.
    :meth:`close` writes ``signals.csv`` and ``signals.mf4`` from it, chunk by chunk, and removes
    it; the metrics are summed as the rows leave the window."""

    def __init__(self, folder: Path, n_ticks: int, tick: float, codec: Codec, epoch: float,
                 chunk: int = 1000) -> None:
        self.n_ticks, self.tick, self.chunk = n_ticks, tick, chunk
        self.columns = list(COLUMNS.values())
        self.units = _units(codec)
        self.by_message: dict[str, list[tuple[str, int]]] = {m: [] for m in MESSAGES}
        for (msg, sig), col in COLUMNS.items():
            self.by_message[msg].append((sig, self.columns.index(col)))
        self.window = np.full((3 * chunk, len(self.columns)), np.nan)
        self.base = 0                # tick of the window's first row
        self.written = 0             # ticks written to disk
        self.too_late = 0            # frames of a tick already written (dropped)
        self.last_plant_tick = -1
        self.ticks_recorded = 0
        self._sum_ys2 = self._sum_yr2 = 0.0
        self._active = 0
        self._col = {c: i for i, c in enumerate(self.columns)}
        self.csv_path, self.mf4_path = folder / "signals.csv", folder / "signals.mf4"
        self.rows_path = self.csv_path.with_name(self.csv_path.name + ROWS_SUFFIX)
        self.rows_file = open(self.rows_path, "wb")  # noqa: SIM115  (closed in close())
        self.epoch = epoch

    def _head(self, col: str) -> str:
        unit = self.units[col]
        return f"{col} [{unit}]" if unit else col

    def add(self, name: str, values: dict[str, Any]) -> None:
        cols = self.by_message.get(name)
        if cols is None:
            return
        k = int(values["TICK"])
        if not 0 <= k < self.n_ticks:
            return
        if k < self.base:
            self.too_late += 1
            return
        while k >= self.base + self.window.shape[0]:
            self._write(self.chunk)
        row = self.window[k - self.base]
        for sig, i in cols:
            row[i] = float(values[sig])
        if name == "PLANT_STATE":
            self.last_plant_tick = max(self.last_plant_tick, k)

    def _write(self, n: int) -> None:
        """Write the window's first ``n`` rows and slide it on by ``n`` ticks."""
        n = min(n, self.n_ticks - self.base)
        if n <= 0:
            return
        rows = self.window[:n]
        c = self._col
        got = ~np.isnan(rows[:, c["ys"]])
        self.ticks_recorded += int(np.count_nonzero(got))
        self._sum_ys2 += float(np.sum(rows[got, c["ys"]] ** 2))
        self._sum_yr2 += float(np.sum(rows[got, c["yr"]] ** 2))
        self._active += int(np.count_nonzero(rows[:, c["mode"]] == MODE_ACTIVE))
        rows.astype("<f8").tofile(self.rows_file)
        self.rows_file.flush()
        self.window = np.roll(self.window, -n, axis=0)
        self.window[-n:] = np.nan
        self.base += n
        self.written += n

    def _write_csv(self, rows_out: Any, ticks: np.ndarray, rows: np.ndarray) -> None:
        # column by column (one comprehension per column, not a generator per cell), in the
        # cells csv would write: repr of a float, str of an integer, "" for a missing value
        cells = [[repr(k * self.tick) for k in ticks.tolist()], [str(k) for k in ticks.tolist()]]
        for col, values in zip(self.columns, rows.T.tolist(), strict=True):
            fmt = _integer_cell if col in INTEGER_COLUMNS else repr
            cells.append(["" if v != v else fmt(v) for v in values])
        rows_out.writerows(zip(*cells, strict=True))

    def _append_mf4(self, mdf: Any, group: int | None, t: np.ndarray, rows: np.ndarray) -> int:
        """Append ``rows`` at times ``t`` to ``mdf``'s signal group (made on the first call);
        returns the group's index."""
        from asammdf import Signal

        missing = np.isnan(rows)
        cols = []
        for i, col in enumerate(self.columns):
            v = rows[:, i]
            if col in INTEGER_COLUMNS:
                v = np.where(missing[:, i], 0, v).astype(np.int64)
            cols.append((col, v, missing[:, i]))
        if group is None:
            mdf.append([Signal(v, t, name=col, unit=self.units[col], invalidation_bits=bad)
                        for col, v, bad in cols], comment="hil run: signals per plant tick")
            return len(mdf.groups) - 1
        mdf.extend(group, [(t, None), *((v, bad) for _, v, bad in cols)])
        return group

    def close(self) -> None:
        """Take what is left out of the window, then write ``signals.csv`` and ``signals.mf4``
        from the rows, ``chunk`` ticks at a time, and remove them."""
        from asammdf import MDF

        while self.base < self.n_ticks and (self.base <= self.last_plant_tick
                                            or np.any(~np.isnan(self.window))):
            self._write(self.chunk)
        self.rows_file.close()
        width = len(self.columns)
        mdf = MDF(version="4.10")
        mdf.header.start_time = datetime.fromtimestamp(self.epoch)
        group = None
        try:
            with open(self.csv_path, "w", newline="") as out, open(self.rows_path, "rb") as src:
                rows_out = csv.writer(out)
                rows_out.writerow([self._head(c) for c in ("t", "tick", *self.columns)])
                base = 0
                while (rows := np.fromfile(src, dtype="<f8", count=self.chunk * width)).size:
                    rows = rows.reshape(-1, width)
                    ticks = np.arange(base, base + len(rows))
                    self._write_csv(rows_out, ticks, rows)
                    group = self._append_mf4(mdf, group, ticks * self.tick, rows)
                    base += len(rows)
            if group is not None:
                mdf.save(self.mf4_path, overwrite=True)
        finally:
            mdf.close()
        self.rows_path.unlink()

    def metrics(self) -> dict[str, Any]:
        n = self.ticks_recorded
        return {"rms_body_m": float(np.sqrt(self._sum_ys2 / n)) if n else None,
                "rms_wheel_m": float(np.sqrt(self._sum_yr2 / n)) if n else None,
                "ticks_recorded": n, "valve_active_s": self._active * self.tick}


def read_signals(path: Path) -> dict[str, np.ndarray]:
    """``signals.csv`` back as columns (names without their units), missing values as NaN."""
    with open(path, newline="") as fh:
        names = [h.split(" [")[0] for h in next(csv.reader(fh))]
        empty = not fh.readline()   # not a single tick recorded (numpy would warn)
    # loadtxt, not genfromtxt: genfromtxt holds every field as a Python object (a 300 s run's
    # file took the runner from 250 to 740 MB), loadtxt parses in C (+30 MB, 0.9 s).
    data = (np.empty((0, len(names))) if empty
            else np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2,
                            converters=lambda cell: float(cell) if cell else np.nan))
    return {name: data[:, i] for i, name in enumerate(names)}


def write_bus_mf4(log: Path, out: Path, first: float, epoch: float,
                  progress: Callable[[int], None] | None = None) -> int:
    """Convert the bus log to MF4 with the DBC attached; returns the frames written.

    python-can's MF4Writer puts its own start (the wall clock when it opens) at time zero and
    stores ``msg.timestamp`` minus it. The frames are given to it as that start plus their bench
    time (the log's first frame is at bench time ``first``), so the file's time axis is the
    bench's: taken just before the writer opens, the offset is the writer's opening, microseconds.
    The file's start time is then set to the bench's time zero (``epoch``, wall clock) with
    asammdf, so absolute times are right too.
    """
    from asammdf import MDF
    from can.io.mf4 import MF4Writer

    with resources.as_file(resources.files("hil.contract").joinpath(DBC_FILE)) as dbc:
        start = time.time()
        writer = MF4Writer(str(out), database=str(dbc))
        n, t_first = 0, None
        try:
            for msg in can.LogReader(str(log)):
                t_first = msg.timestamp if t_first is None else t_first
                msg.timestamp = start + first + (msg.timestamp - t_first)
                writer.on_message_received(msg)
                n += 1
                if progress is not None and n % 10000 == 0:
                    progress(n)
        finally:
            writer.stop()
    with MDF(str(out)) as mdf:
        mdf.header.start_time = datetime.fromtimestamp(epoch)
        mdf.save(str(out), overwrite=True)
    return n
