"""A one-line progress bar on stderr, shown only on a terminal (and not with ``--quiet``)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

BAR_WIDTH = 28


class Progress:
    """Counts steps of a long job and redraws ``[#####    ] 3/9 label  4.2 s`` in place.

    Parameters
    ----------
    total : int
        Number of steps.
    enabled : bool
        Draw at all; :func:`progress_for` decides this from the stream and ``--quiet``.
    stream : text stream
    """

    def __init__(self, total: int, enabled: bool, stream: TextIO | None = None, delay_s: float = 0.0):
        self._total = max(int(total), 1)
        self._done = 0
        self._enabled = enabled
        self._stream = sys.stderr if stream is None else stream
        self._start = time.monotonic()
        self._delay = delay_s
        self._width = 0

    def __call__(self, label: str) -> None:
        """Mark the start of the next step, called ``label``."""
        self._draw(label)
        self._done = min(self._done + 1, self._total)

    def show(self, done: int, total: int, label: str) -> None:
        """Show ``done`` of ``total`` steps (for a job that counts its own steps)."""
        self._done, self._total = int(done), max(int(total), 1)
        self._draw(label)

    def _draw(self, label: str) -> None:
        elapsed = time.monotonic() - self._start
        if not self._enabled or elapsed < self._delay:  # a quick job shows no bar at all
            return
        filled = round(BAR_WIDTH * self._done / self._total)
        line = (f"[{'#' * filled}{' ' * (BAR_WIDTH - filled)}] {self._done}/{self._total} {label}"
                f"  {elapsed:.1f} s")
        self._stream.write("\r" + line.ljust(self._width))
        self._stream.flush()
        self._width = len(line)

    def note(self, message: str) -> None:
        """``message`` on a line of its own on the stream (the bar, if drawn, is cleared first and
        redrawn at the next step)."""
        self.close()
        self._width = 0
        self._stream.write(message + "\n")
        self._stream.flush()

    def close(self) -> None:
        """Clear the bar's line."""
        if self._enabled and self._width:
            self._stream.write("\r" + " " * self._width + "\r")
            self._stream.flush()


def progress_for(total: int, quiet: bool, stream: TextIO | None = None, delay_s: float = 0.0) -> Progress:
    """A :class:`Progress` that draws only when ``stream`` (default stderr) is a terminal,
    and only once ``delay_s`` seconds have passed."""
    stream = sys.stderr if stream is None else stream
    return Progress(total, enabled=not quiet and stream.isatty(), stream=stream, delay_s=delay_s)
