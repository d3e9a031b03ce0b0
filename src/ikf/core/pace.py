"""The pace of long work: its length projected from its progress, refused beyond a limit.

A co-simulation (``ikf cosim``) or a Monte Carlo study (``ikf simulate``) whose
parameters make it run for days should say so at once rather than run silently:
:class:`Pace` watches the work's progress and, once :data:`PROBE_S` of wall time has
passed, projects its whole length from the pace so far: beyond ``limit_s`` it raises
(naming the work, the projection and what to change), beyond :data:`NOTICE_S` it
announces the time to go once.
"""

from __future__ import annotations

import math
import time
from typing import Callable

from ikf.core.errors import IkfError

#: Wall time after which the pace is measured and the work's length projected, s.
PROBE_S = 0.5
#: Work projected to take longer than this is announced (``notice``), s.
NOTICE_S = 60.0
#: The longest work accepted by default (wall clock), s: a day.
MAX_WALL_S = 86400.0


class Pace:
    """Projects work's wall time from its progress; decides once, after :data:`PROBE_S`.

    Parameters
    ----------
    what : str
        The work, as the messages name it (``"1e+05 steps of 0.01 s from 0 s to 1000 s"``).
    limit_s : float or None
        Refuse work projected to take longer, s (None: no limit).
    advice : str
        What to change, ending the refusal (``"use a larger step ..."``).
    notice : callable, optional
        Called once with a one-line message for work projected beyond :data:`NOTICE_S`.
    error : type
        The :class:`~ikf.core.errors.IkfError` raised.
    """

    def __init__(self, what: str, limit_s: float | None, advice: str, notice: Callable[[str], None] | None = None,
                 error: type[IkfError] = IkfError, clock: Callable[[], float] = time.perf_counter):
        self.what, self.limit_s, self.advice, self.notice, self.error = what, limit_s, advice, notice, error
        self.clock = clock
        self.started = clock()
        self.base = None  # (done, time) of the first update: the pace is measured from there
        self.decided = False

    def update(self, done: float, total: float) -> None:
        """``done`` of ``total`` units of work are done (decides once, when enough time has passed).

        The pace is measured from the first call on, so that set-up (imports, compiling,
        instantiating) before it does not count as the work's pace.
        """
        if self.decided:
            return
        now = self.clock()
        if self.base is None:
            self.base = (done, now)
            return
        measured, spent = done - self.base[0], now - self.base[1]
        if spent < PROBE_S or measured <= 0:
            return
        self.decided = True
        elapsed = now - self.started
        projected = elapsed + (total - done) * spent / measured
        if self.limit_s is not None and projected > self.limit_s:
            raise self.error(f"{self.what} would take about {duration(projected)} (from the pace of "
                             f"{duration(spent)} of it), more than the {duration(self.limit_s)} allowed: "
                             f"{self.advice}")
        if self.notice is not None and projected > NOTICE_S:
            self.notice(f"{self.what}: about {duration(projected - elapsed)} to go; Ctrl-C stops it")


def check_floor(what: str, floor_s: float, limit_s: float | None, how: str, advice: str,
                error: type[IkfError] = IkfError) -> None:
    """Refuse before starting work that, even at its fastest (``floor_s``), would exceed ``limit_s``."""
    if limit_s is not None and floor_s > limit_s:
        raise error(f"{what} would take at least {duration(floor_s)} ({how}), more than the "
                    f"{duration(limit_s)} allowed: {advice}")


def duration(seconds: float) -> str:
    """A wall-clock duration in the largest fitting unit: ``40 s``, ``12 min``, ``2.3 h``, ``5.1 days``."""
    if not math.isfinite(seconds):
        return "forever"
    for unit, size in (("year", 365.25 * 86400), ("day", 86400), ("h", 3600), ("min", 60)):
        if seconds >= size:
            number = f"{seconds / size:.3g}"
            return f"{number} {unit}{'s' if unit in ('year', 'day') and number != '1' else ''}"
    return f"{seconds:.2g} s"
