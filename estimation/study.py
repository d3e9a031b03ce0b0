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
from scipy import optimize

from ikf.core.checks import check_scalar
from ikf.core.errors import LogError, ModelError
from ikf.estimation.filtering import FilterResult, filter_pass
from ikf.estimation.metrics import METRIC_NAMES, Interval, Metrics, compute_metrics, mean_interval
from ikf.core.noise import BinnedR, ConstantR, NoiseModel, Observations, OracleR, bin_r, observe, pooled_r
from ikf.models.calibration import check_units
from ikf.models.log import Log
from ikf.core.noise_table import NoiseTable
from ikf.core.odometry import OdometryParams, dead_reckoning, odometry_step_variance
from ikf.models.rig import RigParams, simulate_batch, trajectory
from ikf.core.scenarios import PaperScenario
from ikf.core.sensor import SensorCurve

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


def estimate(log: Log, observations: Observations, model: NoiseModel, q_m2: float,
             x0_m: float | None = None, p0_m2: float | None = None) -> Estimate:
    """Filter a log with one noise model.

    Dead reckoning starts from ``x0_m`` at the first step, or, by default, from the
    first usable IR reading. In that case the start position *is* that reading: its
    error variance is the reading's R, which is the prior's default, and the reading
    itself is not used again as a measurement (that would count it twice). ``p0_m2``
    sets the prior variance; with a given ``x0_m`` its default is the R of the first
    usable reading (a start as uncertain as one reading).

    Raises
    ------
    LogError
        If no reading of a run is usable and no ``x0_m`` is given.
    """
    used = observations.used
    if x0_m is None:
        if not used.any(axis=0).all():
            raise LogError("no IR reading is usable (all outside the calibrated span, off the "
                           "sensor's valid branch or NaN): give the start position x0")
        anchor = np.argmax(used, axis=0)
        x0 = observations.distance_m[anchor] if used.ndim == 1 else np.take_along_axis(
            observations.distance_m, anchor[None], axis=0)[0]
    else:
        anchor = 0
        x0 = check_scalar("x0", x0_m)
    r = model.r_sequence(observations)
    first_used = np.argmax(used, axis=0)
    if p0_m2 is None:
        p0 = r[first_used] if r.ndim == 1 else np.take_along_axis(r, first_used[None], axis=0)[0]
        p0 = np.where(np.isfinite(p0), p0, np.nanmedian(r))
    else:
        p0 = check_scalar("p0", p0_m2, positive=True)
    if x0_m is None:  # the anchor reading became the start position: not a measurement too
        r = r.copy()
        if r.ndim == 1:
            r[anchor] = np.nan
        else:
            r[anchor, np.arange(r.shape[1])] = np.nan
    x_dr = dead_reckoning(log.time_s, log.v_odo_mps, x0, anchor)
    rule = getattr(model, "prediction_rule", None)
    result = filter_pass(x_dr - observations.distance_m, r, q_m2, 0.0, p0,
                         r_by_prediction=None if rule is None else (x_dr, *rule))
    x_hat = x_dr - result.err_post
    for array in (x_hat, x_dr):
        array.setflags(write=False)
    return Estimate(model.name, x_hat, x_dr, result, observations)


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
        return out


def summarise(name: str, description: str, est: Estimate, log: Log, n_bins: int,
              r_m2: float | None = None) -> FilterSummary:
    """Metrics of an estimate against the log's reference position."""
    if log.x_ref_m is None:
        raise LogError("metrics need a reference (truth) position column")
    metrics = compute_metrics(est.x_hat_m, log.x_ref_m, est.observations.bin, n_bins, est.result.observed)
    return FilterSummary(name, description, r_m2, metrics)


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
    """

    rig: RigParams
    scenario: PaperScenario = PaperScenario()
    runs: int = 200
    seed: int = 0
    q_m2: float | None = None
    r_conventional_m2: float | None = None
    table: NoiseTable | None = None
    initial_std_m: float | None = 0.01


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
        import pandas

        return pandas.DataFrame(self.to_columns())


class FilterSpec(NamedTuple):
    """A filter to run: its noise model, a description for tables, its constant R if any."""

    model: NoiseModel
    description: str
    r_m2: float | None = None


def log_filters(sensor: SensorCurve, table: NoiseTable, r_conventional_m2: float,
                r_source: str) -> dict[str, FilterSpec]:
    """The filters every log is run through: conventional, proposed, the paper's literal rule."""
    return {
        "conventional": FilterSpec(ConstantR(r_conventional_m2),
                                   f"constant R = {r_conventional_m2:.4g} m^2 ({r_source})", r_conventional_m2),
        "proposed": FilterSpec(BinnedR.from_table(sensor, table), "R of the voltage bin the filter predicts"),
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


def _constant_rmse(log, observations, q, r, x0, p0):
    est = estimate(log, observations, ConstantR(float(r)), q, x0, p0)
    return float(np.sqrt(np.mean((est.x_hat_m - log.x_ref_m) ** 2)))


def best_constant_r(log: Log, observations: Observations, q_m2: float, r_bins_m2: np.ndarray,
                    x0_m: float | None = None, p0_m2: float | None = None, grid: int = 25) -> tuple[float, np.ndarray, np.ndarray]:
    """The constant R (m^2) with the lowest RMSE over the runs: a log grid, then refined.

    Returns
    -------
    best_r : float
    grid_r, grid_rmse : ndarray, shape (grid,)
    """
    grid_r = constant_r_grid(r_bins_m2, grid)
    rmse = lambda r: _constant_rmse(log, observations, q_m2, r, x0_m, p0_m2)  # noqa: E731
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


def _joined(parts: list[Metrics]) -> Metrics:
    """Per-run metrics of consecutive chunks as one set, runs in order (read-only)."""
    if len(parts) == 1:
        return parts[0]
    joined = Metrics(*(np.concatenate([np.asarray(p[i]) for p in parts], axis=-1) for i in range(len(Metrics._fields))))
    for array in joined:
        array.setflags(write=False)
    return joined


def run_study(config: StudyConfig, progress=None, chunk_runs: int = CHUNK_RUNS) -> StudyResult:
    """The paper's simulation as a Monte Carlo study; see :class:`StudyConfig`.

    The runs are simulated and filtered ``chunk_runs`` at a time, so memory does not grow
    with ``config.runs``; every figure covers all runs (the same per-run values as one
    batch gives). ``log`` and ``estimates`` of the result hold the first chunk's runs (all
    runs, up to ``chunk_runs``). ``progress(done, total)``, if given, is called after each
    chunk of each pass over the runs.
    """
    runs = int(config.runs)
    if runs < 1:
        raise ModelError(f"the study needs at least 1 run, got {runs}")
    rig, scenario = config.rig, config.scenario
    table = config.table if config.table is not None else rig.table
    sensor: SensorCurve = rig.sensor
    if config.q_m2 is None:
        q, q_source = default_q(rig, scenario), "odometry model's mean-square error growth per step"
    else:
        q, q_source = check_scalar("Q", config.q_m2, positive=True, error=ModelError), "given"
    r_bins = bin_r(sensor, table)
    if config.r_conventional_m2 is None:
        r_conv, r_source = pooled_r(sensor, table), "pooled variance of the whole calibration (count-weighted mean of the bins' R)"
    else:
        r_conv, r_source = check_scalar("R", config.r_conventional_m2, positive=True, error=ModelError), "given"
    if config.initial_std_m is None:
        x0 = p0 = None
    else:
        x0 = scenario.start_m
        p0 = check_scalar("initial_std_m", config.initial_std_m, positive=True, error=ModelError) ** 2

    size = int(chunk_runs)
    if size < 1:
        raise ModelError(f"chunk_runs must be at least 1, got {chunk_runs!r}")
    chunks = [(first, min(first + size, runs)) for first in range(0, runs, size)]
    kept = []  # the first chunk's (log, observations): all of a study that fits in one

    def chunk(first: int, stop: int) -> tuple[Log, Observations]:
        if first == 0 and kept:
            return kept[0]
        log = simulate_batch(scenario, rig, config.seed, stop - first, first=first)
        return log, observe(log.voltage_v, sensor, table)

    def specs_for(log: Log) -> dict[str, FilterSpec]:
        specs = log_filters(sensor, table, r_conv, r_source)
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

    def squared_error(log, observations, r, name="constant") -> tuple[float, Estimate]:
        est = estimate(log, observations, ConstantR(float(r), name), q, x0, p0)
        return np.sum((est.x_hat_m - log.x_ref_m) ** 2), est

    parts: dict[str, list[Metrics]] = {}
    estimates: dict[str, Estimate] = {}
    for first, stop in chunks:
        log, observations = chunk(first, stop)
        if first == 0:
            kept.append((log, observations))
        for name, spec in specs_for(log).items():
            est = estimate(log, observations, spec.model, q, x0, p0)
            parts.setdefault(name, []).append(compute_metrics(est.x_hat_m, log.x_ref_m, est.observations.bin,
                                                              table.n_bins, est.result.observed))
            if first == 0:
                estimates[name] = est
        grid_sq += [squared_error(log, observations, r)[0] for r in grid_r]
        tick()
    specs = specs_for(kept[0][0])
    filters = {name: FilterSummary(name, spec.description, spec.r_m2, _joined(parts[name]))
               for name, spec in specs.items()}
    n_values = kept[0][0].n_steps * runs

    def rmse(r: float) -> float:  # over all runs, one chunk at a time
        total_sq = 0.0
        for first, stop in chunks:
            total_sq += squared_error(*chunk(first, stop), r)[0]
            if len(chunks) > 1:
                tick()
        return float(np.sqrt(total_sq / n_values))

    grid_rmse = np.sqrt(grid_sq / n_values)
    best_r = _refine_constant_r(rmse, grid_r, grid_rmse)
    best_parts = []
    for first, stop in chunks:
        log, observations = chunk(first, stop)
        est = squared_error(log, observations, best_r, "best_constant")[1]
        best_parts.append(compute_metrics(est.x_hat_m, log.x_ref_m, est.observations.bin, table.n_bins,
                                          est.result.observed))
        if first == 0:
            estimates["best_constant"] = est
        if len(chunks) > 1:
            tick()
    if progress is not None:
        progress(total, total)
    best = FilterSummary("best_constant", f"constant R = {best_r:.4g} m^2 (lowest RMSE on these runs)", best_r,
                         _joined(best_parts))
    return StudyResult(config, q, q_source, r_conv, r_source, r_bins, filters, best,
                       (grid_r, grid_rmse), kept[0][0], estimates)


class ReplayResult(NamedTuple):
    """A recorded log through both filters (and dead reckoning, with a truth column)."""

    log: Log
    q_m2: float
    q_source: str
    r_conventional_m2: float
    r_source: str
    estimates: dict[str, Estimate]
    filters: dict[str, FilterSummary] | None

    def to_json(self) -> dict:
        out = {
            "q_m2": self.q_m2, "q_source": self.q_source,
            "r_conventional_m2": self.r_conventional_m2, "r_conventional_source": self.r_source,
            "steps": self.log.n_steps,
            "missed_readings": self.estimates["proposed"].observations.missed_counts(),
            "paper_table2_cm": PAPER_TABLE2_CM,
        }
        if self.filters is not None:
            out["filters"] = {name: s.to_json() for name, s in self.filters.items()}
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
        if log.x_ref_m is not None:
            columns["truth_m"] = log.x_ref_m
        return columns

    def to_pandas(self):
        """:meth:`to_columns` as a :class:`pandas.DataFrame` indexed by ``time_s`` (needs pandas)."""
        import pandas

        return pandas.DataFrame(self.to_columns()).set_index("time_s")


def replay(log: Log, sensor: SensorCurve, table: NoiseTable, *, q_m2: float | None = None,
           r_conventional_m2: float | None = None, x0_m: float | None = None,
           p0_m2: float | None = None) -> ReplayResult:
    """Run a recorded log through the conventional and proposed filters.

    Without a truth the odometry's error growth cannot be measured, so Q defaults to the
    default odometry error model (:class:`~ikf.core.odometry.OdometryParams`) applied to
    the log's own velocities and median time step; R defaults to the pooled variance.
    """
    check_units(log.x_ref_m, log.voltage_v, LogError)
    if q_m2 is None:
        q = odometry_step_variance(OdometryParams(), log.v_odo_mps, float(np.median(np.diff(log.time_s))))
        q_source = "default odometry error model applied to the log's velocities"
    else:
        q, q_source = check_scalar("Q", q_m2, positive=True, error=ModelError), "given"
    if r_conventional_m2 is None:
        r_conv, r_source = pooled_r(sensor, table), "pooled variance of the noise table"
    else:
        r_conv, r_source = check_scalar("R", r_conventional_m2, positive=True, error=ModelError), "given"
    observations = observe(log.voltage_v, sensor, table)
    specs = log_filters(sensor, table, r_conv, r_source)
    estimates = {name: estimate(log, observations, spec.model, q, x0_m, p0_m2) for name, spec in specs.items()}
    filters = None
    if log.x_ref_m is not None:
        filters = {name: summarise(name, spec.description, estimates[name], log, table.n_bins, spec.r_m2)
                   for name, spec in specs.items()}
        dr = estimates["proposed"]
        filters["dead_reckoning"] = FilterSummary(
            "dead_reckoning", "odometry alone, from the same start", None,
            compute_metrics(dr.x_dr_m, log.x_ref_m, dr.observations.bin, table.n_bins,
                            np.zeros(log.n_steps, dtype=bool)))
    return ReplayResult(log, q, q_source, r_conv, r_source, estimates, filters)
