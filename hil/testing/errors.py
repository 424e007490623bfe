"""What a test bench run raises: the bench cannot run as asked, or a run judges nothing."""

from __future__ import annotations


class BenchError(RuntimeError):
    """The bench cannot run as asked; the message says why."""


class NotJudged(BenchError):
    """A run that judges nothing about the ECU: the bench side missed its own deadlines, or the
    machine stalled (its watch was late) too often. In real time :meth:`Bench.run` runs it again."""
