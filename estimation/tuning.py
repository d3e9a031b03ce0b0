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

from ikf.core.errors import ModelError
from ikf.core.kalman import DEFAULT_GATE, GATED, USED
from ikf.core.noise import BinnedR, branch_readings, observe
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve
from ikf.estimation.study import DEFAULT_Q1, estimate, robust_start, speed_q
from ikf.models.log import Log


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
    """

    q0_m2: float
    q1: float
    r_scale: float
    neg_log_likelihood: float
    default_neg_log_likelihood: float
    readings: int

    def to_json(self) -> dict:
        return self._asdict()


def scaled_table(table: NoiseTable, r_scale: float) -> NoiseTable:
    """The table with every bin's R multiplied by ``r_scale`` (its std by the square root)."""
    if r_scale == 1.0:
        return table
    data = table.to_dict()
    data["std_v"] = [float(np.sqrt(r_scale)) * x for x in table.std_v]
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


def innovation_nll(log: Log, sensor: SensorCurve, table: NoiseTable, q0_m2: float, q1: float,
                   r_scale: float = 1.0, x0_m: float | None = None, gate: float = DEFAULT_GATE) -> tuple[float, int]:
    """``-log L`` of the log's innovations under the proposed filter, and the readings counted."""
    observations = observe(log.voltage_v, sensor, table)
    branch = branch_readings(log.voltage_v, sensor, table)
    model = BinnedR.from_table(sensor, scaled_table(table, r_scale))
    start = None if x0_m is not None else robust_start(log, observations, model.r_sequence(observations),
                                                       branch.near_distance_m)
    est = estimate(log, observations, model, speed_q(log.v_odo_mps, log.time_s, q0_m2, q1), x0_m,
                   gate=gate, branch=branch, start=start)
    res = est.result
    weighed = (res.status == USED) | (res.status == GATED)
    nu = (res.z - res.err_prior)[weighed]
    s = (res.p_prior + res.r)[weighed]
    nis = nu * nu / s
    if gate > 0:
        nis = np.minimum(nis, gate)
    return float(0.5 * np.sum(np.log(2 * np.pi * s) + nis)), int(weighed.sum())


def tune(log: Log, sensor: SensorCurve, table: NoiseTable, x0_m: float | None = None,
         gate: float = DEFAULT_GATE) -> Tuned:
    """Fit ``q0``, ``q1`` and the R scale by maximising the innovation likelihood of the log."""
    q0_default = float(speed_q(np.zeros(log.n_steps), log.time_s, None, 0.0)[0])  # the default q0
    start = np.log([q0_default, DEFAULT_Q1, 1.0])

    def objective(theta):
        q0, q1, scale = np.exp(np.clip(theta, -60, 30))
        return innovation_nll(log, sensor, table, q0, q1, scale, x0_m, gate)[0]

    default_nll, _ = innovation_nll(log, sensor, table, q0_default, DEFAULT_Q1, 1.0, x0_m, gate)
    found = optimize.minimize(objective, start, method="Nelder-Mead",
                              options={"xatol": 1e-3, "fatol": 1e-3, "maxfev": 400})
    theta = found.x if found.fun <= default_nll else start
    q0, q1, scale = (float(v) for v in np.exp(theta))
    nll, n = innovation_nll(log, sensor, table, q0, q1, scale, x0_m, gate)
    return Tuned(q0, q1, scale, nll, default_nll, n)


def read_tuned(path) -> Tuned:
    """A :class:`Tuned` written by ``ikf tune``; a bad file is one :class:`~ikf.core.errors.ModelError` line
    (a problem of the noise model, not of the log it is used on)."""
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
    missing = [name for name in Tuned._fields if name not in data] if isinstance(data, dict) else None
    if missing is None or missing:
        what = f"it lacks {', '.join(map(repr, missing))}" if missing else "it is not a JSON object"
        raise ModelError(f"{path}: not a file from `ikf tune` ({what})")
    tuned = Tuned(**{name: data[name] for name in Tuned._fields})
    for name in ("q0_m2", "q1", "r_scale"):
        value = getattr(tuned, name)
        if not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0 or (name != "q1" and value == 0):
            raise ModelError(f"{path}: {name} must be a finite number > 0, got {value!r}")
    return tuned
