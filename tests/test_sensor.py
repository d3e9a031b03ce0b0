import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from ikf.core.errors import SensorModelError
from ikf.models.defaults import datasheet_points
from ikf.core.sensor import FOLDBACK, NOT_FINITE, TOO_FAR, VALID, SensorCurve


def test_curve_follows_the_datasheet_points_within_read_off_resolution(sensor):
    distance, voltage = datasheet_points()
    branch = distance >= 0.20
    deviation = np.abs(sensor.voltage(distance[branch]) - voltage[branch])
    assert deviation.max() < 0.009  # read-off resolution is about 0.012 V
    # The slope's magnitude falls steadily with distance (no read-off wiggles).
    magnitude = np.abs(sensor.slope(np.linspace(0.20, 1.50, 5000)))
    assert np.all(np.diff(magnitude) < 0)


def test_branch_is_strictly_monotone_and_matches_scipy_pchip(sensor):
    distance = np.linspace(0.20, 1.50, 20001)
    voltage = sensor.voltage(distance)
    assert np.all(np.diff(voltage) < 0)
    # Independent oracle: scipy's PCHIP of the same knots in u = 1/L.
    knots_u = 1.0 / sensor.knot_distance_m[::-1]
    reference = PchipInterpolator(knots_u, sensor.knot_voltage_v[::-1])
    u = 1.0 / distance
    np.testing.assert_allclose(voltage, reference(u), atol=1e-12)
    np.testing.assert_allclose(sensor.slope(distance), -reference.derivative()(u) * u * u, rtol=1e-10)


def test_slope_matches_a_finite_difference(sensor):
    distance = np.linspace(0.21, 1.49, 500)
    h = 1e-6
    numeric = (sensor.voltage(distance + h) - sensor.voltage(distance - h)) / (2 * h)
    np.testing.assert_allclose(sensor.slope(distance), numeric, rtol=1e-5)


def test_inverse_round_trips_on_the_valid_branch(sensor):
    distance = np.linspace(0.20, 1.50, 50001)
    np.testing.assert_allclose(sensor.distance(sensor.voltage(distance)), distance, rtol=0, atol=1e-12)
    voltage = np.linspace(*sensor.voltage_span_v, 10001)
    np.testing.assert_allclose(sensor.voltage(sensor.distance(voltage)), voltage, atol=1e-12)


def test_foldback_is_flagged_and_never_inverted(sensor):
    # A target at 10 cm folds back to a voltage the branch also reaches (~22 cm):
    # the forward model gives Sharp's fold-back value...
    assert sensor.voltage(0.10) == pytest.approx(2.3171)
    assert sensor.voltage(0.1522) == pytest.approx(2.7561)
    # ...and a reading above the branch's near end is never turned into a distance.
    near_end = sensor.voltage_span_v[1]
    readings = np.array([near_end + 0.01, 2.7, sensor.voltage_span_v[0] - 0.01, np.nan, 1.0])
    np.testing.assert_array_equal(sensor.region(readings), [FOLDBACK, FOLDBACK, TOO_FAR, NOT_FINITE, VALID])
    distance = sensor.distance(readings)
    assert np.isnan(distance[:4]).all() and np.isfinite(distance[4])


def test_beyond_the_far_end_the_curve_keeps_falling(sensor):
    voltage = sensor.voltage(np.array([1.5, 1.8, 2.5, 4.0]))
    assert np.all(np.diff(voltage) < 0)
    assert np.all(sensor.region(voltage[1:]) == TOO_FAR)


def test_a_non_monotone_curve_is_refused_with_the_offending_knot():
    with pytest.raises(SensorModelError, match=r"1\.2 V at 1 m does not fall below 1\.2 V at 0\.5 m"):
        SensorCurve([0.2, 0.5, 1.0], [2.0, 1.2, 1.2])
    with pytest.raises(SensorModelError, match="strictly increasing"):
        SensorCurve([0.2, 0.2, 1.0], [2.0, 1.2, 0.5])
    with pytest.raises(ValueError, match="foldback_distance_m"):  # domain errors are ValueErrors
        SensorCurve([0.2, 0.5, 1.0], [2.0, 1.2, 0.5], foldback_distance_m=[0.1, 0.3],
                    foldback_voltage_v=[2.0, 2.5])


def test_round_trip_through_a_dict(sensor):
    copy = SensorCurve.from_dict(sensor.to_dict())
    distance = np.linspace(0.0, 2.0, 301)
    np.testing.assert_array_equal(copy.voltage(distance), sensor.voltage(distance))
    with pytest.raises(SensorModelError, match="knot_voltage_v"):
        SensorCurve.from_dict({"knot_distance_m": [0.2, 0.5, 1.0]})


def test_sharp_form_matches_its_closed_form_and_inverts():
    a, b, c = 0.30, 0.03, 0.06
    curve = SensorCurve.sharp(a, b, c, (0.08, 0.80), name="GP2Y0A21YK-like")
    distance = np.linspace(0.08, 0.80, 2001)
    np.testing.assert_allclose(curve.voltage(distance), a / (distance + b) + c, rtol=1e-14)
    np.testing.assert_allclose(curve.distance(curve.voltage(distance)), distance, rtol=1e-12)
    h = 1e-7
    numeric = (curve.voltage(distance[1:-1] + h) - curve.voltage(distance[1:-1] - h)) / (2 * h)
    np.testing.assert_allclose(curve.slope(distance[1:-1]), numeric, rtol=1e-6)
    v_far, v_near = curve.voltage_span_v
    assert v_far == pytest.approx(a / 0.83 + c) and v_near == pytest.approx(a / 0.11 + c)
    np.testing.assert_array_equal(curve.region([v_near + 0.01, v_far - 0.01, np.nan, 1.0]),
                                  [FOLDBACK, TOO_FAR, NOT_FINITE, VALID])
    copy = SensorCurve.from_dict(curve.to_dict())
    assert copy.form == "sharp" and copy.parameters == curve.parameters
    with pytest.raises(SensorModelError, match="pole"):
        SensorCurve.sharp(0.3, -0.1, 0.0, (0.08, 0.8))


def test_a_rising_linear_ranger_flags_both_ends_the_right_way_round():
    gain, offset = 1.01, 0.006
    ranger = SensorCurve.linear(gain, offset, (0.12, 3.0), unit="m")
    assert ranger.rising and ranger.voltage_span_v == (pytest.approx(gain * 0.12 + offset),
                                                       pytest.approx(gain * 3.0 + offset))
    reading = np.array([0.05, 1.0, 3.2])
    np.testing.assert_array_equal(ranger.region(reading), [FOLDBACK, VALID, TOO_FAR])
    np.testing.assert_allclose(ranger.distance(1.0), (1.0 - offset) / gain)
    np.testing.assert_allclose(ranger.slope([0.5, 2.0]), gain)
    copy = SensorCurve.from_dict(ranger.to_dict())
    assert copy.unit == "m" and copy.parameters == ranger.parameters
    # A rising spline inverts like a falling one (oracle: the line it interpolates).
    spline = SensorCurve([0.2, 1.0, 2.0, 3.0], linear_reading_of([0.2, 1.0, 2.0, 3.0]), unit="m")
    assert spline.rising
    np.testing.assert_allclose(spline.distance(spline.voltage([0.5, 2.5])), [0.5, 2.5], rtol=1e-12)


def linear_reading_of(distance):
    return 1.01 * np.asarray(distance) + 0.006


def test_an_old_curve_description_without_a_form_loads_as_a_spline(sensor):
    old = {"name": "old", "knot_distance_m": sensor.knot_distance_m.tolist(),
           "knot_voltage_v": sensor.knot_voltage_v.tolist()}
    copy = SensorCurve.from_dict(old)
    assert copy.form == "spline"
    np.testing.assert_array_equal(copy.voltage([0.3, 1.0]), sensor.voltage([0.3, 1.0]))
