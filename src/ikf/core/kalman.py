"""The indirect (error-state) Kalman filter: pure predict/update functions and one pass.

The state is the *error* of the dead-reckoned position,

.. math:: e(k) = x_{dr}(k) - x(k),

a random walk with variance ``Q`` per step (the odometry's error growth). The IR sensor
gives a position ``x_ir = x + n``, so the measurement

.. math:: z(k) = x_{dr}(k) - x_{ir}(k) = e(k) - n(k)

observes the error with noise variance ``R(k)``. The corrected position is
``x_hat = x_dr - e_hat``. Per step, with prior ``(e, P)``:

.. math::
    S = P + R, \\quad K = P / S, \\quad
    e^+ = e + K (z - e), \\quad P^+ = (1 - K) P, \\qquad
    e^-_{k+1} = e^+_k, \\quad P^-_{k+1} = P^+_k + Q.

These are the paper's equations (3)-(4) (with its typesetting corrected: ``P``, not
``x_sensor``, in the covariance lines, and ``Q`` and ``R`` variances, not standard
deviations). :func:`paper_filter` keeps the paper's own notation reachable.

A step whose ``z`` or ``R`` is not finite is a *missed observation*: predict only
(``K = 0``). ``R`` may change every step (a leading time axis), which is how the proposed
filter switches R by voltage bin.

The update may also be made in the sensor's own units (:func:`update_voltage`, the
extended Kalman update on the error state with ``V = h(x_dr - e) + n``, linearised at the
prediction, ``R = sigma_V^2``; :func:`sensor_update_voltage` with its screening): no
inverse of the curve, Gaussian innovations. Its gain, innovation and R are reported as the
distance form's equivalents (:func:`linearised_reading`).

:func:`step` is the one implementation of the arithmetic: the estimator FMU calls it
directly and :func:`ikf.estimation.filtering.filter_pass` runs it, compiled with Numba,
over whole arrays. This module needs NumPy at most (it runs inside the FMUs).
"""

from __future__ import annotations

import math


def predict(err: float, p: float, q: float) -> tuple[float, float]:
    """Time update of the random-walk error: ``(e, P) -> (e, P + Q)``."""
    return err, p + q


def update(err: float, p: float, z: float, r: float) -> tuple[float, float, float, float, float]:
    """Measurement update with ``z = e + w``, ``var(w) = R``.

    Returns
    -------
    err_post, p_post, gain, innovation, innovation_variance : float
    """
    innovation_variance = p + r
    gain = p / innovation_variance
    innovation = z - err
    # P+ = (1 - K) P = K R: the product form has no cancellation when R << P (1 - K would
    # lose its digits), so P+ <= min(P, R) holds in floating point too.
    return err + gain * innovation, gain * r, gain, innovation, innovation_variance


def step(err: float, p: float, z: float, r: float, q: float):
    """One filter cycle: update with ``z`` (unless missed), then predict to the next step.

    Parameters
    ----------
    err, p : float
        Prior error estimate (m) and variance (m^2) at this step.
    z : float
        Measurement ``x_dr - x_ir`` (m); NaN for a missed observation.
    r : float
        Measurement noise variance (m^2); NaN or infinite for a missed observation.
    q : float
        Process noise variance added by the prediction to the next step (m^2).

    Returns
    -------
    tuple
        ``(err_post, p_post, gain, innovation, innovation_variance, observed,
        err_next, p_next)``; for a missed step the innovation terms are NaN and the gain 0.
    """
    observed = math.isfinite(z) and math.isfinite(r)
    if observed:
        err_post, p_post, gain, innovation, innovation_variance = update(err, p, z, r)
    else:
        err_post, p_post, gain, innovation, innovation_variance = err, p, 0.0, math.nan, math.nan
    err_next, p_next = predict(err_post, p_post, q)
    return err_post, p_post, gain, innovation, innovation_variance, observed, err_next, p_next


def predicted_bin(x_pred_m: float, distance_edges_m) -> int:
    """Index (in distance order) of the bin that the *predicted* position falls in.

    Parameters
    ----------
    x_pred_m : float
        Predicted position, m.
    distance_edges_m : array, shape (n + 1,)
        Bin edges as distances, increasing (the voltage edges through the sensor curve).
        Beyond either end the nearest bin is taken (the last one for a NaN position).
    """
    # The first interior edge above x_pred, by bisection: x_pred < edges[j] is False, then
    # True, along the increasing edges (always False for NaN: the last bin).
    low, high = 1, distance_edges_m.shape[0] - 1
    while low < high:
        middle = (low + high) // 2
        if x_pred_m < distance_edges_m[middle]:
            high = middle
        else:
            low = middle + 1
    return low - 1


def step_r(err_prior: float, r: float, x_dr_m: float, distance_edges_m, r_by_bin_m2) -> float:
    """The R (m^2) of one step: ``r`` itself, or by the prediction rule if one is given.

    With a non-empty ``r_by_bin_m2`` (in distance order) an observed step (finite ``r``)
    takes the R of the bin of its predicted position ``x_dr - err_prior``. Choosing the bin
    from the prediction instead of the current reading keeps R independent of that
    reading's noise: a bin chosen by the noisy voltage gives readings whose noise raised
    the voltage into a quieter bin more weight than the others, and biases the estimate
    (see ``BinnedR`` in :mod:`ikf.core.noise`).
    """
    if r_by_bin_m2.shape[0] == 0 or not math.isfinite(r):  # no rule, or a missed reading
        return r
    return r_by_bin_m2[predicted_bin(x_dr_m - err_prior, distance_edges_m)]


# -- screening: whether a reading is used (acceptance by prediction, fold-back, gate) --------

#: Status of a step, as :func:`screen` decides it.
USED = 0  # the reading updated the filter
MISSED = 1  # no reading (dropped sample, or an R that is not finite)
NOT_OBSERVABLE = 2  # the predicted position lies outside the sensor's valid range
OFF_BRANCH = 3  # the prediction is inside but the reading is off the branch: an outlier
FOLDBACK = 4  # the fold-back branch explains the reading better than the valid one: rejected
GATED = 5  # the normalised innovation squared exceeded the gate: an outlier
SCREEN_NAMES = {USED: "used", MISSED: "missed", NOT_OBSERVABLE: "not observable by prediction",
                OFF_BRANCH: "off the branch while predicted inside", FOLDBACK: "fold-back resolved (rejected)",
                GATED: "rejected by the gate"}
#: Default gate: the chi-square threshold of the normalised innovation squared (1 degree of
#: freedom: 9 is 3 sigma, a 0.27 % false rejection rate; robot_localization's Mahalanobis
#: threshold is the anchor), and how many consecutive rejections re-acquire.
DEFAULT_GATE = 9.0
DEFAULT_PATIENCE = 10
#: The prediction must lie this many prior standard deviations inside the near end of the
#: valid range: there the fold-back branch gives voltages of the valid one (a target just
#: closer than the peak reads as one just beyond it), and a prediction that might be on
#: either side cannot tell them apart.
NEAR_MARGIN_SIGMA = 2.0


def normalised_innovation_squared(innovation: float, innovation_variance: float) -> float:
    """NIS ``nu^2 / S``: chi-square with one degree of freedom for a consistent filter."""
    return innovation * innovation / innovation_variance


def screen(err: float, p: float, z: float, r: float, dropped: bool, x_dr_m: float, z_near: float,
           accepting: bool, lo_m: float, hi_m: float, gate: float, run: int, patience: int, z_last: float):
    """Decide whether a reading is used, before :func:`step`.

    Parameters
    ----------
    err, p : float
        Prior error estimate (m) and variance (m^2).
    z : float
        ``x_dr - x_ir`` of the reading on the valid branch, m (NaN: none).
    r : float
        Its R, m^2 (after :func:`step_r`); not finite: missed.
    dropped : bool
        The sample itself is missing (NaN voltage).
    x_dr_m : float
        Dead-reckoned position, m.
    z_near : float
        ``x_dr - x_near`` for the fold-back branch's reading of the same voltage, m
        (NaN: the voltage has no fold-back pre-image).
    accepting : bool
        Decide observability by the prediction ``x_dr - err`` lying in ``[lo_m, hi_m]``
        (the sensor's valid range), at least :data:`NEAR_MARGIN_SIGMA` prior standard
        deviations above ``lo_m``. Off: a reading without ``z`` is simply missed.
    gate : float
        Chi-square threshold on the NIS; ``<= 0`` turns the gate off.
    run : int
        Consecutive gate rejections so far.
    patience : int
        After this many consecutive rejections the next reading re-acquires: the prior
        variance is raised to its squared innovation (so its NIS is below 1), which lets a
        filter locked out by a wrong estimate recover. ``<= 0``: never.
    z_last : float
        ``z`` of the last rejected reading (NaN: none). A reading re-acquires only if it
        agrees with it (their difference within the gate of its variance ``2 R``): a run
        of rejections from a lost track agrees with itself, a spike after it does not,
        and a filter must not re-acquire on a spike.

    Returns
    -------
    status : int
        :data:`USED`, :data:`MISSED`, :data:`NOT_OBSERVABLE`, :data:`OFF_BRANCH`,
        :data:`FOLDBACK` or :data:`GATED`.
    p_added : float
        Variance added to the prior before the update (re-acquisition), m^2.
    run : int
        The updated count of consecutive rejections.
    z_last : float
        ``z`` of the last rejected reading, updated.
    """
    if dropped:
        return MISSED, 0.0, run, z_last
    if accepting:
        x_pred = x_dr_m - err
        if not (lo_m + NEAR_MARGIN_SIGMA * math.sqrt(p) <= x_pred <= hi_m):
            return NOT_OBSERVABLE, 0.0, run, z_last
        if not math.isfinite(z):
            return OFF_BRANCH, 0.0, run, z_last
        if math.isfinite(z_near) and abs(z_near - err) < abs(z - err):
            return FOLDBACK, 0.0, run, z_last
    elif not math.isfinite(z):
        return MISSED, 0.0, run, z_last
    if not math.isfinite(r):
        return MISSED, 0.0, run, z_last
    if gate > 0.0:
        nu2 = (z - err) * (z - err)
        if nu2 > gate * (p + r):
            if patience <= 0 or run + 1 < patience:
                return GATED, 0.0, run + 1, z
            if not ((z - z_last) * (z - z_last) <= gate * 2.0 * r):  # NaN z_last: no agreement yet
                return GATED, 0.0, run, z  # a spike, not a lost track: keep waiting
            return USED, nu2 - p, 0, z  # re-acquire on this reading
    return USED, 0.0, 0, z_last


def process_noise(step_m, q0_m2: float, q1: float):
    """Speed-dependent process noise per step, m^2: ``Q = q0 + q1 (v dt)^2``.

    A commanded velocity's scale error makes the dead-reckoning error grow with the
    distance travelled per step ``v dt`` (m, any shape), not only with time (``q0``).
    """
    return q0_m2 + q1 * step_m * step_m


# -- several sensors: each reading screened and used in turn, one prediction per step --------

def screen_reading(err: float, p: float, z: float, r_used: float, dropped: bool, x_dr_m: float, z_near: float,
                   lo_m: float, hi_m: float, gate: float, run: int, patience: int, z_last: float):
    """One sensor's screening of a reading whose R is chosen: acceptance (if ``lo_m``, ``hi_m``
    are finite) and the gate (if ``gate > 0``) by :func:`screen`, else missed when ``z`` or
    ``r_used`` is not finite.

    Returns
    -------
    tuple
        ``(status, p_added, run, z_last)`` as :func:`screen`.
    """
    accepting = math.isfinite(lo_m) and math.isfinite(hi_m)
    status, added = USED, 0.0
    if accepting or gate > 0.0:
        status, added, run, z_last = screen(err, p, z, r_used, dropped, x_dr_m, z_near, accepting, lo_m, hi_m,
                                            gate, run, patience, z_last)
    elif not (math.isfinite(z) and math.isfinite(r_used)):
        status = MISSED
    return status, added, run, z_last


def sensor_screen(err: float, p: float, z: float, r: float, dropped: bool, x_dr_m: float, z_near: float,
                  lo_m: float, hi_m: float, gate: float, run: int, patience: int, z_last: float,
                  distance_edges_m, r_by_bin_m2):
    """One sensor's reading at one step: its R rule and its screening (see :func:`sensor_update`).

    Returns
    -------
    tuple
        ``(r_used, status, p_added, run, z_last)``; the reading updates the filter when
        ``status`` is :data:`USED` and both ``z`` and ``r_used`` are finite.
    """
    r_used = step_r(err, r, x_dr_m, distance_edges_m, r_by_bin_m2)
    status, added, run, z_last = screen_reading(err, p, z, r_used, dropped, x_dr_m, z_near, lo_m, hi_m, gate, run,
                                                patience, z_last)
    return r_used, status, added, run, z_last


def sensor_update(err: float, p: float, z: float, r: float, dropped: bool, x_dr_m: float, z_near: float,
                  lo_m: float, hi_m: float, gate: float, run: int, patience: int, z_last: float,
                  distance_edges_m, r_by_bin_m2):
    """One sensor's reading at one step: its R rule, its screening and its update (no prediction).

    The sequential form of the multi-sensor update: the sensors' noises are independent,
    so updating with each scalar reading in turn (each seeing the posterior of the one
    before) equals the stacked update of all of them, with no matrix inverse, and each
    reading keeps its own R rule, gate and acceptance. With one sensor, this followed by
    :func:`predict` is exactly :func:`step_r`, :func:`screen` and :func:`step`.

    Parameters
    ----------
    err, p : float
        Error estimate (m) and variance (m^2) before this reading.
    z, r, dropped, z_near : float, float, bool, float
        As :func:`screen` (``z`` and ``z_near`` against this sensor's own dead-reckoned
        position ``x_dr_m``, delayed by its lag).
    lo_m, hi_m : float
        The sensor's valid range; NaN: no acceptance by prediction.
    gate : float
        This sensor's chi-square gate; ``<= 0``: off.
    run, patience, z_last : int, int, float
        This sensor's consecutive gate rejections, the re-acquisition count and its last
        rejected ``z`` (see :func:`screen`).
    distance_edges_m, r_by_bin_m2 : ndarray
        Its per-bin R rule (see :func:`step_r`); an empty ``r_by_bin_m2``: ``r`` as given.

    Returns
    -------
    tuple
        ``(err, p, gain, innovation, innovation_variance, r_used, status, p_added, run,
        z_last)``: the state after the reading, what the update used (gain 0 and NaN
        innovation when not used), the :func:`screen` status, the variance added by a
        re-acquisition and the new screening state.
    """
    r_used, status, added, run, z_last = sensor_screen(err, p, z, r, dropped, x_dr_m, z_near, lo_m, hi_m, gate,
                                                       run, patience, z_last, distance_edges_m, r_by_bin_m2)
    p += added
    if status == USED and math.isfinite(z) and math.isfinite(r_used):
        err, p, gain, innovation, innovation_variance = update(err, p, z, r_used)
        return err, p, gain, innovation, innovation_variance, r_used, status, added, run, z_last
    return err, p, 0.0, math.nan, math.nan, r_used, status, added, run, z_last


# -- the update in the sensor's own units (volts), linearised at the prediction ----------------

#: The proposed filter's updates (``--update``): the paper's, on the distance inverted from the
#: reading with R in m^2, or in the sensor's own units, linearised at the prediction with the
#: table's sigma_V^2 (:func:`update_voltage`). The default is chosen by the Monte Carlo
#: studies (see the README).
UPDATES = ("distance", "voltage")
DEFAULT_UPDATE = "voltage"


def update_voltage(err: float, p: float, v: float, h: float, slope: float, r_v: float):
    """EKF update of the error state with the reading itself (volts, or a ranger's own unit).

    With ``x = x_dr - e`` the reading is ``V = h(x) + n``, ``var(n) = R_V``; linearised at
    the prediction ``x_pred = x_dr - e``: ``h(x) ~ h(x_pred) - h'(x_pred) (e_true - e)``, so

    .. math:: \\nu = V - h(x_{pred}), \\quad H = -h'(x_{pred}), \\quad S = H^2 P + R_V, \\quad
              K = P H / S, \\quad e^+ = e + K \\nu, \\quad P^+ = P R_V / S.

    No inverse of the curve is needed; ``R_V`` is the voltage noise variance the paper's
    table gives directly. ``P+`` in the product form ``(1 - K H) P = P R_V / S`` has no
    cancellation when ``R_V << H^2 P``.

    Parameters
    ----------
    err, p : float
        Prior error (m) and variance (m^2).
    v : float
        The reading (V).
    h, slope : float
        ``h(x_pred)`` (V) and ``h'(x_pred)`` (V/m), nonzero.
    r_v : float
        The reading's noise variance, V^2.

    Returns
    -------
    tuple
        ``(err_post, p_post, gain, innovation, innovation_variance)`` as :func:`update`,
        the last three in the distance form's terms (so that every pass reports alike):
        the gain ``K H`` (dimensionless), the innovation ``nu / H`` (m) and its variance
        ``S / H^2`` (m^2); the NIS ``nu^2 / S`` is the same in either unit.
    """
    big_h = -slope
    innovation = v - h
    s = big_h * big_h * p + r_v
    gain = p * big_h / s
    return err + gain * innovation, p * r_v / s, gain * big_h, innovation / big_h, s / (big_h * big_h)


def linearised_reading(err: float, v: float, h: float, slope: float, r_v: float) -> tuple[float, float]:
    """The reading of :func:`update_voltage` as a distance measurement, for the screening.

    ``z = e + nu / H`` (m) and ``R = R_V / H^2`` (m^2): the update of :func:`update` with
    them is the voltage update, and their NIS against the prior is the NIS in volts, so
    acceptance, fold-back resolution, the gate and re-acquisition decide alike in both
    units. NaN for a flat curve (``h' = 0``: the reading says nothing about the position).
    """
    if slope == 0.0 or not (math.isfinite(slope) and math.isfinite(h)):
        return math.nan, math.nan
    big_h = -slope
    return err + (v - h) / big_h, r_v / (big_h * big_h)


def sensor_screen_voltage(err: float, p: float, z: float, r: float, dropped: bool, x_dr_m: float, z_near: float,
                          lo_m: float, hi_m: float, gate: float, run: int, patience: int, z_last: float,
                          distance_edges_m, r_by_bin_v2, v: float, h: float, slope: float):
    """The R rule and screening of :func:`sensor_update_voltage`, on the :func:`linearised_reading`.

    Returns
    -------
    tuple
        ``(z_lin, r_lin, r_v, status, p_added, run, z_last)``: the linearised reading (m) and its
        R (m^2), NaN where it has none; the reading's own variance (V^2); and the screening's
        outcome as :func:`sensor_screen` gives it. The update with ``z_lin, r_lin`` is the
        update in volts, so the two-state error model uses it as it is.
    """
    r_v = step_r(err, r, x_dr_m, distance_edges_m, r_by_bin_v2)
    z_lin, r_lin = math.nan, math.nan
    if math.isfinite(z) and math.isfinite(v) and math.isfinite(r_v):
        z_lin, r_lin = linearised_reading(err, v, h, slope, r_v)
    status, added, run, z_last = screen_reading(err, p, z_lin, r_lin, dropped, x_dr_m, z_near, lo_m, hi_m, gate,
                                                run, patience, z_last)
    return z_lin, r_lin, r_v, status, added, run, z_last


def sensor_update_voltage(err: float, p: float, z: float, r: float, dropped: bool, x_dr_m: float, z_near: float,
                          lo_m: float, hi_m: float, gate: float, run: int, patience: int, z_last: float,
                          distance_edges_m, r_by_bin_v2, v: float, h: float, slope: float):
    """:func:`sensor_update` with the update in the sensor's own units (:func:`update_voltage`).

    The same screening as the distance form: a reading with no distance on the valid
    branch (``z`` NaN) is missed or off the branch as there; otherwise acceptance, the
    fold-back comparison with ``z_near``, the gate and re-acquisition see the
    :func:`linearised_reading`, whose NIS is the NIS in volts.

    Parameters
    ----------
    err, p, z, r, dropped, x_dr_m, z_near, lo_m, hi_m, gate, run, patience, z_last
        As :func:`sensor_update`.
    distance_edges_m, r_by_bin_v2 : ndarray
        The per-bin rule of the *reading's* noise variance (V^2, distance order): the
        bin of the predicted position (:func:`step_r`).
    v : float
        The reading (V).
    h, slope : float
        The curve's reading ``h(x_pred)`` and slope ``h'(x_pred)`` at the prediction
        ``x_pred = x_dr_m - err`` (:func:`ikf.core.sensor.branch_reading`).

    Returns
    -------
    tuple
        As :func:`sensor_update`; ``r_used`` is the linearised reading's R (m^2).
    """
    z_lin, r_lin, r_v, status, added, run, z_last = sensor_screen_voltage(
        err, p, z, r, dropped, x_dr_m, z_near, lo_m, hi_m, gate, run, patience, z_last, distance_edges_m,
        r_by_bin_v2, v, h, slope)
    p += added
    if status == USED and math.isfinite(z_lin) and math.isfinite(r_lin):
        err, p, gain, innovation, innovation_variance = update_voltage(err, p, v, h, slope, r_v)
        return err, p, gain, innovation, innovation_variance, r_lin, status, added, run, z_last
    return err, p, 0.0, math.nan, math.nan, r_lin, status, added, run, z_last


# -- the two-state error model: position error and a drift of the odometry ----------------

#: The error models of ``ikf run --model``: the paper's random walk, or the position error
#: plus a drift of the odometry, a scale error of the (commanded) velocity or a velocity bias.
ERROR_MODELS = ("random-walk", "scale", "bias")
#: The drift's random-walk variance per second and its prior std: a scale error (fraction
#: of the command not travelled) of up to some 20 %, or a bias of a few cm/s, that wander slowly.
DRIFT_PRIORS = {"scale": (1e-6, 0.2), "bias": (1e-6, 0.05)}


def update_drift(err: float, drift: float, p00: float, p01: float, p11: float, z: float, r: float):
    """Measurement update of the two-state error ``(e, d)`` with ``z = e + w``, ``var(w) = R``.

    .. math:: S = P_{00} + R, \\quad K = (P_{00}, P_{01}) / S, \\quad
              (e, d) \\mathrel{+}= K (z - e), \\quad P^+ = P - K K^T S.

    Returns
    -------
    tuple
        ``(err, drift, p00, p01, p11, gain, innovation, innovation_variance)`` (``gain``: the
        position error's).
    """
    s = p00 + r
    k0 = p00 / s
    k1 = p01 / s
    nu = z - err
    # P00+ = K0 R (as update): no cancellation when R << P00.
    return (err + k0 * nu, drift + k1 * nu, k0 * r, p01 * (1.0 - k0), p11 - k1 * p01, k0, nu, s)


def predict_drift(err: float, drift: float, p00: float, p01: float, p11: float, g: float, q: float,
                  q_drift: float):
    """Time update of the two-state error: ``e' = e + g d``, ``d' = d`` (a random walk of variance ``q_drift``).

    ``g`` is what the drift multiplies over the step: ``dt`` for a velocity bias ``d``
    (m/s), the commanded travel ``v dt`` for a velocity scale error ``d`` (the fraction of
    the command the robot does not travel). ``q`` is the position error's own noise.
    """
    return (err + g * drift, drift, p00 + 2.0 * g * p01 + g * g * p11 + q, p01 + g * p11, p11 + q_drift)
