"""Several range sensors in one filter: fused replay of a log and the multi-sensor robot study.

Every sensor measures the same error state, the dead-reckoned position minus the true one,
so fusing them is the one-sensor filter with more readings per step
(:func:`~ikf.estimation.filtering.fusion_pass`): each reading is screened and used in
turn with its *own* R rule (constant, per bin, continuous), gate and acceptance by
prediction. A sensor that lags by ``lag_s`` measures where the robot *was*: its reading is
compared with the dead-reckoned position at ``t - lag_s`` (the error state changes slowly,
so ``x_dr(t - lag) - x_sensor(t)`` still measures the error at ``t``), which removes the
lag's error at a turn without a delayed-state filter.

The conventional baseline is the same fusion with one constant R per sensor (its pooled
variance); the best constant R per sensor is searched on the same runs (coordinate
descent over a log grid of each sensor's R), so the comparison stays fair.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from ikf.estimation.filtering import Acceptance, Channel, FusionResult, fusion_pass
from ikf.estimation.metrics import Interval, Metrics, compute_metrics, mean_interval
from ikf.models.log import Log

from ikf.core.checks import check_scalar
from ikf.core.delay import delayed
from ikf.core.errors import InputValueError, LogError, ModelError
from ikf.core.kalman import (
    DEFAULT_GATE,
    DEFAULT_PATIENCE,
    FOLDBACK,
    GATED,
    NOT_OBSERVABLE,
    OFF_BRANCH,
    USED,
)
from ikf.core.noise import (
    BinnedR,
    ConstantR,
    NoiseModel,
    OracleR,
    branch_readings,
    observe,
    pooled_r,
)
from ikf.core.noise_table import NoiseTable
from ikf.core.odometry import dead_reckoning
from ikf.core.sensor import SensorCurve

#: Distance spans of the contribution table and the per-span metrics, m.
DEFAULT_SPAN_EDGES_M = (0.0, 0.15, 0.3, 0.5, 0.8, 1.2, 1.6, 2.0, 2.5, 3.0, 4.0, 6.0)
#: Multipliers of each sensor's pooled R tried by the best-constant search (log grid).
CONSTANT_R_FACTORS = tuple(float(f) for f in np.geomspace(1 / 64, 64, 13))


class SensorChannel(NamedTuple):
    """One sensor of a fused filter.

    Attributes
    ----------
    name : str
        How outputs name it (``--sensor NAME=...``).
    sensor : SensorCurve
    table : NoiseTable
    lag_s : float
        The reading describes the position this long ago, s (>= 0).
    """

    name: str
    sensor: SensorCurve
    table: NoiseTable
    lag_s: float = 0.0


def check_channels(channels) -> tuple[SensorChannel, ...]:
    """At least one sensor, unique names, lags finite and >= 0."""
    channels = tuple(channels)
    if not channels:
        raise InputValueError("a fused filter needs at least one sensor")
    names = [c.name for c in channels]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise InputValueError(f"sensor names must be unique, {', '.join(map(repr, repeated))} repeats")
    for c in channels:
        check_scalar(f"lag of sensor {c.name!r}", c.lag_s, nonnegative=True)
    return channels


@dataclass(frozen=True, eq=False)
class FusedLog:
    """A log with several sensors: time, odometry, each sensor's readings, optionally the truth.

    Attributes
    ----------
    time_s : ndarray, shape (T,)
    v_odo_mps : ndarray, shape (T,) or (T, B)
    readings : dict of str to ndarray
        Each sensor's readings (V, or its own unit), shaped like ``v_odo_mps``; NaN: none.
    x_ref_m : ndarray, optional
        Reference position, m.
    r_true_m2 : dict of str to ndarray, optional
        True distance-noise variance of each reading (simulation only), m^2.
    notes : tuple of str
        What reading its file did (as :class:`~ikf.models.log.Log`'s): :func:`check_fused_log`
        gives them as warnings.
    """

    time_s: np.ndarray
    v_odo_mps: np.ndarray
    readings: dict
    x_ref_m: np.ndarray | None = None
    r_true_m2: dict | None = None
    notes: tuple = ()

    def __post_init__(self):
        if not self.readings:
            raise LogError("a fused log needs at least one sensor's readings")
        for name in self.readings:  # Log checks each column as it would alone
            try:
                self.sensor_log(name)
            except LogError as exc:
                column = f"sensor:{name}" if exc.column == "voltage" else exc.column
                raise LogError(exc.message.replace("'voltage'", repr(name)), exc.row, exc.where, column) from None

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.readings)

    @property
    def n_steps(self) -> int:
        return int(np.asarray(self.time_s).size)

    def sensor_log(self, name: str) -> Log:
        """The one-sensor :class:`~ikf.models.log.Log` of sensor ``name``."""
        r_true = None if self.r_true_m2 is None else self.r_true_m2.get(name)
        return Log(self.time_s, self.v_odo_mps, self.readings[name], self.x_ref_m, r_true)


def with_drive_lag(log: FusedLog, drive_lag_s: float) -> FusedLog:
    """The log with its velocity passed through the drive's lag (:func:`~ikf.core.odometry.lagged_velocity`)."""
    from ikf.core.odometry import lagged_velocity

    return FusedLog(log.time_s, lagged_velocity(log.time_s, log.v_odo_mps, drive_lag_s), log.readings, log.x_ref_m,
                    log.r_true_m2, log.notes)


class FusedEstimate(NamedTuple):
    """One fused filter's estimate; state arrays (T,) or (T, B), per-sensor ones (T, S[, B]).

    Attributes
    ----------
    name : str
    names : tuple of str
        The sensors, in update order.
    x_hat_m, x_dr_m : ndarray
        Corrected and dead-reckoned position, m.
    result : FusionResult
    """

    name: str
    names: tuple
    x_hat_m: np.ndarray
    x_dr_m: np.ndarray
    result: FusionResult

    @property
    def sigma_m(self) -> np.ndarray:
        return np.sqrt(self.result.p_post)

    @property
    def observed(self) -> np.ndarray:
        """Steps at which any sensor's reading was used."""
        return self.result.observed.any(axis=1)

    def counts(self) -> dict:
        """Per sensor: readings used, rejected by the gate, not observable by prediction,
        fold-back resolved, off the branch while predicted inside; mean NIS."""
        status, nis = self.result.status, self.result.nis
        out = {}
        for s, name in enumerate(self.names):
            st = status[:, s]
            c = {key: int((st == code).sum()) for key, code in (
                ("used", USED), ("gated", GATED), ("not_observable", NOT_OBSERVABLE),
                ("foldback_resolved", FOLDBACK), ("off_branch_outliers", OFF_BRANCH))}
            values = nis[:, s][np.isfinite(nis[:, s])]
            c["mean_nis"] = float(values.mean()) if values.size else None
            out[name] = c
        return out

    def contributions(self, edges_m=DEFAULT_SPAN_EDGES_M) -> dict:
        """Each sensor's share of the information the filter took in, per distance span.

        A used reading with R adds ``1/R`` to the information ``1/P`` (scalar updates);
        per span of the estimated position, each sensor's share is its sum of ``1/R``
        over the total. Also per span: the steps spent there and each sensor's readings
        used and rejected (by the gate, or as fold-back or off-branch outliers).
        """
        edges = np.asarray(edges_m, dtype=float)
        where = np.clip(np.searchsorted(edges, self.x_hat_m, side="right") - 1, 0, edges.size - 2)
        sensors_last = (lambda a: a) if self.x_hat_m.ndim == 1 else (lambda a: np.moveaxis(a, 1, -1))
        observed = sensors_last(self.result.observed)  # (T, S) or (T, B, S): indexed by a step mask
        info = np.where(observed, 1.0 / np.where(observed, sensors_last(self.result.r), 1.0), 0.0)
        rejected = np.isin(sensors_last(self.result.status), (GATED, FOLDBACK, OFF_BRANCH))
        spans = []
        for j in range(edges.size - 1):
            here = where == j
            if not here.any():
                continue
            total = float(info[here].sum())
            span = {"from_m": float(edges[j]), "to_m": float(edges[j + 1]), "steps": int(here.sum()), "sensors": {}}
            for s, name in enumerate(self.names):
                share = float(info[here][:, s].sum()) / total if total > 0 else 0.0
                span["sensors"][name] = {"information_share": share, "used": int(observed[here][:, s].sum()),
                                         "rejected": int(rejected[here][:, s].sum())}
            spans.append(span)
        return {"spans": spans}


def _readings(log: FusedLog, channel: SensorChannel):
    voltage = log.readings[channel.name]
    plain = observe(voltage, channel.sensor, channel.table)
    return plain, branch_readings(voltage, channel.sensor, channel.table, plain=plain)


def fused_estimate(log: FusedLog, channels, models, q_m2, x0_m, p0_m2=None, *, gate: float = DEFAULT_GATE,
                   patience: int = DEFAULT_PATIENCE, name: str = "proposed", prepared=None,
                   drift=None) -> FusedEstimate:
    """Filter a fused log with one noise model per sensor, from a given start.

    Parameters
    ----------
    log : FusedLog
    channels : sequence of SensorChannel
    models : sequence of NoiseModel
        Each sensor's R rule, in the order of ``channels``.
    q_m2 : float or ndarray
        Process noise per step (leading time axis), m^2.
    x0_m : float or ndarray, shape (B,)
        Start position (dead reckoning starts there), m.
    p0_m2 : float or ndarray, optional
        Prior variance of the start, m^2; default: the smallest R of the first readings.
    gate : float
        Every sensor's chi-square gate (0: off).
    prepared : list, optional
        ``[(observations, branch), ...]`` per channel, from an earlier call (a search
        filters the same readings many times).
    drift : Drift, optional
        The two-state error model (see :func:`ikf.estimation.study.drift_model`).
    """
    channels = check_channels(channels)
    x_dr = dead_reckoning(log.time_s, log.v_odo_mps, x0_m, 0)
    parts = []
    for i, (channel, model) in enumerate(zip(channels, models)):
        _plain, branch = prepared[i] if prepared is not None else _readings(log, channel)
        x_dr_s = delayed(log.time_s, x_dr, channel.lag_s)
        r = model.r_sequence(branch.observations)
        rule = getattr(model, "prediction_rule", None)
        acceptance = Acceptance(x_dr_s, x_dr_s - branch.near_distance_m, branch.dropped, branch.span_m)
        parts.append(Channel(x_dr_s - branch.observations.distance_m, r,
                             None if rule is None else (x_dr_s, *rule), acceptance, gate))
    result = fusion_pass(parts, q_m2, 0.0, p0_m2, patience=patience, drift=drift)
    x_hat = x_dr - result.err_post
    for array in (x_hat, x_dr):
        array.setflags(write=False)
    return FusedEstimate(name, tuple(c.name for c in channels), x_hat, x_dr, result)


def prepare(log: FusedLog, channels) -> list:
    """Each channel's readings as the filters see them (see :func:`fused_estimate`'s ``prepared``)."""
    return [_readings(log, c) for c in check_channels(channels)]


def direction_warnings(log: FusedLog, channels, prepared) -> tuple[str, ...]:
    """:func:`ikf.estimation.study.direction_warning` for each sensor of a single run.

    Every sensor with a verdict anti-correlated: the velocity points the wrong way (one
    warning); only some: those sensors' columns or models are wrong (one warning each).
    """
    from ikf.estimation.study import direction_warning

    if np.ndim(log.v_odo_mps) != 1:
        return ()
    verdicts = {}
    for channel, (plain, _) in zip(channels, prepared):
        if plain.used.sum() >= 10:
            verdicts[channel.name] = direction_warning(log.sensor_log(channel.name), plain)
    wrong = [name for name, warning in verdicts.items() if warning]
    if not wrong:
        return ()
    if len(wrong) == len(verdicts):
        return (verdicts[wrong[0]].replace("the IR range", "every sensor's range"),)
    return tuple(f"sensor {name!r}: its range is anti-correlated with the velocity's integral, the other sensors' "
                 "is not: check that its column is the sensor its model was calibrated for" for name in wrong)


def rate_warnings(log: FusedLog, channels, prepared, estimates) -> tuple[str, ...]:
    """:func:`ikf.estimation.study.sensor_rate` for each sensor of a single run, in the readings
    its filter alone used (``estimates["alone:NAME"]``; not the fused filter's, which keeps
    only the readings that agree with the other sensors): every judged sensor's rate outside
    :data:`~ikf.estimation.study.RATE_RANGE` (two or more): the velocity's unit or scale (one
    warning); only some: those sensors' models (one each). A sensor with no rate whose filter
    used almost none of its readings: :func:`~ikf.estimation.study.few_used_warning`.
    """
    from ikf.estimation.study import RATE_RANGE, few_used_warning, sensor_rate

    if np.ndim(log.v_odo_mps) != 1:
        return ()
    rates, unused = {}, []
    for channel, (plain, _) in zip(channels, prepared):
        alone = estimates.get(f"alone:{channel.name}", estimates["conventional"])
        s = alone.names.index(channel.name)
        result = alone.result
        own = result._replace(z=result.z[:, s], observed=result.observed[:, s], status=result.status[:, s])
        rates[channel.name] = sensor_rate(log.sensor_log(channel.name), plain, channel.sensor, channel.table, own)
        if rates[channel.name] is None:
            few = few_used_warning(plain, own, f"sensor {channel.name!r}: its filter alone",
                                   f"--sensor {channel.name}=COLUMN:MODEL.json")
            if few:
                unused.append(few)
    judged = {name: rate for name, rate in rates.items() if rate is not None}
    off = [name for name, rate in judged.items() if not RATE_RANGE[0] <= rate <= RATE_RANGE[1]]
    within = f"a drive's scale error keeps it within {RATE_RANGE[0]:g}-{RATE_RANGE[1]:g}"
    if off and len(off) == len(judged) >= 2:
        text = ", ".join(f"{name} {judged[name]:.2f}" for name in off)
        return tuple(unused) + (f"every sensor's range changes too fast or too slowly against the velocity's integral ({text} "
                f"times, where {within}): is the velocity in m/s (--velocity-scale)?",)
    others = (", the other sensors' does not: check that its model was calibrated for this sensor" if len(judged) > 1
              else ": is its model this sensor's own, and is the velocity in m/s (--velocity-scale)?")
    return tuple(unused) + tuple(f"sensor {name!r}: its range changes {judged[name]:.2f} times as fast as the "
                                 f"velocity's integral ({within}){others}" for name in off)


def check_fused_start(x0_m, log: FusedLog, channels, prepared) -> str | None:
    """A warning for a given start far from the one the most precise agreeing sensor's first readings give.

    :func:`ikf.estimation.study.check_given_start` for the sensor :func:`fused_start` would pick
    (a single run).
    """
    from ikf.estimation.study import check_given_start, robust_start

    best = None
    for channel, (plain, branch) in zip(channels, prepared):
        if not plain.used.any():
            continue
        r = BinnedR.from_table(channel.sensor, channel.table).r_sequence(plain)
        start = robust_start(log.sensor_log(channel.name), plain, r, branch.near_distance_m)
        if not start.warnings and float(start.agreeing) >= 0.5 and (best is None or start.p0_m2 < best[0].p0_m2):
            best = (start, channel, plain)
    if best is None:
        return None
    start, channel, plain = best
    return check_given_start(x0_m, start, plain, log.time_s, channel.sensor.distance_span_m,
                             source=f"the first readings of sensor {channel.name!r}")


def fused_start(log: FusedLog, channels, prepared) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """The default start of a fused filter: each sensor's robust start, the most precise agreeing one.

    Per run, among the sensors whose first readings agree (at least half of them, see
    :func:`ikf.estimation.study.robust_start`), the start with the smallest variance.
    """
    from ikf.estimation.study import robust_start

    candidates, warnings = [], []
    for channel, (plain, branch) in zip(channels, prepared):
        if not plain.used.any(axis=0).all():
            continue
        r = BinnedR.from_table(channel.sensor, channel.table).r_sequence(plain)
        start = robust_start(log.sensor_log(channel.name), plain, r, branch.near_distance_m)
        candidates.append(start)
    if not candidates:
        raise LogError("no sensor has a usable reading in every run: give the start position x0")
    x0 = np.array([np.broadcast_to(c.x0_m, np.shape(candidates[0].x0_m)) for c in candidates], dtype=float)
    p0 = np.array([np.broadcast_to(c.p0_m2, np.shape(candidates[0].x0_m)) for c in candidates], dtype=float)
    agree = np.array([np.broadcast_to(c.agreeing, np.shape(candidates[0].x0_m)) for c in candidates], dtype=float)
    score = np.where(agree >= 0.5, p0, np.inf)
    best = np.argmin(np.where(np.isfinite(score).any(axis=0), score, p0), axis=0)
    pick = lambda a: np.take_along_axis(a, np.asarray(best)[None], axis=0)[0]
    if np.isfinite(score).any(axis=0).all():
        warnings = []
    else:
        warnings = [w for c in candidates for w in c.warnings]
    return pick(x0), pick(p0), tuple(dict.fromkeys(warnings))


def fused_models(channels, kind: str, r_true: dict | None = None, factors=None,
                 r_rule: str = "per-bin") -> list[NoiseModel]:
    """Each sensor's R rule for a fused filter ``kind``: conventional, proposed (by ``r_rule``,
    see :data:`ikf.estimation.study.R_RULES`), oracle or constant."""
    if kind == "proposed":
        from ikf.estimation.study import proposed_model

        return [proposed_model(c.sensor, c.table, r_rule) for c in channels]
    if kind == "conventional":
        return [ConstantR(pooled_r(c.sensor, c.table)) for c in channels]
    if kind == "constant":
        return [ConstantR(f * pooled_r(c.sensor, c.table)) for c, f in zip(channels, factors)]
    if kind == "oracle":
        return [OracleR(r_true[c.name]) for c in channels]
    raise ModelError(f"unknown fused filter {kind!r}")


class FusedSummary(NamedTuple):
    """A fused filter's figures against the truth (per run for a batch)."""

    name: str
    description: str
    metrics: Metrics
    counts: dict | None = None

    def interval(self, metric: str, confidence: float = 0.95) -> Interval:
        return mean_interval(np.atleast_1d(getattr(self.metrics, metric)), confidence)

    def to_json(self) -> dict:
        out = {"description": self.description}
        for metric in ("mean_error_m", "mean_abs_error_m", "rmse_m", "max_abs_error_m"):
            interval = self.interval(metric)
            out[metric] = float(interval.mean)
            out[f"{metric}_ci95"] = [float(interval.low), float(interval.high)]
        if self.counts is not None:
            out["counts"] = self.counts
        return out


def summarise_fused(name: str, description: str, x_hat_m, log: FusedLog, observed, counts=None,
                    edges_m=DEFAULT_SPAN_EDGES_M) -> FusedSummary:
    """Metrics of an estimate against the log's truth, per distance span of the truth."""
    edges = np.asarray(edges_m, dtype=float)
    spans = np.clip(np.searchsorted(edges, log.x_ref_m, side="right") - 1, 0, edges.size - 2)
    return FusedSummary(name, description, compute_metrics(x_hat_m, log.x_ref_m, spans, edges.size - 1, observed),
                        counts)


def best_constant_factors(log: FusedLog, channels, prepared, q_m2, x0_m, p0_m2, gate: float,
                          rounds: int = 2, drift=None) -> tuple[np.ndarray, float]:
    """The constant R per sensor with the lowest RMSE over all runs: coordinate descent on a log grid.

    The filters searched are the fused filter's in all but R (the same Q, start, gate and
    error model ``drift``). Returns the multipliers of each sensor's pooled R and the RMSE
    they reach (m).
    """
    factors = np.ones(len(channels))

    def rmse(f) -> float:
        est = fused_estimate(log, channels, fused_models(channels, "constant", factors=f), q_m2, x0_m, p0_m2,
                             gate=gate, prepared=prepared, drift=drift)
        return float(np.sqrt(np.nanmean((est.x_hat_m - log.x_ref_m) ** 2)))  # NaN: a step without a truth

    best = rmse(factors)
    for _ in range(rounds):
        for s in range(len(channels)):
            for f in CONSTANT_R_FACTORS:
                trial = factors.copy()
                trial[s] = f
                value = rmse(trial)
                if value < best:
                    best, factors = value, trial
    return factors, best


class FusedResult(NamedTuple):
    """Fused filters over a log (one run, or a batch of simulated runs).

    Attributes
    ----------
    log : FusedLog
    channels : tuple of SensorChannel
    q_m2 : float
        Median Q per step, m^2.
    estimates : dict of str to FusedEstimate
        ``conventional`` and ``proposed`` (and ``oracle`` in simulation) fused, and
        ``alone:<sensor>``: the proposed filter with that sensor only.
    filters : dict of str to FusedSummary or None
        Their metrics, plus ``best_constant`` and ``dead_reckoning``, with a truth.
    best_constant_r_m2 : dict of str to float or None
        The searched constant R of each sensor.
    warnings : tuple of str
    """

    log: FusedLog
    channels: tuple
    q_m2: float
    estimates: dict
    filters: dict | None
    best_constant_r_m2: dict | None
    warnings: tuple = ()
    gate: float = DEFAULT_GATE
    tuned: object = None

    def paired_difference(self, metric: str, a: str = "proposed", b: str = "conventional") -> Interval:
        """Mean over runs of ``metric(a) - metric(b)`` with its 95 % interval (paired runs)."""
        return mean_interval(np.atleast_1d(getattr(self.filters[a].metrics, metric)
                                           - getattr(self.filters[b].metrics, metric)))

    def to_json(self) -> dict:
        fused = self.estimates["proposed"]
        out = {"sensors": {c.name: {"lag_s": c.lag_s, "curve": c.sensor.form, "unit": c.sensor.unit,
                                    "span_m": list(c.sensor.distance_span_m)} for c in self.channels},
               "steps": self.log.n_steps, "q_m2": self.q_m2, "gate": self.gate or None,
               "counts": {name: e.counts() for name, e in self.estimates.items()},
               "contributions": fused.contributions(), "warnings": list(self.warnings)}
        if self.tuned is not None:
            out["tuned"] = self.tuned.to_json()
        if self.filters is not None:
            out["filters"] = {name: s.to_json() for name, s in self.filters.items()}
            out["best_constant_r_m2"] = self.best_constant_r_m2
            if np.ndim(self.filters["proposed"].metrics.rmse_m) > 0:
                out["paired_proposed_minus"] = {
                    other: list(map(float, self.paired_difference("rmse_m", "proposed", other)))
                    for other in self.filters if other != "proposed"}
        return out

    def to_columns(self) -> dict:
        """Per step: each sensor's reading and status, each fused filter's estimate and sigma."""
        columns = {"time_s": self.log.time_s}
        fused = self.estimates["proposed"]
        for s, name in enumerate(fused.names):
            columns[f"{name}_reading"] = self.log.readings[name]
            columns[f"{name}_status"] = fused.result.status[:, s]
            columns[f"{name}_gain"] = fused.result.gain[:, s]
        columns["x_dr_m"] = fused.x_dr_m
        for name in ("conventional", "proposed"):
            columns[f"x_hat_{name}_m"] = self.estimates[name].x_hat_m
            columns[f"sigma_{name}_m"] = self.estimates[name].sigma_m
        if self.log.x_ref_m is not None:
            columns["truth_m"] = self.log.x_ref_m
        return columns


class FusedLogCheck(NamedTuple):
    """What :func:`check_fused_log` found in a fused log, and the start it chose.

    Attributes
    ----------
    prepared : list
        Each channel's readings as the filters see them (:func:`prepare`).
    x0_m, p0_m2 : float or ndarray
        The start: the one given, else :func:`fused_start`'s (``p0_m2`` None where neither gives one).
    warnings : tuple of str
        Sensors without a usable reading, an ambiguous or far start, a velocity pointing the wrong way.
    """

    prepared: list
    x0_m: object
    p0_m2: object
    warnings: tuple[str, ...]


def check_fused_log(log: FusedLog, channels, x0_m=None, p0_m2=None) -> FusedLogCheck:
    """The checks of a fused log against its sensors' models that ``ikf run --sensor`` and ``ikf tune
    --sensor`` both make (the fused counterpart of :func:`ikf.estimation.study.check_log`).

    Refuses a truth in another unit than m, a log with no usable reading of any sensor (one
    sensor without: a warning, it contributes nothing) and a given start in centimetres;
    passes on the log's ``notes`` (rows its file reader skipped, a clock unwrapped) as warnings;
    warns of an ambiguous start, a given one far from the first readings' and a velocity (or a
    sensor) pointing the wrong way (:func:`direction_warnings`).

    Raises
    ------
    LogError
    """
    from ikf.estimation.study import check_readings_usable

    channels = check_channels(channels)
    if log.x_ref_m is not None:  # a truth in cm or mm would give metrics 100 or 1000 times too large
        from ikf.models.calibration import check_units

        check_units(log.x_ref_m, None, LogError)
    missing = [c.name for c in channels if c.name not in log.readings]
    if missing:
        raise InputValueError(f"the log has no readings for sensor(s) {', '.join(missing)}")
    prepared = prepare(log, channels)
    # A sensor none of whose readings its model can invert contributes nothing: a warning while
    # another sensor has usable readings, the error when none has.
    unusable = []
    for channel, (plain, _) in zip(channels, prepared):
        try:
            check_readings_usable(log.readings[channel.name], plain, channel.sensor, f"sensor {channel.name!r}")
        except LogError as exc:
            unusable.append(str(exc))
    if unusable and len(unusable) == len(channels):
        raise LogError(unusable[0])
    warnings: tuple = ()
    if x0_m is None:
        x0_m, start_p0, warnings = fused_start(log, channels, prepared)
        p0_m2 = start_p0 if p0_m2 is None else p0_m2
    elif np.ndim(log.v_odo_mps) == 1:
        given = check_fused_start(x0_m, log, channels, prepared)
        warnings = (given,) if given else ()
    warnings = (tuple(log.notes) + tuple(f"{text}; it contributes nothing" for text in unusable) + tuple(warnings)
                + direction_warnings(log, channels, prepared))
    return FusedLogCheck(prepared, x0_m, p0_m2, warnings)


def fuse(log: FusedLog, channels, *, q_m2, x0_m=None, p0_m2=None, gate: float = DEFAULT_GATE,
         oracle: bool = False, search: bool = True, error_model: str = "random-walk",
         drive_lag_s: float = 0.0, r_rule: str = "per-bin") -> FusedResult:
    """Fused conventional and proposed filters (and each sensor alone) over a log.

    Without ``x0_m`` the start is :func:`fused_start`'s. With a truth the figures include
    dead reckoning and, with ``search``, the best constant R per sensor. ``drive_lag_s``:
    the velocity is a command the drive follows with this lag (see
    :func:`~ikf.core.odometry.lagged_velocity`).
    """
    channels = check_channels(channels)
    if drive_lag_s:
        log = with_drive_lag(log, drive_lag_s)
    checked = check_fused_log(log, channels, x0_m, p0_m2)
    prepared, x0_m, p0_m2, warnings = checked.prepared, checked.x0_m, checked.p0_m2, checked.warnings
    gate = check_scalar("gate", gate, nonnegative=True)
    from ikf.estimation.study import drift_model

    drift = drift_model(log.sensor_log(channels[0].name), error_model)
    kinds = ["conventional", "proposed"] + (["oracle"] if oracle else [])
    estimates = {kind: fused_estimate(log, channels, fused_models(channels, kind, log.r_true_m2, r_rule=r_rule), q_m2,
                                      x0_m, p0_m2, gate=gate, name=kind, prepared=prepared, drift=drift)
                 for kind in kinds}
    if len(channels) > 1:
        for i, c in enumerate(channels):
            estimates[f"alone:{c.name}"] = fused_estimate(log, [c], fused_models([c], "proposed", r_rule=r_rule),
                                                          q_m2, x0_m,
                                                          p0_m2, gate=gate, name=f"alone:{c.name}",
                                                          prepared=[prepared[i]], drift=drift)
    filters, best_r = None, None
    if log.x_ref_m is not None:
        descriptions = {"conventional": "fused, one constant R per sensor (its pooled variance)",
                        "proposed": "fused, each sensor's R by the bin the filter predicts",
                        "oracle": "fused, each reading's true R"}
        filters = {name: summarise_fused(name, descriptions.get(name, f"{name[6:]} alone, R by predicted bin"),
                                         e.x_hat_m, log, e.observed, e.counts()) for name, e in estimates.items()}
        if search:
            factors, _ = best_constant_factors(log, channels, prepared, q_m2, x0_m, p0_m2, gate, drift=drift)
            best = fused_estimate(log, channels, fused_models(channels, "constant", factors=factors), q_m2, x0_m,
                                  p0_m2, gate=gate, name="best_constant", prepared=prepared, drift=drift)
            best_r = {c.name: float(f * pooled_r(c.sensor, c.table)) for c, f in zip(channels, factors)}
            filters["best_constant"] = summarise_fused("best_constant", "fused, the best constant R per sensor "
                                                       "(searched on these runs)", best.x_hat_m, log, best.observed)
        dr = estimates["proposed"].x_dr_m
        filters["dead_reckoning"] = summarise_fused("dead_reckoning", "odometry alone from the start", dr, log,
                                                    np.zeros(dr.shape, dtype=bool))
    warnings = tuple(warnings) + rate_warnings(log, channels, prepared, estimates)
    return FusedResult(log, channels, float(np.median(q_m2)), estimates, filters, best_r, warnings, gate)


# -- the multi-sensor robot course in simulation ---------------------------------------------

#: A course like the public rig's: a robot driven to and from a wall between about 0.1 and
#: 3.1 m, sampled at 17 Hz, commanded velocity with a lag and a 0.8-0.9 scale error.
COURSE_WAYPOINTS_M = (1.2, 0.3, 2.6, 0.12, 1.8, 3.1, 0.6, 2.2, 0.15, 1.0, 2.9, 0.4, 1.5)
#: The default sensor set: three Sharp IR models and an ultrasonic ranger that lags (name, kind, lag s).
DEFAULT_SENSOR_SET = (("ir_short", "GP2Y0A21YK", 0.0), ("ir_mid", "GP2Y0A02YK0F", 0.0),
                      ("ir_far", "GP2Y0A710K0F", 0.0), ("sonar", "ultrasonic", 0.3))
#: Readings missing at random, per sensor.
COURSE_DROPOUT = 0.01


def course_scenario():
    """The :class:`~ikf.core.scenarios.RobotScenario` of the multi-sensor course."""
    from ikf.core.scenarios import RobotScenario

    return RobotScenario(waypoints_m=COURSE_WAYPOINTS_M, speed_mps=0.25, accel_mps2=0.5, dt_s=1.0 / 17.0,
                         rest_s=3.0)


def calibrated_channels(sensor_set=DEFAULT_SENSOR_SET, seed: int = 0) -> tuple[SensorChannel, ...]:
    """Each sensor of the set calibrated as a user would: a realistic sweep, ``ikf calibrate``'s defaults.

    Sensor ``i`` sweeps with its own stream of ``seed`` (so the filters' models carry a
    real calibration's errors, not the generator's truth).
    """
    from ikf.models.calibration import calibrate
    from ikf.models.sweeps import sweep, sweep_models

    known = sweep_models()
    channels = []
    for i, (name, kind, lag) in enumerate(sensor_set):
        if kind not in known:
            raise InputValueError(f"sensor {name!r}: unknown kind {kind!r}; known: {', '.join(known)}")
        sw = sweep(kind, np.random.default_rng([seed, i, 1]))
        keep = np.isfinite(sw.reading)
        cal = calibrate(sw.distance_m[keep], sw.reading[keep], name=f"{kind} (simulated sweep)")
        channels.append(SensorChannel(name, cal.sensor, cal.table, float(lag)))
    return tuple(channels)


def simulate_course(sensor_set=DEFAULT_SENSOR_SET, seed: int = 0, runs: int = 20, scenario=None,
                    first: int = 0) -> FusedLog:
    """Runs ``first .. first+runs-1`` of the course with the sensor set, as one batch (T, runs).

    Each sensor is the generator's *true* sensor (:mod:`ikf.models.sweeps`: the datasheet
    curve with its fold-back, its floor, its noise, one- or two-sided heavy-tailed spikes,
    its quantisation), reading the position ``lag`` seconds ago, with readings missing at
    random. The odometry is the command (the robot answers with a lag, at a scale drawn
    per run).
    """
    from ikf.models.sweeps import sweep_models

    scenario = course_scenario() if scenario is None else scenario
    runs = int(runs)
    if runs < 1:
        raise ModelError(f"runs must be at least 1, got {runs}")
    time, command = scenario.command()
    dt = scenario.dt_s
    lagged = scenario.response(command)
    known = sweep_models()
    x = np.empty((time.size, runs))
    for b in range(runs):
        scale = np.random.default_rng([seed, first + b, 0]).uniform(*scenario.scale_range)
        x[:, b] = np.maximum(scenario.start_m + np.concatenate([[0.0], np.cumsum(dt * scale * lagged[:-1])]), 0.02)
    readings, r_true = {}, {}
    for i, (name, kind, lag) in enumerate(sensor_set):
        model = known[kind]
        seen = delayed(time, x, float(lag))
        values = np.empty_like(x)
        for b in range(runs):
            rng = np.random.default_rng([seed, first + b, 2 + i])
            values[:, b] = model.read(model.clean(seen[:, b]), rng, COURSE_DROPOUT)[0]
        readings[name] = values
        lo, hi = model.branch_m
        with np.errstate(divide="ignore"):
            variance = (model.noise_std(model.clean(seen)) / model.curve.slope(seen)) ** 2
        r_true[name] = np.where((seen >= lo) & (seen <= hi) & np.isfinite(variance), variance, np.nan)
    return FusedLog(time, np.repeat(command[:, None], runs, axis=1), readings, x, r_true)


def course_study(sensor_set=DEFAULT_SENSOR_SET, seed: int = 0, runs: int = 20, *, gate: float = DEFAULT_GATE,
                 search: bool = True, tuned: bool = False, error_model: str = "random-walk",
                 r_rule: str = "per-bin") -> FusedResult:
    """The multi-sensor course as a Monte Carlo study (``ikf simulate --sensor ...``).

    Each sensor of ``sensor_set`` is calibrated from its own simulated sweep
    (:func:`calibrated_channels`), the course's ``runs`` are simulated
    (:func:`simulate_course`) and every filter starts at the truth's start (prior variance
    1e-4 m^2). By default the filters' process model is the untuned default (no drive lag,
    ``Q = q0 + q1 (v dt)^2`` at its defaults, the sensor set's lags).

    With ``tuned`` the comparison is the one a user makes: ``ikf tune`` on the runs
    themselves (:func:`~ikf.estimation.tuning.tune_fused`, one fit over the batch, by the
    innovation likelihood: no truth), then *every* filter (proposed, conventional, oracle,
    each sensor alone, the best constant R per sensor) with the same fitted drive lag,
    sensor lags, ``Q`` and R scales (:func:`~ikf.estimation.tuning.apply_fused_fit`).
    The fitted lags start from zero, as a user's unknown ones do. ``result.tuned`` is the fit.
    """
    from ikf.estimation.study import speed_q

    channels = calibrated_channels(sensor_set, seed)
    log = simulate_course(sensor_set, seed, runs)
    x0, p0 = log.x_ref_m[0], 1e-4
    if not tuned:
        return fuse(log, channels, q_m2=speed_q(log.v_odo_mps, log.time_s), x0_m=x0, p0_m2=p0, gate=gate,
                    oracle=True, search=search, error_model=error_model, r_rule=r_rule)
    from ikf.estimation.tuning import apply_fused_fit, tune_fused

    unknown = tuple(c._replace(lag_s=0.0) for c in channels)
    fit = tune_fused(log, unknown, x0, p0, gate=gate, error_model=error_model)
    fitted = apply_fused_fit(log, unknown, fit)
    result = fuse(fitted.log, fitted.channels, q_m2=fitted.q_m2, x0_m=x0, p0_m2=p0, gate=gate, oracle=True,
                  search=search, error_model=error_model, r_rule=r_rule)
    return result._replace(tuned=fit)


def read_fused_log(path, *, time: str, velocity: str, sensors: dict, truth: str | None = None,
                   velocity_scale: float = 1.0, check_units: bool = True, truth_unit: str = "m",
                   time_unit: str = "s") -> FusedLog:
    """A recorded log with several sensors: ``sensors`` maps each sensor's name to its column.

    Empty or NaN cells of a sensor's column are readings it did not give (missed), of the truth
    steps left out of the figures (:func:`ikf.io.truth_in_metres`); time and velocity must be
    complete (a row without them is unreadable, :func:`ikf.io.read_columns`). The time (in ``time_unit``, ``--time-unit``) is read as
    :func:`ikf.io.time_axis` reads it, velocity and time are checked for units, and the truth (in
    ``truth_unit``, ``--truth-unit``) converted to m, as in :func:`ikf.io.read_log`.
    """
    from ikf.io import log_columns, truth_in_metres
    from ikf.models.log import check_motion_units

    columns = {"time": time, "velocity": velocity, **{f"sensor:{n}": c for n, c in sensors.items()}}
    if truth is not None:
        columns["truth"] = truth
    data = log_columns(path, columns, frozenset(f"sensor:{n}" for n in sensors), time_unit)
    values = data.values
    for name, column in sensors.items():  # a wrong column or a logger that never heard from the sensor
        if not np.isfinite(values[f"sensor:{name}"]).any():
            raise LogError(f"sensor {name!r}: column {column!r} has no reading (every cell empty or NaN): "
                           "check the column, or leave that --sensor out", where=str(path))
    reference = truth_in_metres(path, data, truth, truth_unit)
    v = values["velocity"] * velocity_scale
    try:
        log = FusedLog(values["time"], v, {n: values[f"sensor:{n}"] for n in sensors}, reference.metres,
                       notes=data.notes + reference.notes)
        if check_units:
            check_motion_units(log.sensor_log(next(iter(sensors))), "time" in data.clocked)
    except LogError as exc:
        where = f"{path}, line {data.lines[exc.row]}" if exc.row is not None else str(path)
        if exc.column in columns:
            where += f": column {columns[exc.column]!r}"
        raise LogError(exc.message, exc.row, where) from None
    return log


# -- steady-state gains of the fusion ------------------------------------------------------------

class SpanGain(NamedTuple):
    """The fused filter's steady state over one distance span (the random-walk error model).

    Attributes
    ----------
    from_m, to_m : float
        The span; the sensors' R are taken at its middle.
    r_m2 : dict of str to float
        Each sensor that observes there (its valid branch holds the middle): its R, m^2.
    r_combined_m2 : float
        ``1 / sum(1 / R_s)``: a step's readings together, m^2.
    p_prior_m2, p_post_m2 : float
        Steady prior and posterior variance, m^2.
    gain : float
        The total gain ``P- / (P- + R_combined)``.
    sensor_gain : dict of str to float
        Each sensor's gain in the stacked update, ``P+ / R_s`` (they sum to ``gain``).
    """

    from_m: float
    to_m: float
    r_m2: dict
    r_combined_m2: float
    p_prior_m2: float
    p_post_m2: float
    gain: float
    sensor_gain: dict

    def to_json(self) -> dict:
        return self._asdict()


def span_gains(channels, q_m2: float, edges_m=DEFAULT_SPAN_EDGES_M) -> list[SpanGain]:
    """Steady-state gain and covariance per distance span with every sensor that observes there.

    A sensor observes a span when the span's middle lies on its valid branch and in its
    table's span; its R there is its bin's (:class:`~ikf.core.noise.BinnedR`'s prediction
    rule). The readings of one step together are one update with the combined information
    ``sum(1 / R_s)``, so the span's steady state is the scalar random walk's with
    ``R = 1 / sum(1 / R_s)`` (:func:`ikf.estimation.steady_state.steady_state`, closed form).
    A span no sensor observes is left out.
    """
    from ikf.core.kalman import predicted_bin
    from ikf.estimation.steady_state import steady_state

    channels = check_channels(channels)
    edges = np.asarray(edges_m, dtype=float)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        middle = 0.5 * (lo + hi)
        r = {}
        for c in channels:
            rule = BinnedR.from_table(c.sensor, c.table)
            bin_edges, r_bins = rule.prediction_rule
            if bin_edges[0] <= middle <= bin_edges[-1]:
                r[c.name] = float(r_bins[predicted_bin(middle, bin_edges)])
        finite = {k: v for k, v in r.items() if np.isfinite(v)}
        if not finite:
            continue
        r_c = 1.0 / sum(1.0 / v for v in finite.values())
        ss = steady_state(r_c, q_m2)
        p_post = float(ss.p_post[0, 0])
        out.append(SpanGain(float(lo), float(hi), r, r_c, float(ss.p_prior[0, 0]), p_post, float(ss.gain[0]),
                            {k: (p_post / v if np.isfinite(v) else 0.0) for k, v in r.items()}))
    return out
