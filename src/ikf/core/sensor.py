"""The IR range sensor's voltage-distance curve: forward, inverse, slope and regions.

A Sharp analog ranger's output voltage falls nonlinearly with distance on its valid
(far) branch and *folds back* below the peak (about 15 cm for the GP2Y0A02YK0F): closer
targets give lower voltages again, so one voltage maps to two distances there. This
module models the far branch as a strictly monotone, C1-smooth curve and refuses to
invert anything outside it.

The curve is a monotone piecewise-cubic Hermite interpolant (PCHIP, Fritsch-Carlson
slopes) of voltage against inverse distance ``u = 1/L``, in which the Sharp curve is
nearly straight. It is written with NumPy only, so that the estimator FMU can use it in
any host Python. Units: metres and volts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ikf.core.checks import check_array
from ikf.core.errors import SensorModelError

#: Region codes returned by :meth:`SensorCurve.region`.
VALID = 0
TOO_FAR = 1  # voltage below the far end of the branch (target beyond range or absent)
FOLDBACK = 2  # voltage above the near end of the branch: near the peak or folded back
NOT_FINITE = 3  # NaN or infinite reading (a dropped sample)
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


@dataclass(frozen=True, eq=False)
class SensorCurve:
    """Voltage-distance curve of an analog range sensor on its valid (far) branch.

    Parameters
    ----------
    knot_distance_m : array_like, shape (n,)
        Strictly increasing distances (m) of the curve's knots, from the near end of the
        valid branch ``L_min`` to its far end ``L_max``; ``n >= 3``.
    knot_voltage_v : array_like, shape (n,)
        Output voltage (V) at each knot; must fall strictly with distance.
    name : str
        What the curve describes (sensor, reflector, where it came from).
    foldback_distance_m, foldback_voltage_v : array_like, shape (m,)
        Optional knots below ``L_min`` (increasing distances, all ``< L_min``) used only by
        the *forward* model, so that a simulated target closer than the branch gives the
        folded-back voltage a real sensor gives. They are never inverted.

    Notes
    -----
    The branch is :math:`V = f(u)`, :math:`u = 1/L`, with ``f`` the monotone PCHIP of the
    knots. The slope on the branch is

    .. math:: \\frac{dV}{dL} = -\\frac{f'(u)}{L^2}.

    Beyond ``L_max`` the forward model continues ``f`` linearly in ``u``.
    """

    knot_distance_m: np.ndarray
    knot_voltage_v: np.ndarray
    name: str = "sensor"
    foldback_distance_m: np.ndarray = field(default_factory=lambda: np.empty(0))
    foldback_voltage_v: np.ndarray = field(default_factory=lambda: np.empty(0))

    def __post_init__(self):
        distance = check_array("knot_distance_m", self.knot_distance_m, ndim=1, min_size=3,
                               positive=True, increasing=True, error=SensorModelError)
        voltage = check_array("knot_voltage_v", self.knot_voltage_v, shape=(distance.size,),
                              error=SensorModelError)
        rises = np.diff(voltage) >= 0
        if rises.any():
            k = int(np.argmax(rises))
            raise SensorModelError(
                f"the curve must fall strictly with distance on its valid branch, but "
                f"{voltage[k + 1]:.4g} V at {distance[k + 1]:.4g} m does not fall below "
                f"{voltage[k]:.4g} V at {distance[k]:.4g} m"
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
        # The branch in u = 1/L is increasing: store it in that order once.
        u = (1.0 / distance)[::-1]
        v = voltage[::-1]
        object.__setattr__(self, "_u", u)
        object.__setattr__(self, "_v", v)
        object.__setattr__(self, "_d", pchip_slopes(u, v))

    # -- the branch ------------------------------------------------------------------
    @property
    def distance_span_m(self) -> tuple[float, float]:
        """``(L_min, L_max)``: the distances of the valid branch, m."""
        return float(self.knot_distance_m[0]), float(self.knot_distance_m[-1])

    @property
    def voltage_span_v(self) -> tuple[float, float]:
        """``(V(L_max), V(L_min))``: the voltages the branch can be inverted on, V."""
        return float(self.knot_voltage_v[-1]), float(self.knot_voltage_v[0])

    def _branch(self, u: np.ndarray):
        index = np.clip(np.searchsorted(self._u, u, side="right") - 1, 0, self._u.size - 2)
        t = (u - self._u[index]) / (self._u[index + 1] - self._u[index])
        return _hermite(self._u, self._v, self._d, t, index)

    def voltage(self, distance_m) -> np.ndarray:
        """Noise-free output voltage (V) at ``distance_m`` (m), any distance >= 0.

        On the branch: the PCHIP curve; beyond ``L_max``: its linear continuation in
        ``1/L``; below ``L_min``: the fold-back knots (if any) joined to the branch's
        near end, which is what a real sensor shows for a target that is too close.
        """
        distance = np.asarray(distance_m, dtype=float)
        l_min, l_max = self.distance_span_m
        with np.errstate(divide="ignore", invalid="ignore"):
            u = 1.0 / np.clip(distance, l_min, None)
        on_branch, _ = self._branch(np.clip(u, self._u[0], self._u[-1]))
        beyond = self._v[0] + self._d[0] * (u - self._u[0])
        result = np.where(distance > l_max, beyond, on_branch)
        if self.foldback_distance_m.size:
            fold_d = np.append(self.foldback_distance_m, l_min)
            fold_v = np.append(self.foldback_voltage_v, self.knot_voltage_v[0])
            near = np.interp(distance, fold_d, fold_v)
            result = np.where(distance < l_min, near, result)
        return result

    def slope(self, distance_m) -> np.ndarray:
        """Local slope dV/dL of the branch (V/m, negative) at ``distance_m`` on the branch."""
        distance = np.asarray(distance_m, dtype=float)
        u = 1.0 / distance
        _, dv_du = self._branch(np.clip(u, self._u[0], self._u[-1]))
        return -dv_du * u * u

    def region(self, voltage_v) -> np.ndarray:
        """Classify readings: :data:`VALID`, :data:`TOO_FAR`, :data:`FOLDBACK`, :data:`NOT_FINITE`."""
        voltage = np.asarray(voltage_v, dtype=float)
        v_far, v_near = self.voltage_span_v
        codes = np.full(voltage.shape, VALID, dtype=np.int8)
        with np.errstate(invalid="ignore"):
            codes[voltage < v_far] = TOO_FAR
            codes[voltage > v_near] = FOLDBACK
        codes[~np.isfinite(voltage)] = NOT_FINITE
        return codes

    def distance(self, voltage_v) -> np.ndarray:
        """Distance (m) on the valid branch for ``voltage_v`` (V); NaN off the branch.

        Readings above the branch's near-end voltage (near the peak or folded back) and
        below its far-end voltage are returned as NaN, never silently inverted; see
        :meth:`region` for why. Solved per piece by bracketed Newton iteration to
        machine precision.
        """
        voltage = np.asarray(voltage_v, dtype=float)
        valid = self.region(voltage) == VALID
        v = np.where(valid, voltage, self._v[0])
        index = np.clip(np.searchsorted(self._v, v, side="right") - 1, 0, self._u.size - 2)
        y0, y1 = self._v[index], self._v[index + 1]
        lo, hi = np.zeros(v.shape), np.ones(v.shape)
        t = np.clip((v - y0) / (y1 - y0), 0.0, 1.0)
        h = self._u[index + 1] - self._u[index]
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
            t = t_next
            if converged.all():
                break
        u = self._u[index] + t * h
        return np.where(valid, 1.0 / u, np.nan)

    # -- serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain JSON-ready form; :meth:`from_dict` restores it exactly."""
        return {
            "name": self.name,
            "knot_distance_m": self.knot_distance_m.tolist(),
            "knot_voltage_v": self.knot_voltage_v.tolist(),
            "foldback_distance_m": self.foldback_distance_m.tolist(),
            "foldback_voltage_v": self.foldback_voltage_v.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> "SensorCurve":
        """Build from :meth:`to_dict`'s form; a missing key is a :class:`SensorModelError`."""
        try:
            return cls(
                knot_distance_m=data["knot_distance_m"],
                knot_voltage_v=data["knot_voltage_v"],
                name=str(data.get("name", "sensor")),
                foldback_distance_m=data.get("foldback_distance_m", []),
                foldback_voltage_v=data.get("foldback_voltage_v", []),
            )
        except (KeyError, TypeError) as exc:
            raise SensorModelError(f"sensor curve description lacks or mistypes {exc}") from exc
