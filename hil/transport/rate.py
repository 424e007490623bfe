"""Events counted with their times: the total and the peak rate (the most in any one second)."""

from __future__ import annotations

#: The peak is taken over a window of this many seconds, slid in steps of one :data:`BINS`-th.
WINDOW = 1.0
BINS = 10


class RateCount:
    """A count of events and its peak: the most events within ``WINDOW`` seconds, slid in steps of
    ``WINDOW / BINS`` (a burst straddling two steps is counted whole; at most one step's events
    are left out of the peak). Times are any clock's seconds, non-decreasing (an earlier one counts
    at the latest step seen). Costs a few additions per :meth:`add`."""

    __slots__ = ("count", "peak", "_bins", "_step", "_at", "_sum")

    def __init__(self) -> None:
        self.count = 0
        self.peak = 0             #: the most events within one WINDOW
        self._bins = [0] * BINS
        self._step = WINDOW / BINS
        self._at: int | None = None     # the step of the latest event
        self._sum = 0                   # events within the window ending at that step

    def add(self, t: float, n: int = 1) -> None:
        """``n`` events at time ``t``."""
        if n <= 0:
            return
        k = int(t // self._step)
        if self._at is None:
            self._at = k
        elif k > self._at:
            for j in range(self._at + 1, min(k, self._at + BINS) + 1):
                self._sum -= self._bins[j % BINS]
                self._bins[j % BINS] = 0
            self._at = k
        self._bins[self._at % BINS] += n
        self._sum += n
        self.count += n
        if self._sum > self.peak:
            self.peak = self._sum

    @property
    def peak_per_s(self) -> float:
        """The peak as a rate [1/s]."""
        return self.peak / WINDOW

    def as_dict(self) -> dict[str, float | int]:
        return {"count": self.count, "peak_per_s": self.peak_per_s}
