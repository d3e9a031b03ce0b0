"""The log: what a run of the rig records, simulated or measured.

The same columns as a recorded experiment: time, odometry velocity, IR voltage and,
where known, the reference position from the encoder. A simulated log also carries the
true variance of each reading's distance noise (for the oracle filter). Arrays have a
leading time axis; a Monte Carlo batch adds a trailing run axis ``(T, B)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ikf.core.errors import LogError


def _column(name: str, value, shape, allow_nan: bool) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != shape:
        raise LogError(f"column {name!r} has shape {array.shape}, expected {shape}")
    bad = ~np.isfinite(array) if not allow_nan else np.isinf(array)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise LogError(f"column {name!r} has a non-finite value {float(array[tuple(np.argwhere(bad)[0])])!r}",
                       row=row, column=name)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Log:
    """One run (arrays of shape ``(T,)``) or a batch of runs (``(T, B)``) of the rig.

    Attributes
    ----------
    time_s : ndarray, shape (T,)
        Strictly increasing sample times, s.
    v_odo_mps : ndarray, shape (T,) or (T, B)
        Odometry velocity, m/s.
    voltage_v : ndarray, same shape
        IR sensor reading, V. NaN marks a dropped sample: a missed observation.
    x_ref_m : ndarray, same shape, optional
        Reference position (encoder on the toothed rail), m: the ground truth. NaN marks a step
        without one (a reference that dropped out): the figures leave it out.
    r_true_m2 : ndarray, same shape, optional
        True variance of each reading's distance noise, m^2 (simulation only).
    notes : tuple of str
        What reading its file did that a user should hear of (rows skipped, a clock unwrapped),
        one line each: :func:`ikf.estimation.study.check_log` gives them as warnings.
    """

    time_s: np.ndarray
    v_odo_mps: np.ndarray
    voltage_v: np.ndarray
    x_ref_m: np.ndarray | None = None
    r_true_m2: np.ndarray | None = None
    notes: tuple[str, ...] = ()

    def __post_init__(self):
        time = np.asarray(self.time_s, dtype=float)
        if time.ndim != 1 or time.size < 2:
            raise LogError(f"a log needs at least 2 samples in time, got shape {time.shape}")
        time = _column("time", time, time.shape, allow_nan=False)
        steps = np.diff(time)
        if (steps <= 0).any():
            k = int(np.argmax(steps <= 0)) + 1
            kind = "duplicate" if steps[k - 1] == 0 else "decreasing"
            why = ("two rows at one time with different values: a clock coarser than the logging rate? log a finer "
                   "time (micros())" if kind == "duplicate" else
                   "the clock went back (the logger restarted, a board reset?): split the log there")
            raise LogError(f"time must increase strictly, but {float(time[k])!r} s ({kind}) follows "
                           f"{float(time[k - 1])!r} s; {why}", row=k, column="time")
        v_odo = np.asarray(self.v_odo_mps, dtype=float)
        if v_odo.ndim not in (1, 2) or v_odo.shape[0] != time.size:
            raise LogError(f"odometry velocity has shape {v_odo.shape}, expected ({time.size},) or ({time.size}, B)")
        shape = v_odo.shape
        object.__setattr__(self, "time_s", time)
        object.__setattr__(self, "v_odo_mps", _column("velocity", v_odo, shape, allow_nan=False))
        object.__setattr__(self, "voltage_v", _column("voltage", self.voltage_v, shape, allow_nan=True))
        if self.x_ref_m is not None:  # NaN: a step without a reference, left out of the figures
            truth = _column("truth", self.x_ref_m, shape, allow_nan=True)
            if not np.isfinite(truth).any(axis=0).all():
                raise LogError("no row has a value: leave out --truth to run the filters without it",
                               column="truth")
            object.__setattr__(self, "x_ref_m", truth)
        if self.r_true_m2 is not None:
            object.__setattr__(self, "r_true_m2", _column("true noise variance", self.r_true_m2, shape,
                                                          allow_nan=True))

    @property
    def n_steps(self) -> int:
        """Number of samples T."""
        return self.time_s.size

    @property
    def n_runs(self) -> int | None:
        """B for a batch, None for a single run."""
        return None if self.v_odo_mps.ndim == 1 else self.v_odo_mps.shape[1]

    def run(self, index: int) -> "Log":
        """One run of a batch as a single-run log."""
        if self.n_runs is None:
            raise LogError("run() needs a batch log")
        pick = lambda a: None if a is None else a[:, index]  # noqa: E731
        return Log(self.time_s, self.v_odo_mps[:, index], self.voltage_v[:, index],
                   pick(self.x_ref_m), pick(self.r_true_m2), self.notes)


#: Beyond these a log's numbers are almost surely cm/s and ms: a cart on a lab rail moves
#: far slower, and a range sensor of this kind is sampled far more often.
MAX_PLAUSIBLE_SPEED_MPS = 10.0
MAX_PLAUSIBLE_STEP_S = 1.0
#: A time step this many times the median (and over :data:`MAX_PLAUSIBLE_STEP_S`) is a break
#: in the log (two recordings joined, a clock reset): dead reckoning across it would carry
#: one velocity sample over the whole gap.
MAX_GAP_STEPS = 100
#: The units a log's time may be in (``--time-unit``), with their size in s.
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
#: The units a time step too large for seconds may be in, smallest first: (name, --time-unit, size in s).
TIME_UNIT_NAMES = tuple((name, unit, TIME_UNITS[unit])
                        for name, unit in (("milliseconds", "ms"), ("microseconds", "us"), ("nanoseconds", "ns")))


def plausible_time_unit(step: float) -> tuple[str, str, float]:
    """``(name, --time-unit, size in s)`` of the smallest unit in which a median time step
    ``step`` too large for seconds is plausible (nanoseconds, the last, if none is)."""
    return next((unit for unit in TIME_UNIT_NAMES if step * unit[2] <= MAX_PLAUSIBLE_STEP_S), TIME_UNIT_NAMES[-1])


def check_motion_units(log: Log, clocked: bool = False) -> None:
    """Refuse velocities and time steps whose size says they are not in m/s and s.

    The counterpart of :func:`ikf.models.calibration.check_units` for distance and
    voltage; raises :class:`LogError` naming the row and column. ``clocked``: the time was
    logged as times of day or dates (seconds already, so a large step is a slow logger,
    not another unit).
    """
    speed = np.abs(log.v_odo_mps).max(axis=-1) if log.v_odo_mps.ndim == 2 else np.abs(log.v_odo_mps)
    k = int(np.argmax(speed))
    if speed[k] > MAX_PLAUSIBLE_SPEED_MPS:
        raise LogError(f"velocity {float(speed[k]):g} looks like cm/s or mm/s: ikf expects m/s "
                       f"(at most {MAX_PLAUSIBLE_SPEED_MPS:g} m/s): give --velocity-scale 0.01 for cm/s, 0.001 for "
                       "mm/s, pi*D/60 for a wheel's rpm of diameter D m (--trust-units accepts it as m/s)", row=k,
                       column="velocity")
    step = float(np.median(np.diff(log.time_s)))
    if step > MAX_PLAUSIBLE_STEP_S and clocked:
        raise LogError(f"time steps of {step:g} s (median) between its times of day: a logger this slow (over "
                       f"{MAX_PLAUSIBLE_STEP_S:g} s a row) leaves dead reckoning alone between readings "
                       "(--trust-units accepts them)", row=1, column="time")
    if step > MAX_PLAUSIBLE_STEP_S:
        # the unit that makes the step plausible (a ROS export's nanoseconds, micros(), millis())
        unit, option, _ = plausible_time_unit(step)
        raise LogError(f"time steps of {step:g} (median) look like {unit}: ikf expects s "
                       f"(at most {MAX_PLAUSIBLE_STEP_S:g} s): give --time-unit {option} (--trust-units "
                       "accepts them as seconds)", row=1, column="time")
    steps = np.diff(log.time_s)
    k = int(np.argmax(steps))
    if steps[k] > max(MAX_GAP_STEPS * step, MAX_PLAUSIBLE_STEP_S):
        raise LogError(f"a gap of {float(steps[k]):g} s in time after {float(log.time_s[k]):g} s, {steps[k] / step:.0f} "
                       f"times the median step ({step:g} s): a break in the log (recordings joined?) that dead "
                       "reckoning cannot bridge; split the log there (--trust-units accepts it)", row=k + 1,
                       column="time")
