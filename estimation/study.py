"""Filtering a log, and the paper's simulation study as a Monte Carlo experiment.

:func:`estimate` is the one path from a log to an estimate: readings -> observations
(bins, missed readings) -> dead reckoning -> ``z`` -> the noise model's R sequence ->
one :func:`~ikf.estimation.filtering.filter_pass`. The command line, the report and the
co-simulation comparison all go through it.

:func:`run_study` is the paper's Table 1 as a Monte Carlo study: the scenario simulated
for many seeds, filtered by the conventional (constant R), proposed (R per bin) and
oracle (true R) filters, plus the best constant R found by a search on the same runs,
so the proposed filter is measured against the strongest constant-R filter.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import optimize, stats

from ikf.core.checks import check_scalar
from ikf.core.errors import LogError, ModelError
from ikf.core.kalman import (DEFAULT_GATE, DEFAULT_PATIENCE, DEFAULT_UPDATE, DRIFT_PRIORS, ERROR_MODELS, FOLDBACK,
                             GATED, NEAR_MARGIN_SIGMA, NOT_OBSERVABLE, OFF_BRANCH, UPDATES, USED,
                             process_noise)
from ikf.estimation.filtering import Acceptance, Drift, FilterResult, VoltageUpdate, filter_pass
from ikf.estimation.metrics import METRIC_NAMES, Interval, Metrics, compute_metrics, mean_interval
from ikf.core.noise import (BinnedR, BranchReadings, ConstantR, NoiseModel, Observations, OracleR, ReadingRule, bin_r,
                            branch_readings, continuous_r, observe, pooled_r, reading_rule)
from ikf.models.calibration import check_units
from ikf.models.log import Log
from ikf.core.noise_table import NoiseTable
from ikf.core.odometry import OdometryParams, dead_reckoning, lagged_velocity, odometry_step_variance
from ikf.core.readings import ir_distance_variance, noise_generators
from ikf.models.rig import RigParams, simulate_batch, trajectory
from ikf.core.scenarios import PaperScenario, RobotScenario
from ikf.core.sensor import NOT_FINITE, TOO_FAR, SensorCurve
from ikf.core.sensor import FOLDBACK as NEAR_END
from ikf.core.noise import OUT_OF_SPAN

#: The paper's Table 1 (simulation) and Table 2 (experiment), error values in cm.
PAPER_TABLE1_CM = {"conventional": -3.1809, "proposed": -0.60322}
PAPER_TABLE2_CM = {"conventional": -3.4359, "proposed": -1.6644}


class Estimate(NamedTuple):
    """One filter's estimate over a log; arrays of shape (T,) or (T, B).

    Attributes
    ----------
    name : str
    x_hat_m : ndarray
        Corrected position ``x_dr - err_post``, m.
    x_dr_m : ndarray
        Dead-reckoned position, m.
    result : FilterResult
        The filter pass (error estimate, covariance, gain, innovations).
    observations : Observations
        The readings as the filter saw them.
    """

    name: str
    x_hat_m: np.ndarray
    x_dr_m: np.ndarray
    result: FilterResult
    observations: Observations

    @property
    def sigma_m(self) -> np.ndarray:
        """The filter's own standard deviation of its position error, m."""
        return np.sqrt(self.result.p_post)

    def counts(self) -> dict:
        """How the readings were used: used, rejected by the gate, not observable by
        prediction, fold-back resolved, off the branch while predicted inside; mean NIS."""
        status = self.result.status
        out = {"readings_used": int(self.result.observed.sum())}
        for key, code in (("rejected_by_gate", GATED), ("not_observable_by_prediction", NOT_OBSERVABLE),
                          ("foldback_resolved", FOLDBACK), ("off_branch_outliers", OFF_BRANCH)):
            out[key] = 0 if status is None else int((status == code).sum())
        nis = self.result.nis
        out["mean_nis"] = float(np.nanmean(nis)) if np.isfinite(nis).any() else None
        return out


class Start(NamedTuple):
    """Where dead reckoning starts, per run (shape () or (B,)), and how sure that is.

    Attributes
    ----------
    x0_m, p0_m2 : ndarray
        Start position (m) at step 0 and its prior variance (m^2).
    agreeing : ndarray
        Fraction of the window's readings that agree with the start.
    warnings : tuple of str
        Why the start is ambiguous, if it is (one line each).
    """

    x0_m: np.ndarray
    p0_m2: np.ndarray
    agreeing: np.ndarray
    warnings: tuple[str, ...]


#: The robust start's window: the readings of the first seconds (at least a few).
START_WINDOW_S = 5.0
START_MIN_READINGS = 5
#: Readings agree with the start when within this many of their own standard deviations,
#: plus :data:`START_SCALE_ERROR` of the travel that carries them back to the start.
START_AGREE_SIGMA = 3.0
START_SCALE_ERROR = 0.2


def _mad_sigma(values: np.ndarray) -> float:
    """Robust standard deviation: 1.4826 times the median absolute deviation."""
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


def robust_start(log: Log, observations: Observations, r_m2: np.ndarray,
                 near_distance_m: np.ndarray | None = None) -> Start:
    """The default start: the robust median of the first readings that agree, not one reading.

    The rule: take the usable readings of the first :data:`START_WINDOW_S` seconds (at
    least :data:`START_MIN_READINGS`), carry each back to step 0 through the odometry's
    travel, take their median and robust spread (MAD), keep those within
    :data:`START_AGREE_SIGMA` of the readings' own noise (plus :data:`START_SCALE_ERROR`
    of the travel carried back) and start at their median, with a wide prior: one
    reading's variance plus their spread. When the
    same voltages read on the fold-back branch agree much better (a target that starts
    closer than the branch and moves), that branch is taken. The start is *ambiguous*
    (a warning) when fewer than half the readings agree, or when the window shows too
    little motion to tell the fold-back branch from the valid one.

    Parameters
    ----------
    log : Log
    observations : Observations
        The readings (valid branch, inside the table's span).
    r_m2 : ndarray
        Each reading's R, m^2 (NaN where missed).
    near_distance_m : ndarray, optional
        Each voltage's distance on the fold-back branch, m (NaN: none).

    Raises
    ------
    LogError
        If a run has no usable reading.
    """
    used = observations.used
    if not used.any(axis=0).all():
        raise LogError("no IR reading is usable (all outside the calibrated span, off the "
                       "sensor's valid branch or NaN): give the start position x0")
    travel = dead_reckoning(log.time_s, log.v_odo_mps, 0.0, 0)
    batch = used.ndim == 2
    cols = range(used.shape[1]) if batch else [None]
    x0, p0, agree_frac, warnings = [], [], [], []
    elapsed = log.time_s - log.time_s[0]
    for b in cols:
        pick = (lambda a: a[:, b]) if batch else (lambda a: a)
        steps = np.flatnonzero(pick(used))
        window = steps[elapsed[steps] <= START_WINDOW_S]
        if window.size < START_MIN_READINGS:
            window = steps[:START_MIN_READINGS]
        shift = pick(travel)[window]
        far = pick(observations.distance_m)[window] - shift
        r = pick(r_m2)[window]
        noise = float(np.sqrt(np.nanmedian(r))) if np.isfinite(r).any() else 0.0
        spread = max(_mad_sigma(far), noise)
        chosen = far
        if near_distance_m is not None:
            near_d = pick(near_distance_m)[window]
            if np.isfinite(near_d).mean() > 0.5:
                near = near_d[np.isfinite(near_d)] - shift[np.isfinite(near_d)]
                near_spread = max(_mad_sigma(near), noise)
                moved = float(np.ptp(shift))
                if near_spread < 0.5 * spread and moved > START_AGREE_SIGMA * noise:
                    chosen, spread = near, near_spread
                    warnings.append(f"the start readings agree on the fold-back branch: starting at "
                                    f"{np.median(near):.3f} m, closer than the valid branch")
                elif moved <= START_AGREE_SIGMA * max(noise, 0.01):
                    warnings.append(f"the start is ambiguous: the first readings ({np.median(far):.3f} m) could "
                                    f"also be a target at {np.median(near):.3f} m on the fold-back branch; "
                                    "give --x0 if it starts that close")
        centre = float(np.median(chosen))
        tolerance = START_AGREE_SIGMA * noise + START_SCALE_ERROR * np.abs(shift[:chosen.size])
        agree = np.abs(chosen - centre) <= np.maximum(tolerance, 1e-3)
        frac = float(agree.mean())
        if frac < 0.5:
            warnings.append(f"the start is ambiguous: only {100 * frac:.0f} % of the first readings agree "
                            f"on {centre:.3f} m; give --x0")
        kept = chosen[agree] if agree.any() else chosen
        x0.append(float(np.median(kept)))
        p0.append(_mad_sigma(kept) ** 2 + noise ** 2)
        agree_frac.append(frac)
    shape = (lambda v: np.array(v)) if batch else (lambda v: np.array(v[0]))
    return Start(shape(x0), shape(p0), shape(agree_frac), tuple(dict.fromkeys(warnings)))


# The error models of ``ikf run --model`` (ERROR_MODELS) and the drift's priors (DRIFT_PRIORS) are
# ikf.core.kalman's, imported here for this module's callers (the FMUs need them without this module).


def drift_model(log: Log, error_model: str, q_per_s: float | None = None) -> Drift | None:
    """The :class:`~ikf.estimation.filtering.Drift` of ``error_model`` for a log (None: random walk).

    ``q_per_s``: the drift's random-walk variance per second (default: :data:`DRIFT_PRIORS`'s;
    ``ikf tune --model`` fits it).
    """
    if error_model not in ERROR_MODELS:
        raise ModelError(f"the error model must be one of {', '.join(ERROR_MODELS)}, got {error_model!r}")
    if error_model == "random-walk":
        return None
    dt = np.diff(log.time_s)
    dt = np.append(dt, dt[-1]).reshape((-1,) + (1,) * (log.v_odo_mps.ndim - 1))
    per_second, prior_std = DRIFT_PRIORS[error_model]
    if q_per_s is not None:
        per_second = check_scalar("the drift's Q per second", q_per_s, positive=True, error=ModelError)
    g = log.v_odo_mps * dt if error_model == "scale" else np.broadcast_to(dt, log.v_odo_mps.shape)
    return Drift(g, per_second * np.broadcast_to(dt, log.v_odo_mps.shape), 0.0, prior_std ** 2)


def estimate(log: Log, observations: Observations, model: NoiseModel, q_m2,
             x0_m: float | None = None, p0_m2: float | None = None, *, gate: float = 0.0,
             patience: int = DEFAULT_PATIENCE, branch: BranchReadings | None = None,
             start: Start | None = None, drift: Drift | None = None, voltage: ReadingRule | None = None) -> Estimate:
    """Filter a log with one noise model.

    Dead reckoning starts from ``x0_m`` at the first step; or from ``start`` (see
    :func:`robust_start`); or, by default, from the first usable IR reading. In that
    last case the start position *is* that reading: its error variance is the reading's
    R, which is the prior's default, and the reading itself is not used again as a
    measurement (that would count it twice). ``p0_m2`` sets the prior variance; with a
    given ``x0_m`` its default is the R of the first usable reading (a start as
    uncertain as one reading).

    Parameters
    ----------
    q_m2 : float or ndarray
        Process noise per step, m^2: a scalar or an array with a leading time axis.
    gate : float
        Innovation gate (chi-square threshold on the NIS); 0: off.
    patience : int
        Consecutive gate rejections after which a reading re-acquires.
    branch : BranchReadings, optional
        Accept by prediction: the sensor observes when the predicted position lies in
        ``branch.span_m``, readings are taken from ``branch.observations`` (the span's
        edges extrapolated) and the fold-back branch is resolved by the prediction.
        ``observations`` still decides the start and the per-bin metrics.
    voltage : ReadingRule, optional
        Update in the sensor's own units (``--update voltage``): the reading's noise by
        this rule, the curve linearised at each prediction
        (:func:`ikf.core.kalman.update_voltage`); ``model`` still marks the missed
        readings and gives the prior's default.

    Raises
    ------
    LogError
        If no reading of a run is usable and no ``x0_m`` is given.
    """
    used = observations.used
    readings = observations if branch is None else branch.observations
    r = model.r_sequence(readings)
    if x0_m is None and start is None:
        if not used.any(axis=0).all():
            raise LogError("no IR reading is usable (all outside the calibrated span, off the "
                           "sensor's valid branch or NaN): give the start position x0")
        anchor = np.argmax(used, axis=0)
        x0 = observations.distance_m[anchor] if used.ndim == 1 else np.take_along_axis(
            observations.distance_m, anchor[None], axis=0)[0]
        r_own = model.r_sequence(observations)
        p0 = r_own[anchor] if r.ndim == 1 else np.take_along_axis(r_own, anchor[None], axis=0)[0]
        p0 = np.where(np.isfinite(p0), p0, np.nanmedian(r_own))
        r = r.copy()  # the anchor reading became the start position: not a measurement too
        if r.ndim == 1:
            r[anchor] = np.nan
        else:
            r[anchor, np.arange(r.shape[1])] = np.nan
    elif x0_m is None:
        anchor, x0, p0 = 0, start.x0_m, start.p0_m2
    else:
        anchor = 0
        x0 = check_scalar("x0", x0_m)
        first_used = np.argmax(used, axis=0)
        r_own = model.r_sequence(observations)
        p0 = r_own[first_used] if r.ndim == 1 else np.take_along_axis(r_own, first_used[None], axis=0)[0]
        p0 = np.where(np.isfinite(p0), p0, np.nanmedian(r_own))
    if p0_m2 is not None:
        p0 = check_scalar("p0", p0_m2, positive=True)
    x_dr = dead_reckoning(log.time_s, log.v_odo_mps, x0, anchor)
    rule = getattr(model, "prediction_rule", None)
    acceptance = None if branch is None else Acceptance(
        x_dr, x_dr - branch.near_distance_m, branch.dropped, branch.span_m)
    if voltage is not None:
        rule = (voltage.distance_edges_m, voltage.var_by_bin)
    result = filter_pass(x_dr - readings.distance_m, r, q_m2, 0.0, p0,
                         r_by_prediction=None if rule is None else (x_dr, *rule),
                         acceptance=acceptance, gate=gate, patience=patience, drift=drift,
                         voltage=None if voltage is None else VoltageUpdate(log.voltage_v, voltage.curve))
    x_hat = x_dr - result.err_post
    for array in (x_hat, x_dr):
        array.setflags(write=False)
    return Estimate(model.name, x_hat, x_dr, result, observations)


#: Default speed-dependent process noise ``Q = q0 + q1 (v dt)^2`` of a log's odometry:
#: ``q0`` from the default odometer's white velocity noise, ``q1`` for a velocity whose
#: scale may be off by a few tens of percent (a commanded velocity), the error of each step
#: counted as random (it is not: the random walk needs the larger q1 to keep up with a
#: systematic drift; chosen on the robot scenario's Monte Carlo study).
DEFAULT_Q1 = 3.0


def speed_q(v_odo_mps, time_s, q0_m2: float | None = None, q1: float = DEFAULT_Q1) -> np.ndarray:
    """Per-step Q (m^2) with a leading time axis: ``q0 + q1 (v dt)^2`` (see :func:`process_noise`)."""
    v = np.asarray(v_odo_mps, dtype=float)
    dt = np.diff(np.asarray(time_s, dtype=float))
    dt = np.append(dt, dt[-1] if dt.size else 0.0).reshape((-1,) + (1,) * (v.ndim - 1))
    if q0_m2 is None:
        q0_m2 = float(np.median(dt) ** 2 * OdometryParams().noise_std_mps ** 2)
    return process_noise(v * dt, q0_m2, q1)


def simulate_robot(scenario: RobotScenario, sensor: SensorCurve, table: NoiseTable, seed: int,
                   runs: int, noise_scale: float = 1.0, first: int = 0) -> Log:
    """Runs ``first .. first+runs-1`` of the robot scenario as one batch log of shape (T, runs).

    Run ``i`` draws its speed scale from its odometry stream and the IR noise, spikes
    and dropouts from its sensor stream (:func:`~ikf.core.readings.noise_generators`).
    The odometry column is the command, the same for every run.
    """
    runs = int(runs)
    if runs < 1:
        raise ModelError(f"runs must be at least 1, got {runs}")
    time, command = scenario.command()
    n = time.size
    dt = scenario.dt_s
    lagged = scenario.response(command)
    x = np.empty((n, runs))
    voltage = np.empty((n, runs))
    low, high = scenario.scale_range
    for b in range(runs):
        odo_rng, ir_rng = noise_generators(seed, first + b)
        scale = odo_rng.uniform(low, high)
        x[:, b] = np.maximum(scenario.start_m + np.concatenate([[0.0], np.cumsum(dt * scale * lagged[:-1])]), 0.02)
        clean = sensor.voltage(x[:, b])
        v = clean + noise_scale * table.nearest_std(clean) * ir_rng.standard_normal(n)
        spikes = ir_rng.random(n) < scenario.spike_probability
        v = np.where(spikes, v + scenario.spike_scale_v * ir_rng.standard_cauchy(n), v)
        v = np.clip(np.round(v / scenario.adc_step_v) * scenario.adc_step_v, 0.0, 5.0)
        voltage[:, b] = np.where(ir_rng.random(n) < scenario.dropout_probability, np.nan, v)
    r_true = noise_scale ** 2 * ir_distance_variance(x, sensor, table)
    return Log(time, np.repeat(command[:, None], runs, axis=1), voltage, x, r_true)


class FilterSummary(NamedTuple):
    """A filter's figures over the runs of a study (or the one run of a replay).

    Attributes
    ----------
    name, description : str
    r_m2 : float or None
        The constant R, for constant-R filters.
    metrics : Metrics
        Per run.
    """

    name: str
    description: str
    r_m2: float | None
    metrics: Metrics
    counts: dict | None = None

    def interval(self, metric: str, confidence: float = 0.95) -> Interval:
        """Mean over runs of ``metric`` with its confidence interval."""
        return mean_interval(getattr(self.metrics, metric), confidence)

    def to_json(self) -> dict:
        """The figures scripts rely on (``METRIC_NAMES``) plus CIs and per-bin RMSE."""
        out = {name: self.interval(name).mean for name in METRIC_NAMES}
        out["ci95"] = {name: [self.interval(name).low, self.interval(name).high] for name in METRIC_NAMES}
        out["per_bin_rmse_m"] = [None if not np.isfinite(x) else float(x) for x in self.metrics.per_bin_rmse_m]
        out["description"] = self.description
        if self.r_m2 is not None:
            out["r_m2"] = self.r_m2
        if self.counts is not None:
            out["counts"] = self.counts
        return out


def summarise(name: str, description: str, est: Estimate, log: Log, n_bins: int,
              r_m2: float | None = None) -> FilterSummary:
    """Metrics of an estimate against the log's reference position."""
    if log.x_ref_m is None:
        raise LogError("metrics need a reference (truth) position column")
    metrics = compute_metrics(est.x_hat_m, log.x_ref_m, est.observations.bin, n_bins, est.result.observed)
    return FilterSummary(name, description, r_m2, metrics, est.counts())


class StudyConfig(NamedTuple):
    """The Monte Carlo study of the paper's simulation (section 2.4, Table 1).

    Attributes
    ----------
    rig : RigParams
        The simulated rig (its noise table is the sensor's true noise).
    scenario : PaperScenario
    runs : int
        Number of Monte Carlo runs (seeds), default 200.
    seed : int
        Root seed; run ``i`` draws from ``noise_generators(seed, i)``.
    q_m2 : float, optional
        Process noise per step; default: the odometry model's actual error growth.
    r_conventional_m2 : float, optional
        The conventional filter's R; default: the pooled variance of the table.
    table : NoiseTable, optional
        The table the filters believe; default: the rig's own (a perfect calibration).
    initial_std_m : float or None
        The cart starts homed at the scenario's start: dead reckoning starts there, and
        the filters' prior standard deviation of that start is ``initial_std_m`` (default
        1 cm). ``None``: start instead from the first usable IR reading, with its R.
    gate : float
        The filters' innovation gate (chi-square threshold; 0: off). With a gate the
        conventional, proposed and oracle filters are also run without it
        (``<name>_no_gate``), so that its value is measured on the same runs.
    by_prediction : bool
        Decide whether the sensor observes from the predicted position (default).
    update : {"distance", "voltage"}, optional
        The proposed filter's update (:data:`UPDATES`): the paper's, on the distance
        inverted from the reading, or in the sensor's own units (default:
        :data:`DEFAULT_UPDATE`, with any error model).
    tune : bool
        Fit the process model first, as ``ikf tune`` does from a log (no truth): on the
        first :data:`TUNE_RUNS` runs, the drive's lag, ``q0``, ``q1`` and the R scale by the
        innovation likelihood (:func:`ikf.estimation.tuning.tune`); then *every* filter,
        the best constant R too, runs with the fitted drive lag, Q and scaled table.
    error_model : str
        Every filter's error model (:data:`ERROR_MODELS`).

    The scenario may be a :class:`~ikf.core.scenarios.RobotScenario` (commanded velocity,
    fold-back, spikes, dropouts, quantisation); its Q is then speed-dependent
    (:func:`speed_q`) unless ``q_m2`` is given.
    """

    rig: RigParams
    scenario: PaperScenario = PaperScenario()
    runs: int = 200
    seed: int = 0
    q_m2: float | None = None
    r_conventional_m2: float | None = None
    table: NoiseTable | None = None
    initial_std_m: float | None = 0.01
    gate: float = DEFAULT_GATE
    by_prediction: bool = True
    update: str | None = None
    tune: bool = False
    error_model: str = "random-walk"


#: Runs :func:`run_study` with ``tune`` fits the process model on (the first ones): as a user
#: tunes on one log of a rig and runs the others with the fit.
TUNE_RUNS = 4


class StudyResult(NamedTuple):
    """What :func:`run_study` found.

    ``filters`` holds conventional, proposed, oracle and proposed_by_reading (the paper's
    literal bin rule); ``best_constant`` the constant-R filter with the lowest RMSE.
    """

    config: StudyConfig
    q_m2: float
    q_source: str
    r_conventional_m2: float
    r_source: str
    r_bins_m2: np.ndarray
    filters: dict[str, FilterSummary]
    best_constant: FilterSummary
    best_constant_search: tuple[np.ndarray, np.ndarray]
    log: Log
    estimates: dict[str, Estimate]

    def paired_difference(self, metric: str, a: str = "proposed", b: str = "conventional") -> Interval:
        """Mean over runs of ``metric(a) - metric(b)`` with its 95 % interval (paired runs)."""
        first = self.best_constant if a == "best_constant" else self.filters[a]
        second = self.best_constant if b == "best_constant" else self.filters[b]
        return mean_interval(getattr(first.metrics, metric) - getattr(second.metrics, metric))

    def to_json(self) -> dict:
        """The study as one JSON-ready object (names fixed for scripts)."""
        c = self.config
        return {
            "filters": {name: s.to_json() for name, s in self.filters.items()},
            "best_constant": self.best_constant.to_json(),
            "q_m2": self.q_m2,
            "q_source": self.q_source,
            "r_conventional_m2": self.r_conventional_m2,
            "r_conventional_source": self.r_source,
            "r_bins_m2": self.r_bins_m2.tolist(),
            "runs": c.runs,
            "seed": c.seed,
            "dt_s": c.scenario.dt_s,
            "steps": self.log.n_steps,
            "paired_proposed_minus_conventional": {
                m: list(self.paired_difference(m)) for m in ("mean_abs_error_m", "rmse_m")},
            "paper_table1_cm": PAPER_TABLE1_CM,
            "update": c.update,
        }

    def to_columns(self) -> dict[str, np.ndarray]:
        """Per filter and run, the metrics (long form: one row per filter and run)."""
        summaries = {**self.filters, "best_constant": self.best_constant}
        runs = self.config.runs
        columns = {"filter": np.repeat(list(summaries), runs), "run": np.tile(np.arange(runs), len(summaries))}
        for metric in METRIC_NAMES:
            columns[metric] = np.concatenate([np.broadcast_to(getattr(s.metrics, metric), (runs,))
                                              for s in summaries.values()])
        return columns

    def to_pandas(self):
        """:meth:`to_columns` as a :class:`pandas.DataFrame` (needs pandas)."""
        from ikf.text import pandas_module

        pandas = pandas_module()
        return pandas.DataFrame(self.to_columns())


class FilterSpec(NamedTuple):
    """A filter to run: its noise model, a description for tables, its constant R if any."""

    model: NoiseModel
    description: str
    r_m2: float | None = None


#: The proposed filter's R rules (``ikf run --r-rule``): the paper's step function per voltage
#: bin, or the calibration's continuous noise fit (on fine distance bins).
R_RULES = ("per-bin", "continuous")


def voltage_rule(sensor: SensorCurve, table: NoiseTable, update: str, r_rule: str = "per-bin") -> ReadingRule | None:
    """The proposed filter's :class:`~ikf.core.noise.ReadingRule` for ``update`` (None: the distance form)."""
    if update not in UPDATES:
        raise ModelError(f"the update must be one of {', '.join(UPDATES)}, got {update!r}")
    return reading_rule(sensor, table, r_rule) if update == "voltage" else None


def proposed_model(sensor: SensorCurve, table: NoiseTable, r_rule: str = "per-bin") -> BinnedR:
    """The proposed filter's noise model by its R rule (:data:`R_RULES`), choosing by the prediction."""
    if r_rule not in R_RULES:
        raise ModelError(f"the R rule must be one of {', '.join(R_RULES)}, got {r_rule!r}")
    return BinnedR.from_table(sensor, table) if r_rule == "per-bin" else continuous_r(sensor, table, name="proposed")


def log_filters(sensor: SensorCurve, table: NoiseTable, r_conventional_m2: float,
                r_source: str, r_rule: str = "per-bin", update: str = "distance") -> dict[str, FilterSpec]:
    """The filters every log is run through: conventional, proposed, the paper's literal rule
    (``update``: the proposed filter's, as it is described)."""
    what = ("R of the voltage bin the filter predicts" if r_rule == "per-bin" else
            "R of the continuous noise fit at the position the filter predicts")
    if update == "voltage":
        what = what.replace("R of", "sigma_V^2 of") + ", updated in volts"
    return {
        "conventional": FilterSpec(ConstantR(r_conventional_m2),
                                   f"constant R = {r_conventional_m2:.4g} m^2 ({r_source})", r_conventional_m2),
        "proposed": FilterSpec(proposed_model(sensor, table, r_rule), what),
        "proposed_by_reading": FilterSpec(
            BinnedR.from_table(sensor, table, by="reading", name="proposed_by_reading"),
            "R of the reading's own voltage bin (the paper's literal rule)"),
    }


def default_q(rig: RigParams, scenario: PaperScenario, dt_s: float | None = None) -> float:
    """The error growth per step that the odometry model actually produces, m^2.

    Over the scenario's velocity profile, per step of ``dt_s`` (default: the scenario's).
    """
    dt = scenario.dt_s if dt_s is None else check_scalar("dt", dt_s, positive=True, error=ModelError)
    return odometry_step_variance(rig.odometry.checked(), trajectory(scenario).v_mps, dt)


def _constant_rmse(log, observations, q, r, x0, p0, screen):
    est = estimate(log, observations, ConstantR(float(r)), q, x0, p0, **screen)
    return float(np.sqrt(np.nanmean((est.x_hat_m - log.x_ref_m) ** 2)))  # NaN: a step without a truth


def best_constant_r(log: Log, observations: Observations, q_m2: float, r_bins_m2: np.ndarray,
                    x0_m: float | None = None, p0_m2: float | None = None, grid: int = 25,
                    **screen) -> tuple[float, np.ndarray, np.ndarray]:
    """The constant R (m^2) with the lowest RMSE over the runs: a log grid, then refined.

    ``screen``: the keyword options of :func:`estimate` (gate, branch) the search uses.

    Returns
    -------
    best_r : float
    grid_r, grid_rmse : ndarray, shape (grid,)
    """
    grid_r = constant_r_grid(r_bins_m2, grid)
    rmse = lambda r: _constant_rmse(log, observations, q_m2, r, x0_m, p0_m2, screen)  # noqa: E731
    grid_rmse = np.array([rmse(r) for r in grid_r])
    return _refine_constant_r(rmse, grid_r, grid_rmse), grid_r, grid_rmse


def constant_r_grid(r_bins_m2: np.ndarray, grid: int = 25) -> np.ndarray:
    """The log grid :func:`best_constant_r` searches first: a decade beyond the bins' R each way, m^2."""
    return np.geomspace(r_bins_m2.min() / 10.0, r_bins_m2.max() * 10.0, grid)


def _refine_constant_r(rmse, grid_r: np.ndarray, grid_rmse: np.ndarray) -> float:
    """The best R of the grid, refined between its neighbours by a bounded scalar search."""
    k, grid = int(np.argmin(grid_rmse)), grid_r.size
    lo, hi = np.log(grid_r[max(k - 1, 0)]), np.log(grid_r[min(k + 1, grid - 1)])
    found = optimize.minimize_scalar(lambda s: rmse(np.exp(s)), bounds=(lo, hi), method="bounded",
                                     options={"xatol": 1e-3})
    return float(np.exp(found.x)) if found.fun <= grid_rmse[k] else float(grid_r[k])


#: Runs simulated and filtered at a time: a study's memory is bounded whatever its number
#: of runs (per-run figures are a few numbers each; the runs' time series are not kept).
CHUNK_RUNS = 250
#: Typical number of evaluations of the bounded refinement (for the progress bar's total).
REFINE_PASSES = 12


def _chunk_counts(est: Estimate) -> tuple[dict, float, int]:
    """:meth:`Estimate.counts` of one chunk of runs, with its NIS sum and count (to pool the mean)."""
    nis = est.result.nis
    finite = np.isfinite(nis)
    return ({k: v for k, v in est.counts().items() if k != "mean_nis"}, float(np.sum(nis[finite])),
            int(finite.sum()))


def _joined_counts(chunks: list[tuple[dict, float, int]]) -> dict:
    """The counts of consecutive chunks of runs: sums, and the mean NIS over all of them."""
    total: dict = {}
    for counts, _, _ in chunks:
        for key, value in counts.items():
            total[key] = total.get(key, 0) + value
    n_nis = sum(n for _, _, n in chunks)
    total["mean_nis"] = sum(s for _, s, _ in chunks) / n_nis if n_nis else None
    return total


def _joined(parts: list[Metrics]) -> Metrics:
    """Per-run metrics of consecutive chunks as one set, runs in order (read-only)."""
    if len(parts) == 1:
        return parts[0]
    joined = Metrics(*(np.concatenate([np.asarray(p[i]) for p in parts], axis=-1) for i in range(len(Metrics._fields))))
    for array in joined:
        array.setflags(write=False)
    return joined


class Chunk(NamedTuple):
    """Consecutive runs of a study, simulated, with what their filters need."""

    log: Log
    observations: Observations
    q: np.ndarray | float
    screen: dict


def run_study(config: StudyConfig, progress=None, chunk_runs: int = CHUNK_RUNS) -> StudyResult:
    """The paper's simulation as a Monte Carlo study; see :class:`StudyConfig`.

    The runs are simulated and filtered ``chunk_runs`` at a time, so memory does not grow
    with ``config.runs``; every figure covers all runs (the same per-run values as one
    batch gives). ``log`` and ``estimates`` of the result hold the first chunk's runs (all
    runs, up to ``chunk_runs``). ``progress(done, total)``, if given, is called after each
    chunk of each pass over the runs.
    """
    if config.update is None:
        config = config._replace(update=DEFAULT_UPDATE)
    runs = int(config.runs)
    if runs < 1:
        raise ModelError(f"the study needs at least 1 run, got {runs}")
    rig, scenario = config.rig, config.scenario
    table = config.table if config.table is not None else rig.table
    sensor: SensorCurve = rig.sensor
    robot = isinstance(scenario, RobotScenario)
    if config.q_m2 is not None:
        q, q_source = check_scalar("Q", config.q_m2, positive=True, error=ModelError), "given"
    elif robot:  # from each chunk's commanded velocities
        q, q_source = None, f"q0 + q1 (v dt)^2 with q1 = {DEFAULT_Q1:g}"
    else:
        q, q_source = default_q(rig, scenario), "odometry model's mean-square error growth per step"
    r_bins = bin_r(sensor, table)
    if config.r_conventional_m2 is None:
        r_conv, r_source = pooled_r(sensor, table), "pooled variance of the whole calibration (count-weighted mean of the bins' R)"
    else:
        r_conv, r_source = check_scalar("R", config.r_conventional_m2, positive=True, error=ModelError), "given"
    gate = check_scalar("gate", config.gate, nonnegative=True, error=ModelError)
    in_volts = voltage_rule(sensor, table, config.update)
    if config.initial_std_m is None:
        x0 = p0 = None
    else:
        x0 = scenario.start_m
        p0 = check_scalar("initial_std_m", config.initial_std_m, positive=True, error=ModelError) ** 2
    if config.error_model not in ERROR_MODELS:
        raise ModelError(f"the error model must be one of {', '.join(ERROR_MODELS)}, got {config.error_model!r}")

    def simulate(first: int, stop: int) -> Log:
        return simulate_robot(scenario, rig.sensor, rig.table, config.seed, stop - first, first=first) if robot \
            else simulate_batch(scenario, rig, config.seed, stop - first, first=first)

    fit = None
    if config.tune:
        from ikf.estimation.tuning import scaled_table, tune

        sample = simulate(0, min(TUNE_RUNS, runs))
        fit = tune(Log(sample.time_s, sample.v_odo_mps, sample.voltage_v), sensor, table, x0_m=x0, gate=gate,
                   error_model=config.error_model)
        table = scaled_table(table, fit.r_scale)
        r_bins = bin_r(sensor, table)
        q_source = (f"tuned on the first {min(TUNE_RUNS, runs)} runs (no truth): drive lag {fit.drive_lag_s:.3f} s, "
                    f"q0 {fit.q0_m2:.3g} m^2, q1 {fit.q1:.3g}, R scale {fit.r_scale:.3g}")
        if config.r_conventional_m2 is None:
            r_conv = pooled_r(sensor, table)

    size = int(chunk_runs)
    if size < 1:
        raise ModelError(f"chunk_runs must be at least 1, got {chunk_runs!r}")
    chunks = [(first, min(first + size, runs)) for first in range(0, runs, size)]
    kept: list[Chunk] = []  # the first chunk: all of a study that fits in one

    def chunk(first: int, stop: int) -> Chunk:
        if first == 0 and kept:
            return kept[0]
        log = simulate(first, stop)
        chunk_q = q
        if fit is not None:
            log = Log(log.time_s, lagged_velocity(log.time_s, log.v_odo_mps, fit.drive_lag_s), log.voltage_v,
                      log.x_ref_m, log.r_true_m2, log.notes)
            chunk_q = speed_q(log.v_odo_mps, log.time_s, fit.q0_m2, fit.q1)
        elif q is None:
            chunk_q = speed_q(log.v_odo_mps, log.time_s)
        screen = {"gate": gate, "branch": branch_readings(log.voltage_v, sensor, table) if config.by_prediction
                  else None, "drift": drift_model(log, config.error_model, None if fit is None else fit.drift_q_per_s)}
        return Chunk(log, observe(log.voltage_v, sensor, table), chunk_q, screen)

    def specs_for(log: Log) -> dict[str, FilterSpec]:
        specs = log_filters(sensor, table, r_conv, r_source, update=config.update)
        return {"conventional": specs.pop("conventional"), "proposed": specs.pop("proposed"),
                "oracle": FilterSpec(OracleR(log.r_true_m2), "true noise variance of each reading"), **specs}

    grid_r = constant_r_grid(r_bins)
    grid_sq = np.zeros(grid_r.size)
    # Passes over the chunks: the filters with the grid, then the refinement's (about a
    # dozen; the bar's total is an estimate), then the best constant R's figures.
    total = len(chunks) * (2 + REFINE_PASSES) if len(chunks) > 1 else 1
    done = [0]

    def tick():
        done[0] += 1
        if progress is not None:
            progress(min(done[0], total - 1), total)

    def squared_error(part: Chunk, r, name="constant") -> tuple[float, Estimate]:
        est = estimate(part.log, part.observations, ConstantR(float(r), name), part.q, x0, p0, **part.screen)
        return np.nansum((est.x_hat_m - part.log.x_ref_m) ** 2), est  # NaN: a step without a truth

    parts: dict[str, list[Metrics]] = {}
    estimates: dict[str, Estimate] = {}
    descriptions, counts = {}, {}
    for first, stop in chunks:
        part = chunk(first, stop)
        log = part.log
        if first == 0:
            kept.append(part)
        specs = specs_for(log)
        runs_of = [(name, spec, part.screen) for name, spec in specs.items()]
        if gate > 0:  # the gate's value, measured on the same runs
            runs_of += [(f"{name}_no_gate", specs[name]._replace(description=specs[name].description + ", no gate"),
                         dict(part.screen, gate=0.0)) for name in ("conventional", "proposed", "oracle")]
        for name, spec, options in runs_of:
            est = estimate(log, part.observations, spec.model, part.q, x0, p0, **options,
                           voltage=in_volts if name in ("proposed", "proposed_no_gate") else None)
            parts.setdefault(name, []).append(compute_metrics(est.x_hat_m, log.x_ref_m, est.observations.bin,
                                                              table.n_bins, est.result.observed))
            counts.setdefault(name, []).append(_chunk_counts(est))
            descriptions[name] = (spec.description, spec.r_m2)
            if name == "proposed":  # dead reckoning from the same start
                parts.setdefault("dead_reckoning", []).append(dead_reckoning_summary(est, log, table.n_bins).metrics)
            if first == 0:
                estimates[name] = est
        grid_sq += [squared_error(part, r)[0] for r in grid_r]
        tick()
    filters = {name: FilterSummary(name, *descriptions[name], _joined(parts[name]), _joined_counts(counts[name]))
               for name in descriptions}
    filters["dead_reckoning"] = FilterSummary("dead_reckoning", "odometry alone, from the same start", None,
                                              _joined(parts["dead_reckoning"]))
    n_values = kept[0].log.n_steps * runs

    def rmse(r: float) -> float:  # over all runs, one chunk at a time
        total_sq = 0.0
        for first, stop in chunks:
            total_sq += squared_error(chunk(first, stop), r)[0]
            if len(chunks) > 1:
                tick()
        return float(np.sqrt(total_sq / n_values))

    grid_rmse = np.sqrt(grid_sq / n_values)
    best_r = _refine_constant_r(rmse, grid_r, grid_rmse)
    best_parts = []
    for first, stop in chunks:
        part = chunk(first, stop)
        est = squared_error(part, best_r, "best_constant")[1]
        best_parts.append(compute_metrics(est.x_hat_m, part.log.x_ref_m, est.observations.bin, table.n_bins,
                                          est.result.observed))
        if first == 0:
            estimates["best_constant"] = est
        if len(chunks) > 1:
            tick()
    if progress is not None:
        progress(total, total)
    best = FilterSummary("best_constant", f"constant R = {best_r:.4g} m^2 (lowest RMSE on these runs)", best_r,
                         _joined(best_parts))
    return StudyResult(config, float(np.median(kept[0].q)), q_source, r_conv, r_source, r_bins, filters, best,
                       (grid_r, grid_rmse), kept[0].log, estimates)


def dead_reckoning_summary(est: Estimate, log: Log, n_bins: int) -> "FilterSummary":
    """Odometry alone from the same start as ``est``, as a filter summary."""
    return FilterSummary("dead_reckoning", "odometry alone, from the same start", None,
                         compute_metrics(est.x_dr_m, log.x_ref_m, est.observations.bin, n_bins,
                                         np.zeros(est.x_dr_m.shape, dtype=bool)))


class ReplayResult(NamedTuple):
    """A recorded log through both filters (and dead reckoning, with a truth column).

    ``warnings`` say what the log looks like it needs (an ambiguous start, a velocity
    that points the wrong way), one line each; ``start`` is the robust start used (None
    when ``x0`` was given).
    """

    log: Log
    q_m2: float
    q_source: str
    r_conventional_m2: float
    r_source: str
    estimates: dict[str, Estimate]
    filters: dict[str, FilterSummary] | None
    warnings: tuple[str, ...] = ()
    start: Start | None = None
    gate: float = DEFAULT_GATE
    error_model: str = "random-walk"
    update: str = DEFAULT_UPDATE

    def final_drift(self) -> dict | None:
        """With a two-state error model: each filter's drift estimate at the end of the log."""
        if self.error_model == "random-walk":
            return None
        return {name: float(np.asarray(e.result.drift.drift_post)[-1]) for name, e in self.estimates.items()}

    def to_json(self) -> dict:
        out = {
            "error_model": self.error_model,
            "update": self.update,
            "q_m2": self.q_m2, "q_source": self.q_source,
            "r_conventional_m2": self.r_conventional_m2, "r_conventional_source": self.r_source,
            "steps": self.log.n_steps,
            "missed_readings": self.estimates["proposed"].observations.missed_counts(),
            "gate": self.gate or None,
            "counts": {name: e.counts() for name, e in self.estimates.items()},
            "warnings": list(self.warnings),
            "paper_table2_cm": PAPER_TABLE2_CM,
        }
        if self.final_drift() is not None:
            out["final_drift"] = self.final_drift()
        if self.start is not None:
            out["start"] = {"x0_m": float(self.start.x0_m), "p0_m2": float(self.start.p0_m2),
                            "agreeing": float(self.start.agreeing)}
        if self.filters is not None:
            out["filters"] = {name: s.to_json() for name, s in self.filters.items()}
            out["scored_steps"] = int(np.isfinite(self.log.x_ref_m).sum())  # the steps with a truth
        return out

    def to_columns(self) -> dict[str, np.ndarray]:
        """Per step: the readings as the filters saw them and each filter's estimate (``ikf run -o``)."""
        log, prop = self.log, self.estimates["proposed"]
        columns = {"time_s": log.time_s, "voltage_v": log.voltage_v, "ir_distance_m": prop.observations.distance_m,
                   "bin": prop.observations.bin, "observed": prop.result.observed, "x_dr_m": prop.x_dr_m}
        for name in ("conventional", "proposed"):
            columns[f"x_hat_{name}_m"] = self.estimates[name].x_hat_m
            columns[f"sigma_{name}_m"] = self.estimates[name].sigma_m
        for name in ("conventional", "proposed"):
            columns[f"gain_{name}"] = self.estimates[name].result.gain
        for name in ("conventional", "proposed"):
            status = self.estimates[name].result.status
            if status is not None:  # 0 used, 1 missed, 2 not observable, 3 off branch, 4 fold-back, 5 gated
                columns[f"status_{name}"] = status
        if log.x_ref_m is not None:
            columns["truth_m"] = log.x_ref_m
        return columns

    def to_pandas(self):
        """:meth:`to_columns` as a :class:`pandas.DataFrame` indexed by ``time_s`` (needs pandas)."""
        from ikf.text import pandas_module

        pandas = pandas_module()
        return pandas.DataFrame(self.to_columns()).set_index("time_s")


#: A given ``--x0`` this far from the start the first readings agree on (at least this many of
#: the start's standard deviations, and at least :data:`X0_DISAGREE_MIN_M`) is refused.
X0_DISAGREE_SIGMA = 5.0
X0_DISAGREE_MIN_M = 0.2
#: Dead reckoning that spans more than this many times the sensors' farthest range is not a velocity.
MAX_TRAVEL_RANGES = 10.0


def check_readings_usable(readings, observations: Observations, sensor: SensorCurve, who: str = "the log") -> None:
    """Refuse a single run none of whose (finite) readings the model can invert.

    Every reading outside the model's span on its valid branch is a model in another unit
    (calibrated in mV or ADC counts, the log in V, or the reverse) or of another sensor, more
    often than a target out of range for the whole log.
    """
    readings = np.asarray(readings, dtype=float)
    finite = np.isfinite(readings)
    if readings.ndim != 1 or not finite.any() or observations.used.any():
        return
    lo, hi = sensor.voltage_span_v
    raise LogError(f"no reading of {who} is usable: they span {readings[finite].min():.4g} to "
                   f"{readings[finite].max():.4g}, the model's branch {lo:.4g} to {hi:.4g} {sensor.unit}: a model "
                   "calibrated in another unit (V, mV, ADC counts) or for another sensor? calibrate the model "
                   "from readings in the log's unit")


def check_given_start(x0_m, start: Start | None, observations: Observations, time_s, span_m,
                      source: str = "the first readings") -> str | None:
    """A warning for a given start ``x0_m`` far from the start the first readings agree on.

    ``start`` is :func:`robust_start`'s (None, or ambiguous: nothing is checked). A start
    beyond :data:`X0_DISAGREE_SIGMA` of its standard deviation (and
    :data:`X0_DISAGREE_MIN_M`) leaves the predictions off the sensor's branch or far from
    its readings: the filter may then reject the readings and give dead reckoning from a
    wrong start. It is a warning, not an error: the readings may be the ones at fault (the
    target in the fold-back region at the start, another sensor's column). A start beyond
    the branch ``span_m`` (L_min, L_max) is not checked when most of the first
    :data:`START_WINDOW_S` seconds' readings say so (too far, or folded back): the few that
    fall on the branch are noise.

    Raises
    ------
    LogError
        For a start beyond :data:`~ikf.models.calibration.MAX_PLAUSIBLE_DISTANCE_M` while the
        readings agree on a plausible one: an ``--x0`` in centimetres or millimetres.
    """
    from ikf.models.calibration import MAX_PLAUSIBLE_DISTANCE_M

    if start is None or start.warnings or np.ndim(start.x0_m) != 0 or float(start.agreeing) < 0.5:
        return None
    x0, centre = float(x0_m), float(start.x0_m)
    status = np.asarray(observations.status)[np.asarray(time_s) - time_s[0] <= START_WINDOW_S]
    status = status[status != NOT_FINITE]
    beyond = {True: (TOO_FAR, OUT_OF_SPAN), False: (NEAR_END,)}
    if (x0 > span_m[1] or x0 < span_m[0]) and status.size and np.isin(status, beyond[x0 > span_m[1]]).mean() > 0.5:
        return None
    limit = max(X0_DISAGREE_SIGMA * float(np.sqrt(start.p0_m2)), X0_DISAGREE_MIN_M)
    if abs(x0 - centre) <= limit:
        return None
    if abs(x0) > MAX_PLAUSIBLE_DISTANCE_M:
        raise LogError(f"--x0 {x0:g} m is {abs(x0 - centre):.2f} m from the {centre:.3f} m that {source} agree on "
                       "(centimetres? --x0 is in m): give it in metres, or leave out --x0 to start there")
    return (f"--x0 {x0:g} m is {abs(x0 - centre):.2f} m from the {centre:.3f} m that {source} agree on: if the "
            "filters reject most readings, leave out --x0 to start there (or check the start and the column)")


def check_travel(log, far_m: float) -> None:
    """Refuse a velocity column whose dead reckoning spans far more than the sensors can see.

    A position, an encoder count or a cumulative distance given as the velocity integrates
    to tens or hundreds of metres on a rig whose sensor sees ``far_m`` at most.
    """
    travel = dead_reckoning(log.time_s, log.v_odo_mps, 0.0, 0)
    span = float(np.max(np.ptp(travel, axis=0)))
    limit = MAX_TRAVEL_RANGES * max(float(far_m), 1.0)
    if span > limit:
        raise LogError(f"the velocity integrates to a travel of {span:.3g} m, over {MAX_TRAVEL_RANGES:g} times "
                       f"the sensor's range ({float(far_m):.3g} m): is the column a position or an encoder "
                       "count? --velocity takes a velocity in m/s (--velocity-scale S to convert one; --trust-units "
                       "accepts it)")


#: A velocity whose integral correlates with the sensor's range below this points the wrong way.
WRONG_DIRECTION_CORRELATION = -0.5


def direction_warning(log: Log, observations: Observations) -> str | None:
    """A warning when the odometry's integral is anti-correlated with the range the sensor sees.

    Over the usable readings: a correlation below :data:`WRONG_DIRECTION_CORRELATION`
    (the robot moves away while the velocity says towards, or the other way) means the
    velocity's sign is wrong for the sensor's axis.
    """
    travel = dead_reckoning(log.time_s, log.v_odo_mps, 0.0, 0)
    used = observations.used
    if used.ndim != 1 or used.sum() < 10:
        return None
    a, b = travel[used], observations.distance_m[used]
    if np.std(a) == 0 or np.std(b) == 0:
        return None
    corr = float(np.corrcoef(a, b)[0, 1])
    if corr < WRONG_DIRECTION_CORRELATION:
        return (f"the velocity points the wrong way: its integral is anti-correlated with the IR range "
                f"(correlation {corr:.2f}); use --velocity-scale -1 if it is positive towards the sensor, "
                f"or check that the column is the model's sensor (a rising reading given to a falling curve, "
                f"or the reverse, reads backwards)")
    return None


#: How fast the IR range may change against the velocity's integral (the ratio of the two):
#: a drive reaches 0.8-0.9 of its commanded speed, a measured wheel speed about 1 (slip makes
#: it less, never much more); beyond these the model is another sensor's (a GP2Y0A02YK0F's
#: curve read on a GP2Y0A21YK gives 1.7, the reverse 0.4) or the velocity is in another unit.
RATE_RANGE = (0.6, 1.35)
#: Usable readings a rate needs (Theil-Sen's slope over at most RATE_SAMPLES of them).
RATE_MIN_READINGS = 50
#: Below this share of the readings a model can read used by the filter, the rate is not
#: measured but said: the model may fit nothing (another sensor's) or the start be wrong.
RATE_MIN_USED_SHARE = 0.05
RATE_SAMPLES = 1000
#: Below this correlation of range and travel the rate says nothing (too little motion).
RATE_MIN_CORRELATION = 0.5


def range_rate(time_s, v_odo_mps, z_m, observed) -> float | None:
    """How fast the range a sensor reads changes against the velocity's integral: the Theil-Sen
    slope of the distances a filter used on the dead-reckoned travel, over the readings it used.

    ``z_m`` are the filter's measurements of its error (dead-reckoned minus measured
    distance) and ``observed`` where it used one (shape (T,)): the readings its screening by
    prediction kept, so that neither fold-back misreads nor a floor beyond the far end (which
    the readings' noise carries onto the branch's last centimetres) weigh in; the slope is
    robust to the spikes left. None for too few used readings or too little motion to tell.
    """
    observed = np.asarray(observed, dtype=bool)
    if observed.ndim != 1 or observed.sum() < RATE_MIN_READINGS:
        return None
    travel = dead_reckoning(time_s, v_odo_mps, 0.0, 0)[observed]
    distance = travel - np.asarray(z_m)[observed]  # the measured distance, less the start
    if np.std(travel) == 0 or np.std(distance) == 0 or np.corrcoef(travel, distance)[0, 1] < RATE_MIN_CORRELATION:
        return None
    pick = np.linspace(0, travel.size - 1, min(travel.size, RATE_SAMPLES)).astype(int)
    return float(stats.theilslopes(distance[pick], travel[pick])[0])


#: Without a filter's used readings, readings within this many noise stds of the reading at
#: either end of the branch are left out of the rate: beyond its far end a sensor reads its
#: floor, which its noise carries onto the branch's last centimetres whatever the distance.
RATE_END_MARGIN = 3.0


def sensor_rate(log: Log, observations: Observations, sensor: SensorCurve, table: NoiseTable,
                result: FilterResult | None = None) -> float | None:
    """:func:`range_rate` of a sensor: in the readings a filter's pass ``result`` (in distance)
    judged on the branch, used or rejected by the gate (not those its prediction put off the
    branch: fold-back misreads, a floor beyond the far end; keeping the gated ones keeps a
    wrong model's readings the filter refused), or where those are too few to tell (a
    velocity in another unit sends the prediction off the branch), in its usable readings
    more than :data:`RATE_END_MARGIN` noise stds inside the readings at the branch's ends.
    ``result`` needs ``z``, ``observed`` and ``status`` of shape (T,)."""
    if result is not None:
        judged = result.observed if result.status is None else np.isin(result.status, (USED, GATED))
        rate = range_rate(log.time_s, log.v_odo_mps, result.z, judged & np.isfinite(result.z))
        if rate is not None:
            return rate
    used = observations.used
    if used.ndim != 1:
        return None
    low, high = np.sort(sensor.voltage(np.array(sensor.distance_span_m)))
    margin_low, margin_high = RATE_END_MARGIN * table.nearest_std(np.array([low, high]))
    with np.errstate(invalid="ignore"):
        inside = used & (log.voltage_v > low + margin_low) & (log.voltage_v < high - margin_high)
    travel = dead_reckoning(log.time_s, log.v_odo_mps, 0.0, 0)
    return range_rate(log.time_s, log.v_odo_mps, travel - np.nan_to_num(observations.distance_m), inside)


def few_used_warning(observations: Observations, result: FilterResult | None, who: str,
                     model_option: str) -> str | None:
    """A warning when a filter's pass ``result`` used under :data:`RATE_MIN_USED_SHARE` of the
    (at least :data:`RATE_MIN_READINGS`) readings the model can read: nothing to measure a rate on,
    and a model that fits nothing should not pass in silence. ``who`` names the filter in the
    message, ``model_option`` the option that gives its model."""
    usable = int(np.sum(observations.used)) if observations.used.ndim == 1 else 0
    used = 0 if result is None else int(np.sum(result.observed))
    if usable < RATE_MIN_READINGS or used >= RATE_MIN_USED_SHARE * usable:
        return None
    return (f"{who} used {used} of the {usable} readings the model can read (the prediction put the rest off its "
            f"branch): a model for another sensor ({model_option}), a wrong --x0, or a target that stayed out of "
            "the sensor's range?")


#: Share of a log's steps that a filter may spend locked out of its sensor (see
#: :func:`locked_out_warning`) before the run warns.
LOCKED_OUT_SHARE = 0.2


def locked_out_warning(estimate_: Estimate, time_s: np.ndarray, span_m, default_q: bool) -> str | None:
    """A warning when the filter could not take a reading on more than :data:`LOCKED_OUT_SHARE`
    of the steps because its prior had grown wider than the sensor's valid range ``span_m``:
    a prediction must lie :data:`~ikf.core.kalman.NEAR_MARGIN_SIGMA` prior stds inside the
    range's near end, which no prediction does once that many stds exceed the range (after a
    stretch beyond it on dead reckoning alone). The filter then follows dead reckoning to
    the end. A smaller process noise (``default_q``: the default's, which ``ikf tune`` fits
    from the log) lets it take readings again, which helps only where the readings beyond the
    range do not pass for readings near its far end."""
    result = estimate_.result
    if result.status is None or result.status.ndim != 1 or result.drift is not None:
        return None
    wide = NEAR_MARGIN_SIGMA * np.sqrt(result.p_prior) > span_m[1] - span_m[0]
    locked = (result.status == NOT_OBSERVABLE) & wide
    if locked.mean() <= LOCKED_OUT_SHARE:
        return None
    first = int(np.argmax(locked))
    tune = "`ikf tune`, then `ikf run --tuned`" if default_q else "--q, --q1"
    return (f"the {estimate_.name} filter took no reading on {locked.mean():.0%} of the steps (from "
            f"{time_s[first] - time_s[0]:.1f} s on): its uncertainty ({NEAR_MARGIN_SIGMA:g} sigma up to "
            f"{NEAR_MARGIN_SIGMA * np.sqrt(np.nanmax(result.p_prior)):.2f} m) grew wider than the sensor's range "
            f"({span_m[0]:.3f}-{span_m[1]:.3f} m) while the target was beyond it, and it followed dead reckoning; "
            f"a smaller process noise ({tune}) lets it take readings again, but beyond its range the sensor reads "
            "as near its far end: on a course much longer than the range, fuse a longer-range sensor (--sensor)")


def rate_warning(log: Log, observations: Observations, sensor: SensorCurve, table: NoiseTable,
                 result: FilterResult | None = None) -> str | None:
    """A warning when the IR range changes much faster or slower than the velocity's integral
    (outside :data:`RATE_RANGE`; :func:`sensor_rate`): a model calibrated for another sensor,
    or a velocity in another unit, both of which the filters would follow silently."""
    rate = sensor_rate(log, observations, sensor, table, result)
    if rate is None:
        return few_used_warning(observations, result, "the filters", "--table")
    if RATE_RANGE[0] <= rate <= RATE_RANGE[1]:
        return None
    return (f"the IR range changes {rate:.2f} times as fast as the velocity's integral (a drive's scale error "
            f"keeps it within {RATE_RANGE[0]:g}-{RATE_RANGE[1]:g}): is the model this sensor's own (--table: a model "
            f"`ikf calibrate` made of this sensor), and is the velocity in m/s (--velocity-scale)?")


class LogCheck(NamedTuple):
    """What :func:`check_log` found in a one-sensor log, and what it computed on the way.

    Attributes
    ----------
    observations : Observations
        The readings as the filters see them (:func:`~ikf.core.noise.observe`).
    branch : BranchReadings or None
        The readings on either branch (:func:`~ikf.core.noise.branch_readings`), for the screening by
        prediction; None without it.
    start : Start or None
        :func:`robust_start`'s start, without a given ``x0_m``.
    warnings : tuple of str
        An ambiguous start, a given start far from the readings', a velocity pointing the wrong way.
    wrong_way : bool
        The velocity points the wrong way (:func:`direction_warning`): no rate to measure then.
    """

    observations: Observations
    branch: BranchReadings | None
    start: Start | None
    warnings: tuple[str, ...]
    wrong_way: bool = False


def check_log(log: Log, sensor: SensorCurve, table: NoiseTable, x0_m: float | None = None,
              by_prediction: bool = True) -> LogCheck:
    """The checks of a one-sensor log against its model that ``ikf run`` and ``ikf tune`` both make.

    Refuses a truth or readings in another unit (:func:`~ikf.models.calibration.check_units`;
    readings in the model's own unit, a ranger's m or cm, an IR sensor's raw counts: only a model
    in volts has its readings checked as volts), a log none of whose readings the model can
    invert (:func:`check_readings_usable`) and an ``x0_m`` in centimetres
    (:func:`check_given_start`); passes on the log's ``notes`` (rows its file reader skipped, a
    clock unwrapped) as warnings; warns of an ambiguous start, a given start far from the first
    readings' and a velocity pointing the wrong way (:func:`direction_warning`); the filters,
    once run, add :func:`rate_warning`.

    Raises
    ------
    LogError
    """
    check_units(log.x_ref_m, None, LogError)
    if sensor.form != "linear" and sensor.unit == "V":
        try:
            check_units(None, log.voltage_v, LogError)
        except LogError as exc:  # a rig's raw ADC counts or millivolts, given a model in volts
            raise LogError(exc.message.replace("look like millivolts: ikf expects V", "look like millivolts or ADC "
                           "counts, but the model (--table) reads volts: give --table a model that `ikf calibrate` "
                           "made from readings in the log's unit (it keeps counts and millivolts as they are), or "
                           "convert the column to V")) from None
    observations = observe(log.voltage_v, sensor, table)
    branch = branch_readings(log.voltage_v, sensor, table) if by_prediction else None
    check_readings_usable(log.voltage_v, observations, sensor)
    warnings = list(log.notes)  # what reading the log's file did (rows skipped, a clock unwrapped)
    start = None
    if x0_m is None:
        start = robust_start(log, observations, BinnedR.from_table(sensor, table).r_sequence(observations),
                             None if branch is None else branch.near_distance_m)
        warnings += start.warnings
    elif observations.used.ndim == 1 and observations.used.any():
        given = check_given_start(x0_m, robust_start(log, observations,
                                                     BinnedR.from_table(sensor, table).r_sequence(observations),
                                                     None if branch is None else branch.near_distance_m),
                                  observations, log.time_s, sensor.distance_span_m)
        if given:
            warnings.append(given)
    wrong = direction_warning(log, observations)
    if wrong:
        warnings.append(wrong)
    return LogCheck(observations, branch, start, tuple(warnings), wrong is not None)


def replay(log: Log, sensor: SensorCurve, table: NoiseTable, *, q_m2: float | None = None,
           r_conventional_m2: float | None = None, x0_m: float | None = None,
           p0_m2: float | None = None, gate: float = DEFAULT_GATE, by_prediction: bool = True,
           q1: float = DEFAULT_Q1, q0_m2: float | None = None, error_model: str = "random-walk",
           drive_lag_s: float = 0.0, r_rule: str = "per-bin", update: str | None = None,
           drift_q_per_s: float | None = None) -> ReplayResult:
    """Run a recorded log through the conventional and proposed filters.

    Without a truth the odometry's error growth cannot be measured, so Q defaults to the
    speed-dependent ``q0 + q1 (v dt)^2`` (:func:`speed_q`: ``q0`` from the default
    odometer's velocity noise at the log's median step, ``q1`` for a commanded velocity's
    scale error); R defaults to the pooled variance. Without ``x0_m`` the start is
    :func:`robust_start`'s. Readings are screened by the prediction and, with ``gate`` > 0,
    by the innovation gate. ``error_model`` (``--model``) adds a drift state to the error
    (:data:`ERROR_MODELS`); the paper's random walk is the default because it did best on
    the robot scenario's Monte Carlo study (a drive's lag is not a scale error).
    ``drive_lag_s`` (``--drive-lag``) passes a commanded velocity through the drive's
    first-order lag before dead reckoning (:func:`~ikf.core.odometry.lagged_velocity`);
    ``r_rule`` (``--r-rule``) is the proposed filter's R rule (:data:`R_RULES`); ``update``
    (``--update``) its update (:data:`UPDATES`; default :data:`DEFAULT_UPDATE`, with any error
    model); ``drift_q_per_s`` the drift state's random-walk variance per second (default:
    :data:`DRIFT_PRIORS`'s; a fit of ``ikf tune --model`` has its own).
    """
    if update is None:
        update = DEFAULT_UPDATE
    if drive_lag_s:
        log = Log(log.time_s, lagged_velocity(log.time_s, log.v_odo_mps, drive_lag_s), log.voltage_v, log.x_ref_m,
                  log.r_true_m2, log.notes)
    checked = check_log(log, sensor, table, x0_m, by_prediction)
    observations, branch, start = checked.observations, checked.branch, checked.start
    if q_m2 is None:
        q = speed_q(log.v_odo_mps, log.time_s, q0_m2, check_scalar("q1", q1, nonnegative=True, error=ModelError))
        q_source = f"q0 + q1 (v dt)^2, q0 = {float(q.min()):.3g} m^2, q1 = {q1:g}"
    else:
        q, q_source = check_scalar("Q", q_m2, positive=True, error=ModelError), "given"
    if r_conventional_m2 is None:
        r_conv, r_source = pooled_r(sensor, table), "pooled variance of the noise table"
    else:
        r_conv, r_source = check_scalar("R", r_conventional_m2, positive=True, error=ModelError), "given"
    specs = log_filters(sensor, table, r_conv, r_source, r_rule, update)
    drift = drift_model(log, error_model, drift_q_per_s)
    in_volts = voltage_rule(sensor, table, update, r_rule)
    estimates = {name: estimate(log, observations, spec.model, q, x0_m, p0_m2, gate=gate, branch=branch,
                                start=start, drift=drift, voltage=in_volts if name == "proposed" else None)
                 for name, spec in specs.items()}
    filters = None
    if log.x_ref_m is not None:
        filters = {name: summarise(name, spec.description, estimates[name], log, table.n_bins, spec.r_m2)
                   for name, spec in specs.items()}
        filters["dead_reckoning"] = dead_reckoning_summary(estimates["proposed"], log, table.n_bins)
    # How fast the readings the conventional filter used (in distance) follow the travel.
    rate = None if checked.wrong_way else rate_warning(log, observations, sensor, table,
                                                       estimates["conventional"].result)
    locked = locked_out_warning(estimates["proposed"], log.time_s, sensor.distance_span_m,
                                q_m2 is None and q0_m2 is None and q1 == DEFAULT_Q1) if by_prediction else None
    warned = tuple(w for w in (rate, locked) if w)
    return ReplayResult(log, float(np.median(q)), q_source, r_conv, r_source, estimates, filters,
                        checked.warnings + warned, start, gate, error_model, update)
