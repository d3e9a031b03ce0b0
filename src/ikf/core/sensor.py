"""A range sensor's reading-distance curve: forward, inverse, slope and regions.

A Sharp analog ranger's output voltage falls nonlinearly with distance on its valid
(far) branch and *folds back* below the peak (about 15 cm for the GP2Y0A02YK0F): closer
targets give lower voltages again, so one voltage maps to two distances there. This
module models the valid branch as a strictly monotone, C1-smooth curve and refuses to
invert anything outside it. Three curve forms share one interface (:class:`SensorCurve`):

``spline``
    A monotone piecewise-cubic Hermite interpolant (PCHIP, Fritsch-Carlson slopes) of
    the reading against inverse distance ``u = 1/L``, in which the Sharp curve is nearly
    straight.
``sharp``
    The standard Sharp form ``V = a / (L + b) + c``.
``linear``
    ``reading = g L + o`` (ultrasonic rangers and other linear sensors; the reading in
    its own unit, m or V).

Only evaluation and inversion live here (NumPy only, so that the estimator FMU can use
the curve in any host Python); fitting is :mod:`ikf.models.calibration`. Units: metres
and volts (or the linear sensor's own unit).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ikf.core.checks import check_array
from ikf.core.errors import SensorModelError, field_problem

#: Region codes returned by :meth:`SensorCurve.region`.
VALID = 0
TOO_FAR = 1  # reading beyond the far end of the branch (target beyond range or absent)
FOLDBACK = 2  # reading beyond the near end of the branch: near the peak, folded back, too near
NOT_FINITE = 3  # NaN or infinite reading (a dropped sample)
#: The curve forms of :class:`SensorCurve` and how many parameters each has (spline: knots).
CURVE_FORMS = {"spline": None, "sharp": 3, "linear": 2}
REGION_NAMES = {VALID: "valid", TOO_FAR: "too far", FOLDBACK: "fold-back", NOT_FINITE: "not finite"}


def pchip_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Fritsch-Carlson derivative estimates at the knots of a monotone cubic interpolant.

    The same estimates as :class:`scipy.interpolate.PchipInterpolator` (interior: the
    weighted harmonic mean of the neighbouring secant slopes, zero at a local extremum;
    ends: the three-point formula, limited to keep the shape).

    Parameters
    ----------
    x : ndarray, shape (n,)
        Strictly increasing abscissae, ``n >= 2``.
    y : ndarray, shape (n,)
        Ordinates.

    Returns
    -------
    ndarray, shape (n,)
    """
    h = np.diff(x)
    delta = np.diff(y) / h
    n = x.size
    d = np.zeros(n)
    if n == 2:
        d[:] = delta[0]
        return d
    w1 = 2.0 * h[1:] + h[:-1]
    w2 = h[1:] + 2.0 * h[:-1]
    same_sign = delta[:-1] * delta[1:] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        harmonic = (w1 + w2) / (w1 / delta[:-1] + w2 / delta[1:])
    d[1:-1] = np.where(same_sign, harmonic, 0.0)

    def edge(h0, h1, m0, m1):
        slope = ((2.0 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
        if np.sign(slope) != np.sign(m0):
            return 0.0
        if np.sign(m0) != np.sign(m1) and abs(slope) > abs(3.0 * m0):
            return 3.0 * m0
        return slope

    d[0] = edge(h[0], h[1], delta[0], delta[1])
    d[-1] = edge(h[-1], h[-2], delta[-1], delta[-2])
    return d


def _hermite(x: np.ndarray, y: np.ndarray, d: np.ndarray, t_of: np.ndarray, index: np.ndarray):
    """Value and derivative of the cubic Hermite piece ``index`` at local parameter ``t``."""
    h = x[index + 1] - x[index]
    t = t_of
    y0, y1 = y[index], y[index + 1]
    m0, m1 = d[index] * h, d[index + 1] * h
    t2, t3 = t * t, t * t * t
    value = (2 * t3 - 3 * t2 + 1) * y0 + (t3 - 2 * t2 + t) * m0 + (-2 * t3 + 3 * t2) * y1 + (t3 - t2) * m1
    dvalue_dt = (6 * t2 - 6 * t) * y0 + (3 * t2 - 4 * t + 1) * m0 + (-6 * t2 + 6 * t) * y1 + (3 * t2 - 2 * t) * m1
    return value, dvalue_dt / h


def sharp_voltage(distance_m, a: float, b: float, c: float) -> np.ndarray:
    """The Sharp form ``V = a / (L + b) + c`` (V), ``a`` in V m, ``b`` in m, ``c`` in V."""
    return a / (np.asarray(distance_m, dtype=float) + b) + c


def linear_reading(distance_m, gain: float, offset: float) -> np.ndarray:
    """The linear form ``reading = gain L + offset`` (the reading in its own unit)."""
    return gain * np.asarray(distance_m, dtype=float) + offset


#: Codes of the curve forms in :class:`BranchArrays` (for compiled loops).
FORM_CODES = {"spline": 0, "sharp": 1, "linear": 2}


class BranchArrays(NamedTuple):
    """A curve's valid branch as plain numbers and arrays, for :func:`branch_reading`.

    Attributes
    ----------
    form : int
        :data:`FORM_CODES` of the curve form.
    params : ndarray, shape (3,)
        ``(a, b, c)`` of ``sharp``, ``(gain, offset, 0)`` of ``linear``, zeros for a spline.
    u, v, d : ndarray, shape (n,)
        A spline's knots in ``u = 1/L`` (increasing), its readings times ``sign`` and their
        PCHIP slopes (empty arrays of size 2 for a parametric form).
    sign : float
        +1 for a falling curve (IR), -1 for a rising one.
    l_min, l_max : float
        The branch's distance span, m.
    """

    form: int
    params: np.ndarray
    u: np.ndarray
    v: np.ndarray
    d: np.ndarray
    sign: float
    l_min: float
    l_max: float


def branch_reading(x_m: float, form: int, a: float, b: float, c: float, u_knots, v_knots, d_knots, sign: float,
                   l_min: float, l_max: float) -> tuple[float, float]:
    """Noise-free reading ``h(x)`` and slope ``h'(x)`` of the valid branch at one position (scalars).

    The arithmetic of :meth:`SensorCurve.voltage` and :meth:`SensorCurve.slope` on the
    branch, for one position, in plain Python that compiles with Numba (a filter
    linearising the curve at its prediction, step by step). Beyond either end of the
    branch the curve is continued by its tangent at that end (the slope is the end's).
    The arguments are :class:`BranchArrays`' (``a, b, c``: its ``params``).
    """
    xc = min(max(x_m, l_min), l_max)
    if form == 1:
        value = a / (xc + b) + c
        slope = -a / ((xc + b) * (xc + b))
    elif form == 2:
        value = a * xc + b
        slope = a
    else:
        u = 1.0 / xc
        index, top = 0, u_knots.shape[0] - 2  # the last piece starting at or below u (bisection)
        while index < top:
            middle = (index + top + 1) // 2
            if u_knots[middle] <= u:
                index = middle
            else:
                top = middle - 1
        t = (u - u_knots[index]) / (u_knots[index + 1] - u_knots[index])
        on_branch, dv_du = _hermite(u_knots, v_knots, d_knots, t, index)
        value = sign * on_branch
        slope = -sign * dv_du * u * u
    return value + slope * (x_m - xc), slope


@dataclass(frozen=True, eq=False)
class SensorCurve:
    """Reading-distance curve of a range sensor on its valid branch.

    Build a spline from knots with the constructor, the parametric forms with
    :meth:`sharp` and :meth:`linear`; every form has the same methods.

    Parameters
    ----------
    knot_distance_m : array_like, shape (n,)
        Strictly increasing distances (m) of the curve's knots, from the near end of the
        valid branch ``L_min`` to its far end ``L_max``; ``n >= 3`` for a spline, exactly
        the two ends for a parametric form.
    knot_voltage_v : array_like, shape (n,)
        Reading at each knot; strictly monotone with distance (falling for an IR sensor).
        For a parametric form it is computed from ``parameters``.
    name : str
        What the curve describes (sensor, reflector, where it came from).
    foldback_distance_m, foldback_voltage_v : array_like, shape (m,)
        Optional knots below ``L_min`` (increasing distances, all ``< L_min``) used only by
        the *forward* model, so that a simulated target closer than the branch gives the
        folded-back voltage a real sensor gives. They are never inverted.
    form : {"spline", "sharp", "linear"}
        The curve form (see the module's description).
    parameters : tuple of float
        ``(a, b, c)`` for ``sharp``, ``(gain, offset)`` for ``linear``, empty for a spline.
    unit : str
        Unit of the reading ("V", or e.g. "m" for a ranger that reports distance).

    Notes
    -----
    The spline branch is :math:`V = f(u)`, :math:`u = 1/L`, with ``f`` the monotone PCHIP
    of the knots; its slope is :math:`dV/dL = -f'(u)/L^2`, and beyond ``L_max`` the forward
    model continues ``f`` linearly in ``u``. The parametric forms continue themselves.
    """

    knot_distance_m: np.ndarray
    knot_voltage_v: np.ndarray = None
    name: str = "sensor"
    foldback_distance_m: np.ndarray = field(default_factory=lambda: np.empty(0))
    foldback_voltage_v: np.ndarray = field(default_factory=lambda: np.empty(0))
    form: str = "spline"
    parameters: tuple = ()
    unit: str = "V"

    def __post_init__(self):
        if self.form not in CURVE_FORMS:
            raise SensorModelError(f"curve form must be one of {', '.join(CURVE_FORMS)}, got {self.form!r}")
        spline = self.form == "spline"
        distance = check_array("knot_distance_m", self.knot_distance_m, ndim=1, min_size=3 if spline else 2,
                               positive=True, increasing=True, error=SensorModelError)
        if spline:
            params = ()
            voltage = check_array("knot_voltage_v", self.knot_voltage_v, shape=(distance.size,),
                                  error=SensorModelError)
        else:
            if distance.size != 2:
                raise SensorModelError(f"a {self.form} curve's knots are its branch's two ends, got {distance.size}")
            params = tuple(float(x) for x in check_array(
                f"{self.form} curve parameters", self.parameters, shape=(CURVE_FORMS[self.form],),
                error=SensorModelError))
            if self.form == "sharp" and distance[0] + params[1] <= 0:
                raise SensorModelError(f"the sharp curve's b = {params[1]:.4g} m puts its pole at or beyond "
                                       f"the branch's near end {distance[0]:.4g} m")
            voltage = (sharp_voltage if self.form == "sharp" else linear_reading)(distance, *params)
        steps = np.diff(voltage)
        falling = voltage[-1] <= voltage[0]
        wrong = steps >= 0 if falling else steps <= 0
        if wrong.any():
            k = int(np.argmax(wrong))
            verb = "fall below" if falling else "rise above"
            raise SensorModelError(
                f"the curve must be strictly monotone with distance on its valid branch, but "
                f"{voltage[k + 1]:.4g} {self.unit} at {distance[k + 1]:.4g} m does not {verb} "
                f"{voltage[k]:.4g} {self.unit} at {distance[k]:.4g} m"
            )
        fold_d = check_array("foldback_distance_m", self.foldback_distance_m, ndim=1,
                             nonnegative=True, error=SensorModelError)
        fold_v = check_array("foldback_voltage_v", self.foldback_voltage_v, shape=(fold_d.size,),
                             error=SensorModelError)
        if fold_d.size and (np.any(np.diff(fold_d) <= 0) or fold_d[-1] >= distance[0]):
            raise SensorModelError(
                "foldback_distance_m must increase and stay below the branch's near end "
                f"{distance[0]:.4g} m, got {fold_d.tolist()}"
            )
        for attr, value in (("knot_distance_m", distance), ("knot_voltage_v", voltage),
                            ("foldback_distance_m", fold_d), ("foldback_voltage_v", fold_v)):
            value.setflags(write=False)
            object.__setattr__(self, attr, value)
        object.__setattr__(self, "parameters", params)
        object.__setattr__(self, "unit", str(self.unit))
        # Work on a falling curve internally: sign +1 for a falling curve, -1 for a rising one.
        sign = 1.0 if falling else -1.0
        object.__setattr__(self, "_sign", sign)
        if spline:  # the branch in u = 1/L is increasing: store it in that order once
            u = (1.0 / distance)[::-1]
            v = sign * voltage[::-1]
            object.__setattr__(self, "_u", u)
            object.__setattr__(self, "_v", v)
            object.__setattr__(self, "_d", pchip_slopes(u, v))

    @classmethod
    def sharp(cls, a: float, b: float, c: float, distance_span_m, **kwargs) -> "SensorCurve":
        """The Sharp form ``V = a / (L + b) + c`` on ``distance_span_m = (L_min, L_max)``."""
        return cls(distance_span_m, None, form="sharp", parameters=(a, b, c), **kwargs)

    @classmethod
    def linear(cls, gain: float, offset: float, distance_span_m, **kwargs) -> "SensorCurve":
        """``reading = gain L + offset`` on ``distance_span_m = (L_min, L_max)``."""
        return cls(distance_span_m, None, form="linear", parameters=(gain, offset), **kwargs)

    # -- the branch ------------------------------------------------------------------
    @property
    def distance_span_m(self) -> tuple[float, float]:
        """``(L_min, L_max)``: the distances of the valid branch, m."""
        return float(self.knot_distance_m[0]), float(self.knot_distance_m[-1])

    @property
    def voltage_span_v(self) -> tuple[float, float]:
        """``(lowest, highest)`` reading on the branch, the span it can be inverted on.

        For a falling (IR) curve this is ``(V(L_max), V(L_min))``.
        """
        ends = self.knot_voltage_v[[0, -1]]
        return float(ends.min()), float(ends.max())

    @property
    def rising(self) -> bool:
        """Whether the reading rises with distance (a linear ranger) instead of falling."""
        return self._sign < 0

    def branch_arrays(self) -> BranchArrays:
        """The valid branch as :class:`BranchArrays`, for :func:`branch_reading`."""
        params = np.zeros(3)
        params[:len(self.parameters)] = self.parameters
        if self.form == "spline":
            u, v, d = self._u, self._v, self._d
        else:
            u = v = d = np.zeros(2)
        l_min, l_max = self.distance_span_m
        return BranchArrays(FORM_CODES[self.form], params, u, v, d, float(self._sign), l_min, l_max)

    def _branch(self, u: np.ndarray):
        index = np.clip(np.searchsorted(self._u, u, side="right") - 1, 0, self._u.size - 2)
        t = (u - self._u[index]) / (self._u[index + 1] - self._u[index])
        return _hermite(self._u, self._v, self._d, t, index)

    def voltage(self, distance_m) -> np.ndarray:
        """Noise-free reading (V or the curve's unit) at ``distance_m`` (m), any distance >= 0.

        On the branch: the curve; beyond ``L_max``: a spline's linear continuation in
        ``1/L``, a parametric form itself; below ``L_min``: the fold-back knots (if any)
        joined to the branch's near end, which is what a real sensor shows for a target
        that is too close.
        """
        distance = np.asarray(distance_m, dtype=float)
        l_min, l_max = self.distance_span_m
        if self.form == "sharp":
            a, b, c = self.parameters
            with np.errstate(divide="ignore", invalid="ignore"):
                result = sharp_voltage(np.maximum(distance, l_min) if self.foldback_distance_m.size
                                       else distance, a, b, c)
        elif self.form == "linear":
            result = linear_reading(distance, *self.parameters)
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                u = 1.0 / np.clip(distance, l_min, None)
            on_branch, _ = self._branch(np.clip(u, self._u[0], self._u[-1]))
            beyond = self._v[0] + self._d[0] * (u - self._u[0])
            result = self._sign * np.where(distance > l_max, beyond, on_branch)
        if self.foldback_distance_m.size:
            fold_d = np.append(self.foldback_distance_m, l_min)
            fold_v = np.append(self.foldback_voltage_v, self.knot_voltage_v[0])
            near = np.interp(distance, fold_d, fold_v)
            result = np.where(distance < l_min, near, result)
        return result

    def slope(self, distance_m) -> np.ndarray:
        """Local slope dV/dL of the branch (V/m; negative for an IR sensor) at ``distance_m`` on the branch."""
        distance = np.clip(np.asarray(distance_m, dtype=float), *self.distance_span_m)
        if self.form == "sharp":
            a, b, _ = self.parameters
            return -a / (distance + b) ** 2
        if self.form == "linear":
            return np.full(distance.shape, self.parameters[0])
        u = 1.0 / distance
        _, dv_du = self._branch(u)
        return -self._sign * dv_du * u * u

    def region(self, voltage_v) -> np.ndarray:
        """Classify readings: :data:`VALID`, :data:`TOO_FAR`, :data:`FOLDBACK`, :data:`NOT_FINITE`.

        Beyond the far end's reading is :data:`TOO_FAR`, beyond the near end's
        :data:`FOLDBACK` (for an IR sensor: above the near end's voltage).
        """
        voltage = np.asarray(voltage_v, dtype=float)
        v_near, v_far = self.knot_voltage_v[0], self.knot_voltage_v[-1]
        codes = np.full(voltage.shape, VALID, dtype=np.int8)
        with np.errstate(invalid="ignore"):
            codes[self._sign * (voltage - v_far) < 0] = TOO_FAR
            codes[self._sign * (voltage - v_near) > 0] = FOLDBACK
        codes[~np.isfinite(voltage)] = NOT_FINITE
        return codes

    def distance(self, voltage_v) -> np.ndarray:
        """Distance (m) on the valid branch for ``voltage_v``; NaN off the branch.

        Readings beyond the branch's near end (near the peak or folded back) and beyond
        its far end are returned as NaN, never silently inverted; see :meth:`region` for
        why. The parametric forms invert in closed form; a spline is solved per piece by
        bracketed Newton iteration to machine precision.
        """
        voltage = np.asarray(voltage_v, dtype=float)
        valid = self.region(voltage) == VALID
        v = np.where(valid, voltage, self.knot_voltage_v[0])
        if self.form == "sharp":
            a, b, c = self.parameters
            return np.where(valid, a / (v - c) - b, np.nan)
        if self.form == "linear":
            gain, offset = self.parameters
            return np.where(valid, (v - offset) / gain, np.nan)
        v = self._sign * v
        index = np.clip(np.searchsorted(self._v, v, side="right") - 1, 0, self._u.size - 2)
        y0, y1 = self._v[index], self._v[index + 1]
        lo, hi = np.zeros(v.shape), np.ones(v.shape)
        t = np.clip((v - y0) / (y1 - y0), 0.0, 1.0)
        h = self._u[index + 1] - self._u[index]
        # Each reading stops where it converged (the others iterating on do not move it):
        # a reading's distance does not depend on the readings inverted beside it, so a
        # whole log and the estimator FMU's one reading per step give the same bits.
        done = np.zeros(v.shape, dtype=bool)
        for _ in range(60):
            value, dv_du = _hermite(self._u, self._v, self._d, t, index)
            residual = value - v
            lo = np.where(residual < 0, t, lo)
            hi = np.where(residual > 0, t, hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                newton = t - residual / (dv_du * h)
            inside = (newton > lo) & (newton < hi)
            t_next = np.where(inside, newton, 0.5 * (lo + hi))
            converged = np.abs(t_next - t) <= 1e-15
            t = np.where(done, t, t_next)
            done |= converged
            if done.all():
                break
        u = self._u[index] + t * h
        return np.where(valid, 1.0 / u, np.nan)

    # -- serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain JSON-ready form; :meth:`from_dict` restores it exactly."""
        data = {"name": self.name, "form": self.form, "unit": self.unit}
        if self.form == "spline":
            data.update(knot_distance_m=self.knot_distance_m.tolist(), knot_voltage_v=self.knot_voltage_v.tolist())
        else:
            data.update(parameters=list(self.parameters), distance_span_m=list(self.distance_span_m))
        data.update(foldback_distance_m=self.foldback_distance_m.tolist(),
                    foldback_voltage_v=self.foldback_voltage_v.tolist())
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "SensorCurve":
        """Build from :meth:`to_dict`'s form (a file without ``form`` is a spline); a missing
        key is a :class:`SensorModelError`."""
        try:
            form = str(data.get("form", "spline"))
            common = dict(name=str(data.get("name", "sensor")), unit=str(data.get("unit", "V")),
                          foldback_distance_m=data.get("foldback_distance_m", []),
                          foldback_voltage_v=data.get("foldback_voltage_v", []))
            if form == "spline":
                return cls(knot_distance_m=data["knot_distance_m"], knot_voltage_v=data["knot_voltage_v"], **common)
            return cls(knot_distance_m=data["distance_span_m"], form=form, parameters=tuple(data["parameters"]),
                       **common)
        except (KeyError, TypeError) as exc:
            raise SensorModelError(field_problem("sensor curve description", exc)) from exc
