"""The grader's progress display: a bar on a terminal, one plain line per submission elsewhere.

On a terminal the last line is redrawn in place (``[####......]  37/120  1.2/s  about 1m09s left``)
and only submissions that did not end ``ok`` are printed above it; in a log file or a pipe every
submission gets one line, so nothing relies on carriage returns.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

from ..exercises.plaintext import quote
from .report import Graded

WIDTH = 24


def duration(seconds: float) -> str:
    """``42s``, ``3m05s`` or ``2h07m``: a time left at the precision a person reads it."""
    s = int(round(max(0.0, seconds)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def line(result: Graded) -> str:
    """The one-line summary of a graded submission."""
    return (f"{quote(result.submission, 500)}: {result.exercise or '-'} {result.total}/{result.max} {result.status} "
            f"({result.seconds:.1f} s)")


class Progress:
    """Counts finished submissions and shows the count, the rate and the estimated time left.

    Parameters
    ----------
    total : number of submissions in the run
    stream : where to write (default ``sys.stdout``)
    tty : draw a bar (default: whether ``stream`` is a terminal)
    clock : seconds since an arbitrary origin (``time.monotonic``; a fake one in tests)
    """

    def __init__(self, total: int, stream: TextIO | None = None, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.total, self.done = total, 0
        self.stream = stream if stream is not None else sys.stdout
        self.tty = bool(self.stream.isatty()) if tty is None else tty
        self.clock = clock
        self.t0 = clock()
        self._drawn = False

    def status(self) -> str:
        """The bar's text: count, rate and time left (the rate once one submission has finished)."""
        filled = WIDTH * self.done // max(1, self.total)
        text = f"[{'#' * filled}{'.' * (WIDTH - filled)}] {self.done}/{self.total}"
        elapsed = self.clock() - self.t0
        if self.done and elapsed > 0:
            rate = self.done / elapsed
            text += f"  {rate:.2f}/s  about {duration((self.total - self.done) / rate)} left"
        return text

    def update(self, result: Graded) -> None:
        """One more submission finished."""
        self.done += 1
        if not self.tty:
            print(line(result), file=self.stream, flush=True)
            return
        if result.status != "ok":
            self._clear()
            print(line(result), file=self.stream)
        self._draw()

    def _clear(self) -> None:
        if self._drawn:
            self.stream.write("\r\033[K")
            self._drawn = False

    def _draw(self) -> None:
        self.stream.write("\r\033[K" + self.status())
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        """End the bar's line (a terminal) so the next output starts on a fresh line."""
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
