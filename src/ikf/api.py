"""The Python API: what an analysis script needs, as functions and result objects.

Every ``ikf`` command is a thin layer over one of these functions, so a script gets
exactly the numbers the command prints::

    import ikf

    model = ikf.load_model()                      # built-in sensor; or ikf.load_model("my.json")
    gains = ikf.gain_table(model)                 # steady-state gain per voltage bin
    study = ikf.simulate(model, runs=50, seed=1)  # the paper's Monte Carlo study
    print(gains.to_pandas())                      # like python-control's TimeResponseData

Results are immutable and carry ``to_json()`` (strict JSON-ready dicts, the names of
``--json``) and ``to_pandas()`` (a :class:`pandas.DataFrame`; needs pandas). Inputs are
SI (m, s, V, m^2); errors are :class:`~ikf.core.errors.IkfError` subclasses, which are
also ``ValueError``/``TypeError``.
"""

from __future__ import annotations

from contextlib import contextmanager
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Mapping, NamedTuple

from ikf.core.errors import InputTypeError, InputValueError, ModelError
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve

if TYPE_CHECKING:  # the heavy modules are imported by the functions that need them
    from ikf.cosim.master import CosimResult
    from ikf.cosim.system import System
    from ikf.estimation.steady_state import GainTable
    from ikf.estimation.study import ReplayResult, StudyResult
    from ikf.models.calibration import CalibrationResult
    from ikf.models.log import Log


class SensorModel(NamedTuple):
    """A sensor curve and its voltage-binned noise table (what ``ikf calibrate`` writes).

    Attributes
    ----------
    sensor : SensorCurve
    table : NoiseTable
    path : str or None
        The model file it was read from; ``None`` for the built-in model.
    """

    sensor: SensorCurve
    table: NoiseTable
    path: str | None = None


def load_model(path: str | PathLike | None = None) -> SensorModel:
    """The sensor model in ``path`` (a JSON file from ``ikf calibrate``), or the built-in one.

    The built-in model is Sharp's GP2Y0A02YK0F datasheet curve with the assumed default
    noise table (see the README's assumptions).
    """
    if path is None:
        from ikf.models.defaults import default_noise_table, default_sensor

        return SensorModel(default_sensor(), default_noise_table(), None)
    from ikf.io import check_model_fit, read_model

    sensor, table = read_model(path)
    check_model_fit(path, sensor, table)
    return SensorModel(sensor, table, str(path))


def _model(model: SensorModel | str | PathLike | None) -> SensorModel:
    if model is None or isinstance(model, (str, PathLike)):
        return load_model(model)
    if isinstance(model, SensorModel):
        return model
    raise InputTypeError(f"model must be a SensorModel, a model file path or None, got {type(model).__name__}")


def calibrate(data, *, distance: str | None = None, voltage: str | None = None, distance_unit: str = "m",
              **options) -> CalibrationResult:
    """Calibration samples -> sensor curve and noise table (``ikf calibrate``).

    Parameters
    ----------
    data : path-like or mapping
        A CSV file with the columns named by ``distance`` and ``voltage``; or a mapping
        with arrays under ``"distance"`` (in ``distance_unit``) and ``"voltage"`` (V).
    distance, voltage : str
        Column names in the CSV (required with a file).
    distance_unit : {"m", "cm", "mm"}
        The unit the distances are logged in (``--distance-unit``), converted to m as they
        are read (:func:`ikf.io.distances_in_metres`, which refuses a unit the values
        contradict and names the one they look like).
    **options
        Passed to :func:`ikf.models.calibration.calibrate` (``bins``, ``vmin``, ``vmax``,
        ``min_distance``, ``max_distance`` (m, whatever ``distance_unit``), ``min_count``, ...).

    Returns
    -------
    CalibrationResult
        ``.sensor`` and ``.table`` make a :class:`SensorModel`; save it with
        :func:`save_model`.
    """
    import numpy as np

    from ikf.core.errors import CalibrationError
    from ikf.io import check_units_row, distances_in_metres, first_lines, read_columns
    from ikf.models.calibration import MAX_NOT_POSITIVE_SHARE
    from ikf.models.calibration import calibrate as fit

    if isinstance(data, Mapping):
        return fit(distances_in_metres(data["distance"], distance_unit, CalibrationError), data["voltage"],
                   **options)
    if distance is None or voltage is None:
        raise InputTypeError("calibrate(FILE, distance=COLUMN, voltage=COLUMN): name both columns of the file")
    # Empty cells are dropped readings; so are a few distances <= 0 (a reference's "no target"),
    # named in a note (most of them: calibrate's error).
    samples = read_columns(data, {"distance": distance, "voltage": voltage}, optional=frozenset({"distance", "voltage"}))
    not_positive = samples.values["distance"] <= 0
    if 0 < not_positive.sum() <= MAX_NOT_POSITIVE_SHARE * np.isfinite(samples.values["distance"]).sum():
        samples = samples._replace(notes=samples.notes + (
            f"{data}: dropped {int(not_positive.sum())} rows whose distance is <= 0 (a reference that lost the "
            f"target?): line {first_lines(samples.lines[not_positive])}",))
    check_units_row(data, samples, {"distance": distance}, {"distance": distance_unit}, CalibrationError)
    options.setdefault("name", f"calibrated from {data}")
    options.setdefault("source", f"calibration of {data}")
    try:
        metres = distances_in_metres(samples.values["distance"], distance_unit, CalibrationError)
        found = fit(metres, samples.values["voltage"], **options)
        return found._replace(notes=samples.notes + found.notes)
    except CalibrationError as exc:  # about the samples as a whole: name the file they came from
        raise CalibrationError(f"{data}: {exc}") from None


def save_model(path: str | PathLike, model, extra: dict | None = None) -> Path:
    """Write a sensor model (a :class:`SensorModel` or a calibration result) as JSON, atomically."""
    from ikf.io import atomic_write_text, model_to_json

    return atomic_write_text(path, model_to_json(model.sensor, model.table, extra))


def simulate(model: SensorModel | str | None = None, *, runs: int = 200, seed: int = 0,
             q_m2: float | None = None, r_m2: float | None = None, scenario: str = "paper",
             gate: float | None = None, noise_scale: float = 1.0, update: str | None = None,
             progress=None, tune: bool = False, error_model: str = "random-walk") -> StudyResult:
    """The paper's scenario (or the robot's) as a Monte Carlo study (``ikf simulate``).

    Parameters
    ----------
    model : SensorModel, path or None
        The simulated sensor and the filters' noise table (default: built-in).
    runs, seed : int
        Monte Carlo runs and root seed.
    q_m2, r_m2 : float, optional
        Process noise per step and the conventional filter's constant R, m^2 (defaults:
        the odometry model's error growth and the table's pooled variance).
    scenario : {"paper", "robot"}
        The paper's rail cart, or a robot on a commanded velocity with scale error, lag,
        fold-back visits, spikes, dropouts and ADC quantisation.
    gate : float, optional
        The innovation gate's chi-square threshold (0: off; default: the filters' default).
    noise_scale : float
        Scales the sensor's voltage noise (the table's std) for the simulation and the filters.
    update : {"distance", "voltage"}, optional
        ``--update``: the proposed filter's update, on the distance inverted from the reading
        (the paper's) or in the sensor's own units (default: ``DEFAULT_UPDATE`` of
        :mod:`ikf.core.kalman`).
    progress : callable, optional
        ``progress(done, total)`` after each chunk of runs.
    tune : bool
        ``--tune``: fit the process model on the first runs as ``ikf tune`` does (no truth)
        and run every filter with it (see :class:`~ikf.estimation.study.StudyConfig`).
    error_model : {"random-walk", "scale", "bias"}
        Every filter's error model.

    Returns
    -------
    StudyResult
    """
    from ikf.core.kalman import DEFAULT_GATE
    from ikf.core.scenarios import PaperScenario, RobotScenario
    from ikf.estimation.study import StudyConfig, run_study
    from ikf.estimation.tuning import check_std_scale, scaled_table
    from ikf.models.rig import RigParams

    scenarios = {"paper": PaperScenario, "robot": RobotScenario}
    if scenario not in scenarios:
        raise InputValueError(f"scenario must be one of {', '.join(scenarios)}, got {scenario!r}")
    m = _model(model)
    check_std_scale(m.table, noise_scale, "noise_scale (--noise-scale)")
    table = scaled_table(m.table, noise_scale ** 2)
    config = StudyConfig(RigParams(m.sensor, table), scenario=scenarios[scenario](), runs=runs, seed=seed, q_m2=q_m2,
                         r_conventional_m2=r_m2, gate=DEFAULT_GATE if gate is None else gate,
                         update=update, tune=tune, error_model=error_model)
    return run_study(config, progress=progress)


def read_log(path: str | PathLike, *, time: str, velocity: str, voltage: str, truth: str | None = None,
             velocity_scale: float = 1.0, check_units: bool = True, truth_unit: str = "m",
             time_unit: str = "s") -> Log:
    """A recorded experiment from a CSV, by the names of its columns (SI units).

    ``velocity_scale`` multiplies the velocity column (``--velocity-scale``: -1 for a
    velocity that points the wrong way, 0.01 for cm/s); ``check_units=False`` accepts
    values that look like the wrong unit (``--trust-units``). ``truth_unit`` (``--truth-unit``:
    ``"m"``, ``"cm"`` or ``"mm"``) is the unit the truth column is logged in, converted to m as
    it is read (as :func:`calibrate`'s ``distance_unit``; a unit the values contradict is refused).
    ``time_unit`` (``--time-unit``: ``"s"``, ``"ms"``, ``"us"``, ``"ns"``) is the unit of the time
    column (a time of day or an ISO-8601 date and time is read as seconds whatever it says). Rows
    the reader skipped and a clock it unwrapped are in the log's ``notes``
    (:func:`ikf.io.read_log`), which :func:`replay` and :func:`tune` give as warnings.
    """
    from ikf.io import read_log as read

    # the scale first: a log in cm/s with --velocity-scale 0.01 is in m/s when its units are checked
    return read(path, time=time, velocity=velocity, voltage=voltage, truth=truth, check_units=check_units,
                velocity_scale=velocity_scale, truth_unit=truth_unit, time_unit=time_unit)


def check_travel(log, far_m: float, *, check_units: bool = True, where: str | None = None) -> None:
    """Refuse a velocity whose dead reckoning travels over ten times the sensors' range ``far_m`` (m).

    A position, an encoder count or a cumulative distance given as the velocity has plausible
    values in m/s, so no units check sees it; its integral does
    (:func:`ikf.estimation.study.check_travel`). The one check of :func:`replay`,
    :func:`replay_fused`, :func:`tune`, :func:`tune_fused` and :func:`report` (``ikf run``,
    ``ikf tune`` and ``ikf report --log``); ``check_units=False`` (``--trust-units``) accepts the
    log. ``where`` names the file and column in the message.

    Raises
    ------
    LogError
    """
    from ikf.core.errors import LogError
    from ikf.estimation.study import check_travel as check

    if not check_units:
        return
    try:
        check(log, far_m)
    except LogError as exc:
        raise LogError(exc.message, where=where) from None


@contextmanager
def _naming(path):
    """Name the log's file (``path``; None: none) in a :class:`LogError` about the log as a whole."""
    from ikf.core.errors import LogError

    try:
        yield
    except LogError as exc:
        if path is None or exc.where is not None:
            raise
        raise LogError(str(exc), where=str(path)) from None


def _log_file(log, far_m: float, check_units: bool, columns: dict):
    """``(log, path)``: a one-sensor :class:`~ikf.models.log.Log`, read from its file ``log`` by
    ``columns`` (``path`` then names it, else None), its travel checked (:func:`check_travel`)."""
    from ikf.models.log import Log

    if isinstance(log, Log):
        if columns:
            raise InputTypeError(f"column names ({', '.join(sorted(columns))}) go with a file, not with a Log")
        check_travel(log, far_m, check_units=check_units)
        return log, None
    path = log
    log = read_log(path, **columns, check_units=check_units)
    check_travel(log, far_m, check_units=check_units, where=f"{path}: column {columns.get('velocity')!r}")
    return log, path


def replay(log, model: SensorModel | str | None = None, *, q_m2: float | None = None, r_m2: float | None = None,
           x0_m: float | None = None, p0_m2: float | None = None, gate: float | None = None,
           q1: float | None = None, tuned: str | PathLike | None = None, error_model: str | None = None,
           drive_lag_s: float | None = None, r_rule: str = "per-bin", update: str | None = None,
           check_units: bool = True, **columns) -> ReplayResult:
    """A recorded log through the conventional and proposed filters (``ikf run``).

    Parameters
    ----------
    log : Log or path-like
        A :class:`~ikf.models.log.Log`, or a CSV file whose columns are named by
        ``time=``, ``velocity=``, ``voltage=`` and optionally ``truth=`` (with
        ``velocity_scale=``, ``truth_unit=`` and ``time_unit=`` as for :func:`read_log`); an error about
        the log as a whole then names the file.
    model : SensorModel, path or None
    q_m2, r_m2, x0_m, p0_m2 : float, optional
        As the options of ``ikf run`` (``--q``, ``--r``, ``--x0``, ``--p0``).
    gate : float, optional
        The innovation gate (0: off; default: the filters' default).
    q1 : float, optional
        The speed term of ``Q = q0 + q1 (v dt)^2`` (``--q1``).
    tuned : path-like, optional
        A fit from ``ikf tune`` (``--tuned``): its q0, q1, R scale, drive lag and, with a
        drift state, the drift's Q.
    error_model : {"random-walk", "scale", "bias"}, optional
        ``--model``: the paper's random-walk error, or with a drift state (a scale error of
        the velocity, or a velocity bias) estimated alongside. Default: the ``tuned`` fit's
        (the model it was fitted for), else the random walk; a different one than the fit's
        is an error.
    drive_lag_s : float, optional
        ``--drive-lag``: the drive follows the logged velocity with this first-order lag, s
        (default: the tuned fit's, else 0).
    r_rule : {"per-bin", "continuous"}
        ``--r-rule``: the proposed filter's R, the paper's per-bin step function or the
        calibration's continuous noise fit.
    update : {"distance", "voltage"}, optional
        ``--update``: the proposed filter's update, on the distance inverted from the reading
        (the paper's) or in the sensor's own units (default: ``DEFAULT_UPDATE`` of
        :mod:`ikf.core.kalman`, with any error model).
    check_units : bool
        ``False`` (``--trust-units``) accepts a log whose velocity and time look like cm/s
        and ms (when read from a file) and a velocity that travels over ten times the
        sensor's range (:func:`check_travel`).

    Returns
    -------
    ReplayResult
    """
    m = _model(model)
    log, path = _log_file(log, m.sensor.distance_span_m[1], check_units, columns)
    with _naming(path):
        return _replay(log, m, q_m2=q_m2, r_m2=r_m2, x0_m=x0_m, p0_m2=p0_m2, gate=gate, q1=q1, tuned=tuned,
                       error_model=error_model, drive_lag_s=drive_lag_s, r_rule=r_rule, update=update)


def _replay(log: Log, m: SensorModel, *, q_m2, r_m2, x0_m, p0_m2, gate, q1, tuned, error_model, drive_lag_s,
            r_rule, update) -> ReplayResult:
    from ikf.core.kalman import DEFAULT_GATE
    from ikf.estimation.study import DEFAULT_Q1
    from ikf.estimation.study import replay as run
    from ikf.estimation.tuning import Tuned, read_tuned, scaled_table

    options = dict(q_m2=q_m2, r_conventional_m2=r_m2, x0_m=x0_m, p0_m2=p0_m2,
                   gate=DEFAULT_GATE if gate is None else gate, error_model=error_model, r_rule=r_rule,
                   update=update)
    if tuned is not None:
        fit = read_tuned(tuned, Tuned)
        if error_model not in (None, fit.error_model):
            raise ModelError(f"{tuned} was fitted for the error model {fit.error_model!r}, not {error_model!r}: "
                             f"leave --model out, or tune again with `ikf tune --model {error_model}`")
        options["error_model"] = fit.error_model
        return run(log, m.sensor, scaled_table(m.table, fit.r_scale), **options, q0_m2=fit.q0_m2, q1=fit.q1,
                   drive_lag_s=fit.drive_lag_s if drive_lag_s is None else drive_lag_s,
                   drift_q_per_s=fit.drift_q_per_s)
    options["error_model"] = error_model or "random-walk"
    return run(log, m.sensor, m.table, **options, q1=DEFAULT_Q1 if q1 is None else q1, drive_lag_s=drive_lag_s or 0.0)


class FusedSensor(NamedTuple):
    """One sensor of a fused replay: its name, its log column, its model and its lag.

    Attributes
    ----------
    name : str
    column : str
        The log's column of its readings (empty cells: no reading).
    model : SensorModel, path or None
        Its model from ``ikf calibrate`` (None: the built-in model).
    lag_s : float
        How long ago the position it reads was, s.
    """

    name: str
    column: str
    model: SensorModel | str | PathLike | None = None
    lag_s: float = 0.0


def replay_fused(log, sensors, *, time: str | None = None, velocity: str | None = None, truth: str | None = None,
                 x0_m: float | None = None, p0_m2: float | None = None, gate: float | None = None,
                 q_m2: float | None = None, q1: float | None = None, velocity_scale: float = 1.0,
                 check_units: bool = True, search: bool = True, error_model: str = "random-walk", tuned=None,
                 lags_given=None, drive_lag_s: float | None = None, r_rule: str = "per-bin", truth_unit: str = "m",
                 time_unit: str = "s"):
    """A log with several range sensors through the fused filters (``ikf run --sensor ...``).

    Parameters
    ----------
    log : path-like or FusedLog
        A CSV file (with ``time=``, ``velocity=`` and optionally ``truth=`` column names;
        an error about the log as a whole then names the file), or a
        :class:`~ikf.estimation.fusion.FusedLog`.
    sensors : sequence of FusedSensor
    x0_m, p0_m2, gate, q_m2, q1 : optional
        As for :func:`replay`.
    velocity_scale, truth_unit, time_unit : optional
        As for :func:`read_log` (a file only).
    check_units : bool
        As for :func:`replay`: ``False`` (``--trust-units``) accepts a velocity and time that
        look like cm/s and ms, and a travel over ten times the farthest sensor's range.
    search : bool
        With a truth, also search the best constant R per sensor.
    error_model : {"random-walk", "scale", "bias"}
        As for :func:`replay`.
    tuned : TunedFused or path-like, optional
        A fit from ``ikf tune --sensor ...``: its q0, q1, each sensor's R scale and lag
        (a lag in ``lags_given``, the sensors given on the command line, wins) and the drive's lag.
    drive_lag_s : float, optional
        The drive follows the logged velocity with this first-order lag, s (default: the
        tuned fit's, else 0); dead reckoning and Q's speed term take the drive's velocity.

    Returns
    -------
    ikf.estimation.fusion.FusedResult
    """
    sensors, channels = _fused_channels(sensors)
    log, path = _fused_log_file(log, sensors, channels, check_units, time=time, velocity=velocity, truth=truth,
                                velocity_scale=velocity_scale, truth_unit=truth_unit, time_unit=time_unit)
    with _naming(path):
        return _replay_fused(log, channels, x0_m=x0_m, p0_m2=p0_m2, gate=gate, q_m2=q_m2, q1=q1, search=search,
                             error_model=error_model, tuned=tuned, lags_given=lags_given, drive_lag_s=drive_lag_s,
                             r_rule=r_rule)


def _fused_channels(sensors):
    """``(sensors, channels)``: the :class:`FusedSensor` list and its checked channels."""
    from ikf.estimation import fusion

    sensors = [s if isinstance(s, FusedSensor) else FusedSensor(*s) for s in sensors]
    return sensors, fusion.check_channels(
        fusion.SensorChannel(s.name, *_model(s.model)[:2], float(s.lag_s)) for s in sensors)


def _fused_log_file(log, sensors, channels, check_units: bool, *, time, velocity, truth, velocity_scale,
                    truth_unit, time_unit="s"):
    """``(log, path)``: a fused log, read from its file ``log`` (``path`` then names it, else None),
    its travel checked against the farthest sensor's range (:func:`check_travel`)."""
    from ikf.estimation import fusion

    far = max(c.sensor.distance_span_m[1] for c in channels)
    if isinstance(log, fusion.FusedLog):
        check_travel(log, far, check_units=check_units)
        return log, None
    if time is None or velocity is None:
        raise InputValueError("a log file needs the names of its time and velocity columns (time=, velocity=)")
    path = log
    log = fusion.read_fused_log(path, time=time, velocity=velocity, sensors={s.name: s.column for s in sensors},
                                truth=truth, velocity_scale=velocity_scale, check_units=check_units,
                                truth_unit=truth_unit, time_unit=time_unit)
    check_travel(log, far, check_units=check_units, where=f"{path}: column {velocity!r}")
    return log, path


def _replay_fused(log, channels, *, x0_m, p0_m2, gate, q_m2, q1, search, error_model, tuned, lags_given,
                  drive_lag_s, r_rule):
    from ikf.core.kalman import DEFAULT_GATE
    from ikf.estimation import fusion
    from ikf.estimation.study import DEFAULT_Q1, speed_q
    from ikf.estimation.tuning import TunedFused, apply_fused_fit, read_tuned

    if tuned is not None:
        fit = tuned if isinstance(tuned, TunedFused) else read_tuned(tuned, TunedFused)
        fitted = apply_fused_fit(log, channels, fit, lags_given, q1, drive_lag_s)
        log, channels, q = fitted.log, fitted.channels, fitted.q_m2
    else:
        # Dead reckoning and Q's speed term take the drive's velocity (as ikf run's one-sensor filter does).
        log = fusion.with_drive_lag(log, drive_lag_s) if drive_lag_s else log
        q = speed_q(log.v_odo_mps, log.time_s, None, DEFAULT_Q1 if q1 is None else q1)
    return fusion.fuse(log, channels, q_m2=q if q_m2 is None else q_m2, x0_m=x0_m, p0_m2=p0_m2,
                       gate=DEFAULT_GATE if gate is None else gate, search=search, error_model=error_model,
                       r_rule=r_rule)


class TuneResult(NamedTuple):
    """A fit of ``ikf tune`` and what the checks of its log said.

    Attributes
    ----------
    fit : Tuned or TunedFused
        The fit (:class:`ikf.estimation.tuning.Tuned`, or with several sensors
        :class:`~ikf.estimation.tuning.TunedFused`); ``fit.to_json()`` is the file ``ikf tune`` writes.
    warnings : tuple of str
        The warnings :func:`replay` (:func:`replay_fused`) gives for the same log and start: an
        ambiguous start, a given one far from the first readings', a velocity pointing the wrong way.
    log : Log or FusedLog
        The log, as read.
    """

    fit: object
    warnings: tuple[str, ...]
    log: object


def tune(log, model: SensorModel | str | None = None, *, x0_m: float | None = None, gate: float | None = None,
         error_model: str = "random-walk", check_units: bool = True, **columns) -> TuneResult:
    """Fit the drive's lag, ``Q = q0 + q1 (v dt)^2`` and an R scale to a log by its innovation likelihood (``ikf tune``).

    The log is read and checked exactly as :func:`replay` reads and checks it (the same code:
    units, travel, usable readings, the start, the velocity's direction), and refused or
    warned of in the same words.

    Parameters
    ----------
    log : Log or path-like
        As for :func:`replay` (a file's columns by ``time=``, ``velocity=``, ``voltage=``,
        optionally ``truth=``, ``velocity_scale=``, ``truth_unit=``, ``time_unit=``).
    model : SensorModel, path or None
    x0_m, gate, check_units : optional
        As for :func:`replay`.
    error_model : {"random-walk", "scale", "bias"}
        The filter's error model to fit for (``--model``).

    Returns
    -------
    TuneResult
        ``fit`` a :class:`~ikf.estimation.tuning.Tuned`, for ``replay(..., tuned=FILE)`` once saved.
    """
    from ikf.core.kalman import DEFAULT_GATE
    from ikf.estimation.study import check_log
    from ikf.estimation.tuning import tune as fit

    m = _model(model)
    log, path = _log_file(log, m.sensor.distance_span_m[1], check_units, columns)
    with _naming(path):
        warnings = check_log(log, m.sensor, m.table, x0_m).warnings
        found = fit(log, m.sensor, m.table, x0_m=x0_m, gate=DEFAULT_GATE if gate is None else gate,
                    error_model=error_model)
    return TuneResult(found, warnings, log)


def tune_fused(log, sensors, *, time: str | None = None, velocity: str | None = None, truth: str | None = None,
               x0_m: float | None = None, gate: float | None = None, error_model: str = "random-walk",
               velocity_scale: float = 1.0, check_units: bool = True, truth_unit: str = "m",
               time_unit: str = "s") -> TuneResult:
    """Fit q0, q1, the drive's lag and each sensor's R scale and lag to a fused log (``ikf tune --sensor ...``).

    The log is read and checked exactly as :func:`replay_fused` reads and checks it (the same
    code), and without ``x0_m`` the fit starts where the fused run would.

    Parameters
    ----------
    log, sensors, time, velocity, truth, x0_m, gate, velocity_scale, check_units, truth_unit, time_unit :
        As for :func:`replay_fused` (each sensor's ``lag_s`` is its lag's start).
    error_model : {"random-walk", "scale", "bias"}

    Returns
    -------
    TuneResult
        ``fit`` a :class:`~ikf.estimation.tuning.TunedFused`.
    """
    from ikf.core.kalman import DEFAULT_GATE
    from ikf.estimation import fusion
    from ikf.estimation.tuning import tune_fused as fit

    sensors, channels = _fused_channels(sensors)
    log, path = _fused_log_file(log, sensors, channels, check_units, time=time, velocity=velocity, truth=truth,
                                velocity_scale=velocity_scale, truth_unit=truth_unit, time_unit=time_unit)
    with _naming(path):
        checked = fusion.check_fused_log(log, channels, x0_m)
        found = fit(log, channels, checked.x0_m, checked.p0_m2, gate=DEFAULT_GATE if gate is None else gate,
                    error_model=error_model)
    return TuneResult(found, checked.warnings, log)


def simulate_fused(sensor_set=None, *, runs: int = 20, seed: int = 0, gate: float | None = None,
                   search: bool = True, tuned: bool = False, error_model: str = "random-walk",
                   r_rule: str = "per-bin"):
    """The multi-sensor robot course as a Monte Carlo study (``ikf simulate --sensor NAME=KIND ...``).

    Parameters
    ----------
    sensor_set : sequence of (name, kind, lag_s), optional
        The simulated sensors: kinds of :func:`ikf.models.sweeps.sweep_models`; default
        three Sharp IR models and an ultrasonic ranger lagging 0.3 s. Each is calibrated
        from its own simulated sweep with ``ikf calibrate``'s defaults.
    runs, seed : int
    gate : float, optional
    search : bool
        Also search the best constant R per sensor on the runs' truth.
    tuned : bool
        ``ikf simulate --tuned``: fit the process model on the runs first, as ``ikf tune``
        does (no truth), and run every filter with it (see
        :func:`ikf.estimation.fusion.course_study`).
    error_model, r_rule : str
        As for :func:`replay`.

    Returns
    -------
    ikf.estimation.fusion.FusedResult
        ``filters`` hold per-run metrics: ``conventional``, ``proposed``, ``oracle``,
        ``best_constant``, ``alone:<name>`` and ``dead_reckoning``; ``tuned`` the fit.
    """
    from ikf.core.kalman import DEFAULT_GATE
    from ikf.estimation import fusion

    sensor_set = tuple(fusion.DEFAULT_SENSOR_SET if sensor_set is None else sensor_set)
    return fusion.course_study(sensor_set, seed, runs, gate=DEFAULT_GATE if gate is None else gate, search=search,
                               tuned=tuned, error_model=error_model, r_rule=r_rule)


class GainQ(NamedTuple):
    """The process noise a gain analysis used, and where it came from."""

    q_m2: float
    source: str


def default_gain_q(model: SensorModel, dt_s: float) -> GainQ:
    """Q per step for the gain analysis: the odometry model's error growth on the paper's scenario.

    Raises
    ------
    ModelError
        (``OutOfRange``) if that error growth per step of ``dt_s`` is not a positive double.
    """
    from ikf.core.scenarios import PaperScenario
    from ikf.estimation.steady_state import OutOfRange
    from ikf.estimation.study import default_q
    from ikf.models.rig import RigParams

    # Q per step depends on dt (the velocity profile does not); a dt the analysis will
    # refuse gets the scenario's, so that the refusal (with its reason) is the analysis's.
    dt = dt_s if 0 < dt_s < float("inf") else None
    q = default_q(RigParams(model.sensor, model.table), PaperScenario(), dt)
    if dt is not None and not 0 < q < float("inf"):
        raise OutOfRange(f"dt = {dt_s:g} s is out of range: the odometry model's error growth per step, "
                         f"the default Q, comes out as {q!r} m^2 in double precision; set Q with --q")
    return GainQ(q, "odometry model's error growth on the paper's scenario")


def gain_table(model: SensorModel | str | None = None, *, q_m2: float | None = None,
               error_model: str = "random-walk", dt_s: float = 0.01, q_bias: float | None = None,
               r_m2: float | None = None) -> GainTable:
    """Steady-state gain, covariance, pole and settling per voltage bin (``ikf gains``).

    Parameters
    ----------
    model : SensorModel, path or None
    q_m2 : float, optional
        Process noise per step, m^2 (default: :func:`default_gain_q`).
    error_model : {"random-walk", "drift"}
        The error-state model (``--model``).
    dt_s, q_bias, r_m2 : float
        Step, the drift model's bias noise, the conventional filter's constant R.

    Returns
    -------
    GainTable
    """
    from ikf.core.errors import ModelError
    from ikf.estimation.steady_state import gain_table as table

    m = _model(model)
    if q_bias is not None and error_model != "drift":
        raise ModelError(f"--q-bias {q_bias:g} is a parameter of the drift model; add --model drift")
    q = default_gain_q(m, dt_s).q_m2 if q_m2 is None else q_m2
    return table(m.sensor, m.table, q, model=error_model, dt_s=dt_s, q_bias=q_bias, r_conventional_m2=r_m2)


def build_fmu(kind: str, path: str | PathLike, model: SensorModel | str | None = None, *, fmi: int = 2,
              sensors=None, tuned=None, **params) -> Path:
    """Build an FMU (``ikf fmu build``): ``estimator`` (native C; FMI 2 or, ``fmi=3``, FMI 3),
    ``estimator_py``, ``sensor``, ``odometry``, ``rig``, ``cart_c``, ``sensor_c`` or ``odometry_c``.

    ``tuned``: a fit of ``ikf tune`` (``--tuned``; the estimator FMUs only): the FMU's start
    values are then the fit's, as ``ikf run --tuned`` takes them: ``Q`` its q0, ``q1``,
    ``drive_lag``, and the noise table (``std_v``, the continuous fit) with every R scaled by
    its R scale (:func:`ikf.estimation.tuning.scaled_table`), and its error model
    (``error_model``) with, for a drift state, the drift's Q (``drift_q``). With ``sensors``
    a fit of ``ikf tune --sensor ...`` (a :class:`~ikf.estimation.tuning.TunedFused` or its
    file) for the same sensor names: each sensor's table scaled by its own R scale, and its
    lag the fit's unless ``sensors`` gives it (``(name, model, lag_s)``); a fit for a drift
    error model is refused (the fused FMU has no drift state).

    ``sensors``: the estimator with several sensors (``ikf fmu build estimator --sensor
    NAME=MODEL.json ...``: native C, FMI 2 or 3; ``estimator_py``: a Python FMU, FMI 2), a
    sequence of ``(name, model)`` or ``(name,
    model, lag_s)`` (``model`` a SensorModel, a model file path or None for the built-in
    one); it replaces ``model``. Its FMU has an input ``NAME_voltage`` per sensor.
    """
    from ikf.cosim.build import build_fmu as build

    if sensors is not None:
        from ikf.core.errors import InputValueError
        from ikf.estimation import fusion

        if model is not None:
            raise InputValueError("give either one model or several sensors, not both")
        sensors = list(sensors)
        channels = fusion.check_channels(
            fusion.SensorChannel(name, *_model(m)[:2], float(lag[0]) if lag else 0.0) for name, m, *lag in sensors)
        if tuned is not None:
            given = {name: float(lag[0]) for name, _, *lag in sensors if lag}
            channels, params = _tuned_fused_build(kind, tuned, channels, given, params)
        return build(kind, path, sensors=channels, fmi=fmi, **params)
    m = _model(model)
    table = m.table
    if tuned is not None:
        table, params = _tuned_build(kind, tuned, table, params)
    return build(kind, path, sensor=m.sensor, table=table, fmi=fmi, **params)


def _check_tuned_build(kind: str, params: dict) -> None:
    """Refuse a build with a fit of ``ikf tune`` of another kind than the estimator, or with values the fit sets."""
    if kind not in ("estimator", "estimator_py"):
        raise InputValueError(f"tuned= (--tuned) goes with the estimator FMU, not the {kind} FMU")
    given = [name for name in _TUNED_SETS if name in params]
    if given:
        named = ", ".join(_TUNED_SETS[name] for name in given)
        which = "it" if len(given) == 1 else "them"
        raise InputValueError(f"--tuned (tuned=) sets {named}; give either the fit or {which}")


#: What a fit of ``ikf tune`` sets in an estimator FMU's build: the parameter, and how a user names it.
_TUNED_SETS = {"q_m2": "Q (q_m2=)", "q1": "q1 (q1=)", "drive_lag_s": "the drive lag (drive_lag_s=)",
               "error_model": "the error model (--model, error_model=)",
               "drift_q_per_s": "the drift's Q (drift_q_per_s=)"}


def _tuned_build(kind: str, tuned, table, params: dict):
    """The noise table and build parameters of an estimator FMU built with a fit of ``ikf tune``."""
    from ikf.estimation.tuning import Tuned, read_tuned, scaled_table

    _check_tuned_build(kind, params)
    fit = read_tuned(tuned, Tuned)
    drift = {} if fit.error_model == "random-walk" else {"drift_q_per_s": fit.drift_q_per_s}
    return scaled_table(table, fit.r_scale), {**params, "q_m2": fit.q0_m2, "q1": fit.q1,
                                              "drive_lag_s": fit.drive_lag_s, "error_model": fit.error_model,
                                              **drift}


def _tuned_fused_build(kind: str, tuned, channels, lags_given: dict, params: dict):
    """The sensors and build parameters of a fused estimator FMU built with a fit of ``ikf tune --sensor ...``."""
    from ikf.estimation.tuning import TunedFused, check_fit_sensors, fitted_channels, read_tuned

    _check_tuned_build(kind, params)
    fit = tuned if isinstance(tuned, TunedFused) else read_tuned(tuned, TunedFused)
    source = "the fit (tuned=)" if isinstance(tuned, TunedFused) else tuned
    check_fit_sensors(fit, [c.name for c in channels], source)
    if fit.error_model != "random-walk":
        raise InputValueError(f"{source} was fitted for the error model {fit.error_model!r}: the fused estimator FMU "
                              "has no drift state (tune with --model random-walk)")
    return fitted_channels(channels, fit, lags_given), {**params, "q_m2": fit.q0_m2, "q1": fit.q1,
                                                        "drive_lag_s": fit.drive_lag_s}


def run_system(system: System | str | PathLike, **options) -> CosimResult:
    """Run a co-simulation (``ikf cosim``) of a :class:`~ikf.cosim.system.System` or a TOML file.

    Every estimate (an FMU with an ``x_hat`` output) is measured against the system's truth.
    ``options`` are :func:`ikf.cosim.master.run_system`'s: ``output`` (a CSV the rows stream
    to), ``record`` (False: nothing kept in memory), ``workdir``, ``max_wall_s``, ``notice``.
    """
    from ikf.cosim.estimates import run_with_metrics as run
    from ikf.cosim.system import System, load_system

    return run(system if isinstance(system, System) else load_system(system), **options)


def report(path: str | PathLike = "ikf-report.pdf", model: SensorModel | str | None = None, *,
           log: Log | None = None, log_columns: Mapping[str, str] | None = None, log_path: str | None = None,
           runs: int | None = None, seed: int = 0, quick: bool = False, command: str | None = None,
           progress=None, check_units: bool = True) -> Path:
    """The whole study as a PDF (``ikf report``), written atomically to ``path``.

    Parameters
    ----------
    path : path-like
    model : SensorModel, path or None
    log : Log, optional
        A recorded experiment to add (section 7); ``log_path`` and ``log_columns`` name it
        in the report.
    runs, seed, quick :
        Monte Carlo runs (default 200, or the quick count with ``quick``), root seed, and
        the quick variant (fewer calibration samples).
    command : str, optional
        The command line recorded in the provenance (default: the equivalent ``ikf report``).
    progress : callable, optional
        Called with a label at each step.
    check_units : bool
        As for :func:`replay`: ``False`` (``--trust-units``) accepts a ``log`` whose velocity
        travels over ten times the sensor's range (:func:`check_travel`). The log's other checks
        (:func:`ikf.estimation.study.check_log`: units, usable readings, the start) refuse it
        before any work, naming ``log_path``.
    """
    import shlex

    from ikf.io import atomic_write
    from ikf.reports.build import make_report
    from ikf.reports.content import QUICK_RUNS, LogInput, ReportInputs

    m = _model(model)
    if log is not None:  # refused before any work as `ikf run` refuses it (the same checks)
        from ikf.estimation.study import check_log

        velocity = dict(log_columns or {}).get("velocity")
        check_travel(log, m.sensor.distance_span_m[1], check_units=check_units,
                     where=None if log_path is None else f"{log_path}" + (f": column {velocity!r}" if velocity else ""))
        with _naming(log_path):
            check_log(log, m.sensor, m.table)
    runs = runs if runs is not None else (QUICK_RUNS if quick else 200)
    log_input = None if log is None else LogInput(log, log_path or "log", dict(log_columns or {}))
    if command is None:
        words = ["ikf", "report", "--seed", str(seed), "--seeds", str(runs)] + (["--quick"] if quick else [])
        command = shlex.join(words + (["--table", m.path] if m.path else []))
    inputs = ReportInputs(m.sensor, m.table, m.path, log_input, runs, seed, quick, str(Path(path).parent))
    data = make_report(inputs, command, progress)  # everything is computed before the file is touched
    return atomic_write(path, lambda handle: handle.write(data))
