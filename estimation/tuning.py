"""Fitting Q and R to a log without a truth: the innovation likelihood.

A consistent filter's innovations ``nu`` are zero-mean Gaussians with the variance
``S = P_prior + R`` it claims, so the log's own readings say how well ``q0``, ``q1``
(:func:`ikf.estimation.study.speed_q`) and a scale on every bin's R fit:

.. math:: -\\log L = \\tfrac12 \\sum_k \\left(\\log 2\\pi S_k + \\min(\\nu_k^2 / S_k, g)\\right),

summed over every reading the filter weighed. A reading the gate ``g`` rejected
contributes as if it sat on the gate (a Huber-like likelihood): otherwise a Q that
rejects more readings would look better by dropping them. The three parameters are
fitted in logarithms with scipy's Nelder-Mead, from the defaults.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import optimize

from ikf.core.errors import InputValueError, LogError, ModelError
from ikf.core.kalman import DEFAULT_GATE, GATED, USED
from ikf.core.noise import BinnedR, branch_readings, observe
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve
from ikf.estimation.study import DEFAULT_Q1, DRIFT_PRIORS, drift_model, estimate, robust_start, speed_q
from ikf.models.log import Log


#: Readings the likelihood needs at the defaults before a fit means anything.
MIN_TUNE_READINGS = 30


def check_tune_readings(readings: int) -> None:
    """Refuse a fit whose likelihood, at the defaults, holds fewer than :data:`MIN_TUNE_READINGS`
    readings: it would write the defaults back as a fit."""
    if readings < MIN_TUNE_READINGS:
        raise LogError(f"only {readings} readings enter the likelihood at the defaults (the filter uses fewer than "
                       f"{MIN_TUNE_READINGS}), nothing to fit: a start (--x0, or the one the readings suggest) far "
                       "from where the log starts, or a model that is not this sensor's? Check with ikf run")


class Tuned(NamedTuple):
    """A fitted process and measurement noise.

    Attributes
    ----------
    q0_m2 : float
        Time term of Q per step, m^2.
    q1 : float
        Speed term of Q (dimensionless, times ``(v dt)^2``).
    r_scale : float
        Factor on every bin's R.
    neg_log_likelihood, default_neg_log_likelihood : float
        ``-log L`` at the fit and at the defaults.
    readings : int
        Readings in the likelihood.
    drive_lag_s : float
        The lag with which the drive follows the logged (commanded) velocity, s.
    error_model : str
        The filter's error model the fit is for (``ikf tune --model``).
    drift_q_per_s : float or None
        With a drift state: its random-walk variance per second (None: the random walk has none).
    """

    q0_m2: float
    q1: float
    r_scale: float
    neg_log_likelihood: float
    default_neg_log_likelihood: float
    readings: int
    drive_lag_s: float = 0.0
    error_model: str = "random-walk"
    drift_q_per_s: float | None = None

    def to_json(self) -> dict:
        return self._asdict()


def scaled_table(table: NoiseTable, r_scale: float) -> NoiseTable:
    """The table with every bin's R multiplied by ``r_scale`` (its std by the square root), and
    its continuous noise fit alike (``std = exp(p(t))``: ``log(r_scale) / 2`` added to ``p``)."""
    if r_scale == 1.0:
        return table
    data = table.to_dict()
    data["std_v"] = [float(np.sqrt(r_scale)) * x for x in table.std_v]
    if data.get("continuous_std") is not None:
        fit = dict(data["continuous_std"])
        fit["coefficients"] = [*fit["coefficients"][:-1], float(fit["coefficients"][-1]) + 0.5 * np.log(r_scale)]
        data["continuous_std"] = fit
    data.pop("variance_v2", None)
    data.pop("std_ci_v", None)
    data["source"] = f"{table.source}; R x {r_scale:.4g}"
    return NoiseTable.from_dict(data)


def check_std_scale(table: NoiseTable, factor: float, what: str = "the noise scale") -> None:
    """Refuse a factor on every bin's noise std that leaves no sensor noise model.

    The scaled std must stay within the bins' whole voltage span (wider, no reading tells
    anything: the bound :func:`ikf.io.read_model` puts on a model file) and have a variance
    above zero in double precision.

    Raises
    ------
    ModelError
        Naming ``what``, the factor and the bin.
    """
    if not (np.isfinite(factor) and factor > 0):
        raise ModelError(f"{what} must be a finite number > 0, got {factor!r}")
    std = factor * np.asarray(table.std_v, dtype=float)
    span = float(table.edges_v[-1] - table.edges_v[0])
    k = int(np.argmax(std))
    if std[k] > span:
        raise ModelError(f"{what} {factor:g} makes the noise std of bin {k} {std[k]:.3g} V, wider than the bins' "
                         f"whole span ({span:g} V): no reading would tell anything")
    k = int(np.argmin(std))
    if not std[k] ** 2 > 0:
        raise ModelError(f"{what} {factor:g} makes the noise of bin {k} vanish ({std[k]:.3g} V, a variance of 0 in "
                         "double precision)")


class _Prepared(NamedTuple):
    """What :func:`innovation_nll` needs of a log that no parameter changes (computed once)."""

    observations: object
    branch: object
    model: BinnedR
    start: object


def _prepare(log: Log, sensor: SensorCurve, table: NoiseTable, x0_m) -> _Prepared:
    observations = observe(log.voltage_v, sensor, table)
    branch = branch_readings(log.voltage_v, sensor, table, plain=observations)
    model = BinnedR.from_table(sensor, table)
    start = None if x0_m is not None else robust_start(log, observations, model.r_sequence(observations),
                                                       branch.near_distance_m)
    return _Prepared(observations, branch, model, start)


def _nll(log: Log, prepared: _Prepared, q0_m2: float, q1: float, r_scale: float, x0_m, gate: float,
         error_model: str = "random-walk", drift_q_per_s: float | None = None):
    model = prepared.model._replace(r_bins=np.asarray(prepared.model.r_bins) * float(r_scale))
    est = estimate(log, prepared.observations, model, speed_q(log.v_odo_mps, log.time_s, q0_m2, q1), x0_m,
                   gate=gate, branch=prepared.branch, start=prepared.start,
                   drift=drift_model(log, error_model, drift_q_per_s))
    res = est.result
    return _likelihood(res.status, res.innovation, res.innovation_variance, res.r, res.p_post, gate)


def _likelihood(status, innovation, innovation_variance, r, p_post, gate: float) -> tuple[float, int]:
    """``-log L`` of the readings a pass weighed (see the module) and their number.

    A reading the gate rejected counts as if it sat on the gate, with the variance it would
    have had (its R plus the step's variance, ``p_post``: no reading changed it).
    """
    used = status == USED
    s = np.where(used, innovation_variance, r + p_post)
    nis = np.where(used, innovation ** 2 / np.where(used, innovation_variance, 1.0), gate)
    weighed = used | ((status == GATED) & np.isfinite(s))
    value = 0.5 * np.sum((np.log(2 * np.pi * s) + np.minimum(nis, gate if gate > 0 else np.inf))[weighed])
    return float(value), int(weighed.sum())


def innovation_nll(log: Log, sensor: SensorCurve, table: NoiseTable, q0_m2: float, q1: float,
                   r_scale: float = 1.0, x0_m: float | None = None, gate: float = DEFAULT_GATE,
                   error_model: str = "random-walk") -> tuple[float, int]:
    """``-log L`` of the log's innovations under the proposed filter, and the readings counted.

    ``r_scale`` multiplies every bin's R (as :func:`scaled_table` would); ``error_model``
    is the filter's (:data:`~ikf.estimation.study.ERROR_MODELS`).
    """
    return _nll(log, _prepare(log, sensor, table, x0_m), q0_m2, q1, r_scale, x0_m, gate, error_model)


def _with_drive_lag(log: Log, lag_s: float) -> Log:
    from ikf.core.odometry import lagged_velocity

    if not lag_s:
        return log
    return Log(log.time_s, lagged_velocity(log.time_s, log.v_odo_mps, lag_s), log.voltage_v, log.x_ref_m,
               log.r_true_m2, log.notes)


def drive_lag_nll(log: Log, sensor: SensorCurve, table: NoiseTable, lags=None, x0_m: float | None = None,
                  gate: float = DEFAULT_GATE, q0_m2: float | None = None, q1: float = DEFAULT_Q1,
                  r_scale: float = 1.0) -> tuple[float, np.ndarray]:
    """The drive lag (s) of :data:`LAG_GRID_S` whose dead reckoning gives the log's innovations the
    highest likelihood (the other parameters fixed), and ``-log L`` of each lag tried."""
    lags = np.asarray(LAG_GRID_S if lags is None else lags, dtype=float)
    if q0_m2 is None:
        q0_m2 = float(speed_q(np.zeros(log.n_steps), log.time_s, None, 0.0)[0])
    prepared = _prepare(log, sensor, table, x0_m)
    values = np.array([_nll(_with_drive_lag(log, lag), prepared, q0_m2, q1, r_scale, x0_m, gate)[0]
                       for lag in lags])
    return float(lags[int(np.argmin(values))]), values


#: The second start of :func:`tune`'s speed term q1: with the default's large Q the filter
#: follows every reading, and the drive's lag hardly shows in the likelihood (on the robot
#: scenario the fit from the default alone stopped at 0.16 s for a true 0.3 s lag, at a far
#: lower likelihood than the lag's own).
SMALL_Q1_START = 0.01

#: The third start of :func:`tune`: ``q0`` at its floor (1e-4 of the default) and this speed
#: term. From the other two the fit stalled on the robot scenario (seed 1) at a lag of 0.295 s
#: and a speed term 80 times too large, 160 nats short of the quiet optimum at the true lag.
QUIET_START = (None, 1e-6)

#: Decades of the drift's random-walk variance per second that :func:`tune` starts from (the
#: best of them): Nelder-Mead from one start wandered to a Q ten times the default where the
#: likelihood is all but flat (a scale error that stays put: flat below 1e-8).
DRIFT_Q_GRID = (1e-10, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4)

#: Lagged logs :func:`tune` keeps while it searches (each is a copy of the log's velocities).
CASES_KEPT = 16


def tune(log: Log, sensor: SensorCurve, table: NoiseTable, x0_m: float | None = None,
         gate: float = DEFAULT_GATE, rounds: int = 2, error_model: str = "random-walk") -> Tuned:
    """Fit the drive's lag, ``q0``, ``q1`` and the R scale by maximising the innovation likelihood.

    ``rounds`` times: the drive lag (:data:`LAG_GRID_S`, refined between grid points) at the
    current Q and R scale (the first round at the start), then ``log q0, log q1, log R scale`` by Nelder-Mead
    from where they are; ``q0`` is kept above 1e-4 of its default (a Q of zero at
    standstill would claim a perfect odometer). The lag and Q are fitted in turn because
    each hides the other: at the default Q (large, for an untuned commanded velocity) the
    readings are followed so closely that the lag hardly shows in the likelihood; so the
    fit runs from two starts, the defaults and a small ``q1`` (:data:`SMALL_Q1_START`),
    and keeps the better; then all of them at once (:func:`_joint_refinement`). Keeps the
    defaults if nothing beats them. ``error_model``: the filter's
    (:data:`~ikf.estimation.study.ERROR_MODELS`); with a drift state the speed term ``q1`` is
    what the drift does not explain, and the drift's own random-walk variance per second is
    fitted with the others (from :data:`~ikf.estimation.study.DRIFT_PRIORS`): a scale error
    that stays put over the log is then learnt from all of it, not from the last minute.
    """
    q0_default = float(speed_q(np.zeros(log.n_steps), log.time_s, None, 0.0)[0])  # the default q0
    drift = error_model != "random-walk" and error_model in DRIFT_PRIORS
    defaults = [q0_default, DEFAULT_Q1, 1.0] + ([DRIFT_PRIORS[error_model][0]] if drift else [])
    theta = np.log(defaults)
    low = np.array([np.log(1e-4 * q0_default), -60.0, -60.0] + ([-60.0] if drift else []))
    plain = _prepare(log, sensor, table, x0_m)
    cases = {}  # per drive lag: the log and its start (the start depends on the travel; nothing else does)

    def case(lag: float):
        if lag not in cases:
            if len(cases) >= CASES_KEPT:  # a continuous search tries many lags: keep the latest few
                cases.pop(next(iter(cases)))
            lagged = _with_drive_lag(log, lag)
            cases[lag] = lagged, plain if plain.start is None else plain._replace(
                start=robust_start(lagged, plain.observations, plain.model.r_sequence(plain.observations),
                                   plain.branch.near_distance_m))
        return cases[lag]

    def objective(th, lag):
        q0, q1, scale, *drift_q = np.exp(np.clip(th, low, 30))
        return _nll(*case(lag), q0, q1, scale, x0_m, gate, error_model, *drift_q)[0]

    q0, q1, scale, *drift_q = np.exp(np.clip(theta, low, 30))
    default_nll, readings = _nll(*case(0.0), q0, q1, scale, x0_m, gate, error_model, *drift_q)  # objective(theta, 0)
    check_tune_readings(readings)

    def alternate(theta, best):
        drive_lag = 0.0
        for _ in range(int(rounds)):
            value, lag = _lag_search(lambda x: objective(theta, x), best)
            if lag is not None:
                best, drive_lag = value, lag
            found = optimize.minimize(lambda th: objective(th, drive_lag), theta, method="Nelder-Mead",
                                      options={"xatol": 1e-3, "fatol": 1e-3, "maxfev": 400})
            if found.fun < best:
                best, theta = float(found.fun), np.clip(found.x, low, 30)
        return best, theta, drive_lag

    def drift_decade(th, lag):  # the drift's Q from a grid of decades, the rest held
        if not drift:
            return th
        tries = [np.r_[th[:3], np.log(q)] for q in DRIFT_Q_GRID]
        return min(tries, key=lambda t: objective(t, lag))

    # Three starts: the defaults; a small speed term, where the lag shows sharply
    # (:data:`SMALL_Q1_START`); and a quiet process (:data:`QUIET_START`), where a drive that
    # only lags and misses its command by a constant factor has its optimum. The best fit wins.
    small = theta.copy()
    small[1] = np.log(SMALL_Q1_START)
    small = drift_decade(small, 0.0)
    quiet = drift_decade(np.r_[low[0], np.log(QUIET_START[1]), theta[2:]], 0.0)
    best, theta, drive_lag = min(alternate(theta, default_nll), alternate(small, objective(small, 0.0)),
                                 alternate(quiet, objective(quiet, 0.0)), key=lambda fit: fit[0])
    start = drift_decade(theta, drive_lag)
    value = objective(start, drive_lag)
    if value < best:
        best, theta = value, start
    best, theta, drive_lag = _joint_refinement(objective, best, theta, drive_lag, low)
    if best >= default_nll:
        theta, drive_lag = np.log(defaults), 0.0
    q0, q1, scale, *drift_q = (float(v) for v in np.exp(np.clip(theta, low, 30)))
    nll, n = _nll(*case(drive_lag), q0, q1, scale, x0_m, gate, error_model, *drift_q)
    return Tuned(q0, q1, scale, nll, default_nll, n, drive_lag, error_model, drift_q[0] if drift_q else None)


#: Steps of :func:`_joint_refinement`'s first simplex: ``log q0``, ``log q1``, ``log R scale``
#: (and the drift's ``log q``), then the lag (s).
JOINT_STEPS = (1.0, 1.0, 0.2, 0.05)
DRIFT_STEP = 1.0


def _joint_refinement(objective, best: float, theta: np.ndarray, drive_lag: float, low: np.ndarray):
    """All four parameters at once by Nelder-Mead, from where the alternating fit stopped.

    Fitting the lag and Q in turn stalls on the ridge where each hides the other: on the
    robot scenario (true lag 0.31 s, as an exact first-order lag) the alternation stopped
    at 0.28 s with a speed term 40 times too large, 190 nats below the joint optimum.
    Returns ``(value, theta, lag)``, the alternation's own if nothing better is found.
    """
    top, n = LAG_GRID_S[-1], theta.size
    steps = JOINT_STEPS[:3] + (DRIFT_STEP,) * (n - 3) + JOINT_STEPS[3:]
    start = np.r_[theta, drive_lag]
    simplex = np.vstack([start] + [start + step * np.eye(n + 1)[i] for i, step in enumerate(steps)])
    simplex[:, n] = np.clip(simplex[:, n], 0.0, top)
    if drive_lag + steps[n] > top:  # keep the lag's edge of the simplex inside the range
        simplex[n + 1, n] = max(drive_lag - steps[n], 0.0)
    found = optimize.minimize(lambda point: objective(point[:n], float(np.clip(point[n], 0.0, top))), start,
                              method="Nelder-Mead",
                              options={"initial_simplex": simplex, "xatol": 1e-4, "fatol": 1e-3,
                                       "maxfev": 200 * (n + 1)})
    if found.fun < best:
        return float(found.fun), np.clip(found.x[:n], low, 30), float(np.clip(found.x[n], 0.0, top))
    return best, theta, drive_lag


def read_tuned(path, kind: type | None = None):
    """A fit written by ``ikf tune``: a :class:`Tuned` (one sensor) or a :class:`TunedFused`
    (``--sensor ...``), as its ``kind`` field says; ``kind`` insists on one. A bad file is one
    :class:`~ikf.core.errors.ModelError` line naming what is wrong (a problem of the noise
    model, not of the log it is used on).
    """
    import json

    try:
        with open(path, encoding="utf-8") as handle:
            data = json.load(handle)
    except OSError as exc:
        raise ModelError(f"{path}: cannot read the tuned noise ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise ModelError(f"{path}: not a file from `ikf tune` (not valid JSON: {exc.msg} at line {exc.lineno})") from None
    except ValueError as exc:  # not UTF-8 text
        raise ModelError(f"{path}: not a file from `ikf tune` ({exc})") from None
    found = TunedFused if isinstance(data, dict) and data.get("kind") == "fused" else Tuned
    needed = [name for name in found._fields if name not in found._field_defaults]  # older files lack the rest
    missing = [name for name in needed if name not in data] if isinstance(data, dict) else None
    if missing is None or missing:
        what = f"it lacks {', '.join(map(repr, missing))}" if missing else "it is not a JSON object"
        raise ModelError(f"{path}: not a file from `ikf tune` ({what})")
    if kind is not None and found is not kind:
        made = "with --sensor" if found is TunedFused else "for one sensor (--voltage)"
        raise ModelError(f"{path}: this fit was made by `ikf tune` {made}; tune again with the options of this run")
    if found is TunedFused and not all(isinstance(data[k], dict) for k in ("r_scale", "lag_s")):
        raise ModelError(f"{path}: not a file from `ikf tune --sensor` (r_scale and lag_s must map sensors to numbers)")
    tuned = found(**{name: data[name] for name in found._fields if name in data})
    values = [("q0_m2", tuned.q0_m2), ("q1", tuned.q1), ("drive_lag_s", tuned.drive_lag_s)]
    from ikf.estimation.study import ERROR_MODELS

    if tuned.error_model not in ERROR_MODELS:
        raise ModelError(f"{path}: error_model must be one of {', '.join(ERROR_MODELS)}, got {tuned.error_model!r}")
    if found is Tuned:
        if (tuned.drift_q_per_s is None) != (tuned.error_model == "random-walk"):
            raise ModelError(f"{path}: drift_q_per_s must be {'null' if tuned.error_model == 'random-walk' else 'a number'} "
                             f"with the error model {tuned.error_model!r}, got {tuned.drift_q_per_s!r}")
        if tuned.drift_q_per_s is not None:
            values.append(("drift_q_per_s", tuned.drift_q_per_s))
    if found is TunedFused:
        values += [(f"r_scale of {k!r}", v) for k, v in tuned.r_scale.items()]
        values += [(f"lag_s of {k!r}", v) for k, v in tuned.lag_s.items()]
    else:
        values.append(("r_scale", tuned.r_scale))
    for name, value in values:
        positive = name.startswith(("q0_m2", "r_scale", "drift_q_per_s"))
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0 or (
                positive and value == 0):
            raise ModelError(f"{path}: {name} must be a finite number {'>' if positive else '>='} 0, got {value!r}")
    return tuned


# -- several sensors: Q, each sensor's R scale and its lag ------------------------------------

#: Lags tried for each sensor by :func:`tune_fused`, s.
LAG_GRID_S = tuple(np.round(np.arange(0.0, 0.81, 0.04), 2))


#: The lags are refined between grid points to this tolerance, s.
LAG_TOLERANCE_S = 0.005


def _lag_search(objective, best: float) -> tuple[float, float | None]:
    """The lag minimising ``objective``: :data:`LAG_GRID_S`, then a bounded scalar search
    between the best point's neighbours (the likelihood is smooth in the lag, the grid
    coarse for the few centimetres a lag's error costs). Returns the value and the lag, or
    ``(best, None)`` if nothing beats ``best``."""
    grid = np.asarray(LAG_GRID_S, dtype=float)
    values = np.array([objective(float(lag)) for lag in grid])
    k = int(np.argmin(values))
    value, lag = float(values[k]), float(grid[k])
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    if hi > lo:
        found = optimize.minimize_scalar(lambda x: objective(float(x)), bounds=(lo, hi), method="bounded",
                                         options={"xatol": LAG_TOLERANCE_S})
        if found.fun < value:
            value, lag = float(found.fun), float(found.x)
    return (value, lag) if value < best else (best, None)


class TunedFused(NamedTuple):
    """A fitted process noise, and each sensor's R scale and lag, for a fused filter.

    Attributes
    ----------
    q0_m2, q1 : float
        As :class:`Tuned`'s.
    r_scale, lag_s : dict of str to float
        Per sensor: the factor on its R and its lag (s).
    neg_log_likelihood, default_neg_log_likelihood : float
    readings : int
    drive_lag_s : float
        The lag with which the drive follows the logged (commanded) velocity, s.
    error_model : str
        The fused filter's error model the fit is for (``ikf tune --sensor ... --model``; a
        file written before it was recorded: the random walk).
    """

    q0_m2: float
    q1: float
    r_scale: dict
    lag_s: dict
    neg_log_likelihood: float
    default_neg_log_likelihood: float
    readings: int
    drive_lag_s: float = 0.0
    error_model: str = "random-walk"

    def to_json(self) -> dict:
        return {"kind": "fused", **self._asdict()}


def fused_nll(log, channels, prepared, q0_m2: float, q1: float, r_scales, lags, x0_m, p0_m2=None,
              gate: float = DEFAULT_GATE, models=None, drift=None) -> tuple[float, int]:
    """``-log L`` of a fused log's innovations under the proposed fused filter (see the module).

    A reading the gate rejected counts as if it sat on the gate, with the variance it
    would have had (its R plus the step's posterior variance). ``models``: the channels'
    proposed models, computed once by a caller that evaluates many scales (each bin's R
    is then multiplied by its sensor's scale, as :func:`scaled_table` would give it).
    """
    from ikf.estimation import fusion

    chans = [c._replace(lag_s=float(lag)) for c, lag in zip(channels, lags)]
    base = fusion.fused_models(chans, "proposed") if models is None else models
    scaled = [m._replace(r_bins=np.asarray(m.r_bins) * float(f)) for m, f in zip(base, r_scales)]
    est = fusion.fused_estimate(log, chans, scaled,
                                speed_q(log.v_odo_mps, log.time_s, q0_m2, q1), x0_m, p0_m2, gate=gate,
                                prepared=prepared, drift=drift)
    res = est.result
    p_post = res.p_post[:, None] if res.p_post.ndim == 1 else res.p_post[:, None, :]
    return _likelihood(res.status, res.innovation, res.innovation_variance, res.r, p_post, gate)


def tune_fused(log, channels, x0_m, p0_m2=None, gate: float = DEFAULT_GATE, rounds: int = 2,
               fit: str = "all", error_model: str = "random-walk") -> TunedFused:
    """Fit ``q0``, ``q1``, each sensor's R scale and lag by the innovation likelihood (no truth).

    Alternates a search of the drive's lag and of each sensor's lag (over :data:`LAG_GRID_S`,
    refined between grid points to :data:`LAG_TOLERANCE_S`) with a Nelder-Mead fit of
    ``log q0, log q1`` and the log R scales, from the defaults (R scale 1, the channels' own
    lags, no drive lag); keeps the defaults if nothing beats them. ``error_model``: the
    fused filter's (:data:`ikf.estimation.study.ERROR_MODELS`).
    """
    from ikf.estimation import fusion

    channels = fusion.check_channels(channels)
    prepared = fusion.prepare(log, channels)
    original = log
    drive_lag = 0.0
    n = len(channels)
    q0_default = float(speed_q(np.zeros(log.n_steps), log.time_s, None, 0.0)[0])
    lags = np.array([c.lag_s for c in channels], dtype=float)
    theta = np.log([q0_default, DEFAULT_Q1, *([1.0] * n)])

    free = {"all": slice(0, None), "r": slice(2, None), "lag": slice(0, 0)}[fit]

    low = np.array([np.log(1e-4 * q0_default)] + [-60.0] * (1 + n))  # q0 above 1e-4 of its default

    models = fusion.fused_models(channels, "proposed")
    from ikf.estimation.study import drift_model

    drift_of = lambda lg: drift_model(lg.sensor_log(channels[0].name), error_model)  # noqa: E731
    drift = drift_of(log)

    def nll_and_readings(th, lag):
        q0, q1, *scales = np.exp(np.clip(th, low, 30))
        return fused_nll(log, channels, prepared, q0, q1, scales, lag, x0_m, p0_m2, gate, models, drift)

    def nll(th, lag):
        return nll_and_readings(th, lag)[0]

    def nll_free(sub, lag):
        th = theta.copy()
        th[free] = sub
        return nll(th, lag)

    def drive_nll(lag):  # the drive's lag: the dead reckoning changes, the readings do not
        trial_log = fusion.with_drive_lag(original, lag) if lag else original
        q0, q1, *scales = np.exp(np.clip(theta, low, 30))
        return fused_nll(trial_log, channels, prepared, q0, q1, scales, lags, x0_m, p0_m2, gate, models,
                         drift_of(trial_log))[0]

    def sensor_nll(s, lag):
        trial = lags.copy()
        trial[s] = lag
        return nll(theta, trial)

    default, readings = nll_and_readings(theta, lags)
    check_tune_readings(readings)
    best = default
    for _ in range(rounds):
        value, lag = _lag_search(drive_nll, best)
        if lag is not None:
            best, drive_lag = value, lag
            log = fusion.with_drive_lag(original, lag) if lag else original
            drift = drift_of(log)
        for s in range(n):
            value, lag = _lag_search(lambda x: sensor_nll(s, x), best)
            if lag is not None:
                best = value
                lags = lags.copy()
                lags[s] = lag
        if theta[free].size:
            found = optimize.minimize(lambda sub: nll_free(sub, lags), theta[free], method="Nelder-Mead",
                                      options={"xatol": 1e-3, "fatol": 1e-3, "maxfev": 150 * (2 + n)})
            if found.fun < best:
                best = float(found.fun)
                theta = theta.copy()
                theta[free] = found.x
    q0, q1, *scales = (float(v) for v in np.exp(np.clip(theta, low, 30)))  # as the objective saw them
    final, readings = fused_nll(log, channels, prepared, q0, q1, scales, lags, x0_m, p0_m2, gate, models, drift)
    names = [c.name for c in channels]
    return TunedFused(q0, q1, dict(zip(names, scales)), dict(zip(names, map(float, lags))), final, default,
                      readings, drive_lag, error_model)


class Fitted(NamedTuple):
    """A fused log and its channels with a fit applied: what every filter then runs on.

    Attributes
    ----------
    log : FusedLog
        The log, its velocity passed through the fitted drive lag.
    channels : tuple of SensorChannel
        Each sensor's table scaled by its fitted R scale, its lag the fitted one (or the
        one given).
    q_m2 : ndarray
        The fitted ``q0 + q1 (v dt)^2`` per step on the lagged velocity, m^2.
    """

    log: object
    channels: tuple
    q_m2: np.ndarray


def fitted_channels(channels, fit: TunedFused, lags_given=None) -> tuple:
    """The sensors with a fit of ``ikf tune --sensor ...``: each table's R scaled by the sensor's
    R scale (:func:`scaled_table`), each lag the fit's unless ``lags_given`` (name -> s) has it."""
    from ikf.estimation import fusion

    given = lags_given or {}
    return tuple(c._replace(table=scaled_table(c.table, fit.r_scale.get(c.name, 1.0)),
                            lag_s=float(given.get(c.name, fit.lag_s.get(c.name, c.lag_s))))
                 for c in fusion.check_channels(channels))


def check_fit_sensors(fit: TunedFused, names, source) -> None:
    """Refuse a fit of ``ikf tune --sensor ...`` that has no R scale for one of the sensors
    ``names`` (:class:`~ikf.core.errors.InputValueError`, one line naming them and ``source``,
    the fit's file)."""
    missing = [name for name in names if name not in fit.r_scale]
    if missing:
        raise InputValueError(f"{source} has no fit for sensor(s) {', '.join(map(repr, missing))} (it has "
                              f"{', '.join(map(repr, fit.r_scale))}): run `ikf tune` with the same --sensor options")


def apply_fused_fit(log, channels, fit: TunedFused, lags_given=None, q1: float | None = None,
                    drive_lag_s: float | None = None) -> Fitted:
    """The process model ``ikf tune --sensor ...`` fitted, applied to a log and its sensors.

    The same for every filter of a comparison: the drive lag, the sensors' lags, ``Q`` and
    the R scale of each sensor's table (so the conventional filter's pooled R is scaled
    alike). ``lags_given`` (lags on the command line), ``q1`` and ``drive_lag_s``, when
    given, win over the fit's. ``Q`` is computed on the lagged velocity, as the tuner saw it.
    """
    from ikf.estimation import fusion

    chans = fitted_channels(channels, fit, lags_given)
    lag = fit.drive_lag_s if drive_lag_s is None else drive_lag_s
    lagged = fusion.with_drive_lag(log, lag) if lag else log
    q = speed_q(lagged.v_odo_mps, lagged.time_s, fit.q0_m2, fit.q1 if q1 is None else q1)
    return Fitted(lagged, chans, q)
