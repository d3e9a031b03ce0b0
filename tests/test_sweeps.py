"""Realistic synthetic sweeps (ikf.models.sweeps) and calibration with defaults on each kind.

The oracle is the generator itself: the true branch, the noise-free curve and each
sample's true noise std. A longer coverage measurement is ``benchmarks/bench_calibration.py``.
"""

import re

import numpy as np
import pytest

from ikf.core.errors import CalibrationError, InputValueError
from ikf.models.calibration import MIN_AUTO_BINS, calibrate
from ikf.models.sweeps import ADC_STEP_V, sweep, sweep_models, true_bin_std

KINDS = list(sweep_models())
#: Sweeps per kind behind the coverage figure (a few seconds in all).
REPEATS = 4


@pytest.fixture(scope="module")
def calibrated():
    """``{kind: [(sweep, calibration with defaults), ...]}`` over REPEATS seeds each."""
    out = {}
    for i, kind in enumerate(KINDS):
        runs = []
        for r in range(REPEATS):
            sw = sweep(kind, np.random.default_rng([9, i, r]))
            runs.append((sw, calibrate(sw.distance_m, sw.reading)))
        out[kind] = runs
    return out


def test_sweeps_look_like_real_logs():
    for i, kind in enumerate(KINDS):
        sw = sweep(kind, np.random.default_rng([1, i]))
        model = sw.model
        assert 2000 <= sw.distance_m.size <= 5000
        near, far = model.branch_m
        assert sw.distance_m.min() < near  # starts inside the fold-back / dead zone
        # Rows in time order: the rig goes back and forth and stops (repeated distances).
        assert np.sum(np.diff(np.sign(np.diff(sw.distance_m))) != 0) >= 2
        assert np.unique(sw.distance_m).size < 0.97 * sw.distance_m.size
        finite = np.isfinite(sw.reading)
        assert 0 < np.sum(~finite) < 0.02 * finite.size
        steps = sw.reading[finite] / model.step
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
        f, n = model.spike_fraction, sw.spike.size
        assert 0.01 <= f <= 0.03 and abs(sw.spike.mean() - f) <= 4 * np.sqrt(f * (1 - f) / n)
        if model.step == ADC_STEP_V:
            assert 0.020 <= sw.std.min() and sw.std.max() <= 0.150
        # The far end: beyond the floor (or the end of the track) the reading stays put.
        beyond = sw.distance_m > far
        if beyond.any():
            assert np.ptp(sw.clean[beyond]) == 0.0
    one_sided = sweep("GP2Y0A21YK", np.random.default_rng(2))
    spikes = one_sided.reading[one_sided.spike] - one_sided.clean[one_sided.spike]
    assert np.all(spikes[np.isfinite(spikes)] > 0)
    two_sided = sweep("GP2Y0A41SK", np.random.default_rng(2))
    spikes = two_sided.reading[two_sided.spike] - two_sided.clean[two_sided.spike]
    assert (spikes > 0).any() and (spikes < 0).any()


def test_sweeps_come_from_the_generator_given():
    a = sweep("ultrasonic", np.random.default_rng(5))
    b = sweep("ultrasonic", np.random.default_rng(5))
    c = sweep("ultrasonic", np.random.default_rng(6))
    np.testing.assert_array_equal(a.reading, b.reading)
    assert not np.array_equal(a.distance_m, c.distance_m)
    with pytest.raises(InputValueError, match="unknown sensor kind 'GP2D12'"):
        sweep("GP2D12", np.random.default_rng(0))


@pytest.mark.parametrize("kind", KINDS)
def test_defaults_find_the_branch_and_fit_the_curve_within_its_noise(calibrated, kind):
    within = []
    for sw, found in calibrated[kind]:
        near, far = sw.model.branch_m
        length = far - near
        error = max(abs(found.branch.near_m - near), abs(found.branch.far_m - far)) / length
        assert error <= 0.10, (found.branch, sw.model.branch_m)
        within.append(error <= 0.05)
        # The curve within its noise where both the detected and the true branch hold:
        # RMS under a third of the noise std, nowhere beyond 1.5 of it (the worst is the peak).
        d = np.linspace(max(near, found.branch.near_m), min(far, found.branch.far_m), 500)
        truth = sw.model.clean(d)
        ratio = np.abs(found.sensor.voltage(d) - truth) / sw.model.noise_std(truth)
        assert np.sqrt(np.mean(ratio ** 2)) <= 1 / 3 and ratio.max() <= 1.5, ratio.max()
        assert found.sensor_kind == ("linear" if kind == "ultrasonic" else "ir")
        assert found.outliers_rejected <= 1.5 * sw.spike.sum()
    # Both ends within 5 % of the true branch's length in most sweeps (measured over many
    # in benchmarks/bench_calibration.py).
    assert np.mean(within) >= 0.75, within


def test_bin_std_ci_covers_the_truth_over_repeated_sweeps(calibrated):
    covered = []
    for kind in KINDS:
        for sw, found in calibrated[kind]:
            truth = true_bin_std(sw, found.branch[:2], found.sensor, found.table)
            low, high = found.table.std_ci_v.T
            covered.append((low <= truth) & (truth <= high))
    coverage = np.mean(covered)
    # Nominal 95 %; with 200 bin-sweeps a binomial standard error is 1.5 points. An interval
    # a third too narrow covers about 85 %, one twice too wide all but never misses.
    assert 0.90 <= coverage <= 0.99, coverage


def test_continuous_noise_fit_follows_the_true_noise(calibrated):
    for kind in ("GP2Y0A21YK", "GP2Y0A710K0F", "ultrasonic"):
        sw, found = calibrated[kind][0]
        fit = found.table.continuous
        d = np.linspace(found.branch.near_m, found.branch.far_m, 200)
        clean = found.sensor.voltage(d)
        x = d if fit.variable == "distance" else clean
        truth = np.sqrt(sw.model.noise_std(sw.model.clean(d)) ** 2 + sw.model.step ** 2 / 12.0)
        assert np.all(np.abs(fit.std(x) / truth - 1.0) < 0.2), kind


def test_a_truly_sparse_bin_is_still_named():
    sw = sweep("GP2Y0A710K0F", np.random.default_rng(3))
    assert calibrate(sw.distance_m, sw.reading, bins=5, bins_by="width").bins_by == "width"
    gap = (sw.distance_m > 1.3) & (sw.distance_m < 1.9)  # the rig never stood there
    distance, reading = sw.distance_m[~gap], sw.reading[~gap]
    with pytest.raises(CalibrationError, match=r"too few samples \(--min-count 30\): bin") as info:
        calibrate(distance, reading, bins=5, bins_by="width")
    # The named bins lie where the samples are missing (V(1.9 m) .. V(1.3 m) on the true curve).
    v_lo, v_hi = sw.model.clean(np.array([1.9, 1.3]))
    named = re.findall(r"bin \d+ \((\d\.\d+)-(\d\.\d+) V\)", str(info.value))
    assert named
    for lo, hi in named:
        assert float(hi) > v_lo and float(lo) < v_hi
    assert "--bins-by count" in str(info.value)
    # By default the bins fall back to equal counts, and say so.
    assert calibrate(distance, reading, bins=5).bins_by == "count"
    # Too few samples in all for 10 bins: asked for 10, an error that names the bins; by
    # default the most bins they fill, and the result says so.
    few = np.arange(sw.reading.size) < 250
    with pytest.raises(CalibrationError, match=r"bin \d+ \(.* V\) has \d+ samples"):
        calibrate(sw.distance_m[few], sw.reading[few], bins=10)
    fewer = calibrate(sw.distance_m[few], sw.reading[few])
    n = fewer.table.n_bins
    assert MIN_AUTO_BINS <= n < 10 and np.all(fewer.table.count >= 30)
    assert fewer.bins_note.startswith(f"{n} bins, not 10") and fewer.to_json()["bins"]["note"] == fewer.bins_note
    # ... and no more than they fill: one bin more is short of samples.
    with pytest.raises(CalibrationError, match="too few samples"):
        calibrate(sw.distance_m[few], sw.reading[few], bins=n + 1, bins_by="count")
    assert calibrate(sw.distance_m, sw.reading).bins_note == ""
    # Below MIN_AUTO_BINS bins of --min-count samples it is an error again.
    with pytest.raises(CalibrationError, match=r"too few samples \(--min-count 90\): bin"):
        calibrate(sw.distance_m[few], sw.reading[few], min_count=90)


def test_row_order_and_nan_cells_do_not_matter():
    sw = sweep("GP2Y0A41SK", np.random.default_rng(4))
    found = calibrate(sw.distance_m, sw.reading)
    order = np.random.default_rng(0).permutation(sw.distance_m.size)
    shuffled = calibrate(sw.distance_m[order], sw.reading[order])
    assert found.samples_not_finite == np.sum(~np.isfinite(sw.reading)) == shuffled.samples_not_finite
    assert shuffled.branch.near_m == pytest.approx(found.branch.near_m, rel=0.05)
    assert shuffled.branch.far_m == pytest.approx(found.branch.far_m, rel=0.05)
    np.testing.assert_allclose(shuffled.table.std_v, found.table.std_v, rtol=0.1)


def test_generator_settings_beyond_the_defaults():
    base = sweep("GP2Y0A21YK", np.random.default_rng(8))
    loud = sweep("GP2Y0A21YK", np.random.default_rng(8), 2000, noise=(0.15, 0.15), two_sided=True,
                 spike_fraction=0.03)
    assert loud.distance_m.size == 2000 and np.allclose(loud.std, 0.15)
    assert abs(loud.spike.mean() - 0.03) < 0.015 and base.model.two_sided is False
    spikes = loud.reading[loud.spike] - loud.clean[loud.spike]
    assert (spikes[np.isfinite(spikes)] < 0).any()
    with pytest.raises(InputValueError, match="cannot change curve"):
        sweep("GP2Y0A21YK", np.random.default_rng(8), curve=None)


@pytest.mark.parametrize("case, message", [
    ("swapped", r"changes from row to row \d+x more than the voltage column .*look swapped"),
    ("noise only", r"do not fall or rise significantly with distance anywhere in .*--distance and --voltage"),
    ("plateau only", r"do not fall or rise significantly .* the sweep covers the sensor's range"),
    ("time column", r"grow from row to row in 100.0 % of the rows while the distance goes back and forth: a time or "
                    r"counter column\? check that --voltage names the sensor's column"),
    ("too few", (r"too few samples \(--min-count 30\): bin \d+ \(.* V\) has \d+ samples.* set fewer --bins, "
                 r"or a lower --min-count$")),
])
def test_deliberately_bad_sweeps_say_what_and_which_option(case, message):
    sw = sweep("GP2Y0A21YK", np.random.default_rng(12))
    d, v = sw.distance_m, sw.reading
    if case == "swapped":
        d, v = v, d
    elif case == "noise only":
        v = np.round(np.random.default_rng(1).normal(1.0, 0.1, d.size) / ADC_STEP_V) * ADC_STEP_V
    elif case == "plateau only":
        d, v = d[d > 0.85], v[d > 0.85]
    elif case == "time column":
        v = np.arange(d.size) / 17.0
    else:  # fewer than MIN_AUTO_BINS bins of 30 on the branch
        d, v = d[::25], v[::25]  # 120 samples: over MIN_SAMPLES, under 90 on the branch
    with pytest.raises(CalibrationError, match=message) as info:
        calibrate(d, v)
    assert "\n" not in str(info.value)


def test_sweeps_without_a_foldback_or_with_a_rising_output_still_calibrate():
    sw = sweep("GP2Y0A21YK", np.random.default_rng(13))
    past_peak = sw.distance_m > 0.1
    found = calibrate(sw.distance_m[past_peak], sw.reading[past_peak])
    assert np.isnan(found.peak_distance_m) or found.peak_distance_m < 0.11
    assert found.branch.near_m < 0.11 and abs(found.branch.far_m - 0.8) < 0.1
    rising = calibrate(sw.distance_m, 3.3 - sw.reading)  # an output that rises with distance
    assert rising.branch.rising and rising.sensor.rising
    assert abs(rising.branch.far_m - found.branch.far_m) < 0.05


def _reversals(distance):
    step = np.diff(distance)
    step = step[step != 0]  # the rig's stops
    return int(np.sum(np.diff(np.sign(step)) != 0))


def test_generator_passes_and_a_saturating_floor():
    one = sweep("GP2Y0A21YK", np.random.default_rng(21), passes=1)
    many = sweep("GP2Y0A21YK", np.random.default_rng(21), passes=8)
    assert _reversals(one.distance_m) == 0 and _reversals(many.distance_m) == 7
    floored = sweep("GP2Y0A21YK", np.random.default_rng(21), floor=0.45)
    finite = np.isfinite(floored.reading)
    assert floored.reading[finite].min() == pytest.approx(0.45, abs=ADC_STEP_V)
    at_floor = floored.reading[finite] <= 0.45 + 1e-9
    # Beyond the distance where the noise-free reading crosses the floor most readings sit on it.
    assert at_floor[floored.clean[finite] < 0.43].mean() > 0.7
    with pytest.raises(InputValueError, match="passes must be at least 1"):
        sweep("GP2Y0A21YK", np.random.default_rng(21), passes=0.5)


@pytest.mark.parametrize("kind, floor", [("GP2Y0A21YK", 0.45), ("GP2Y0A710K0F", 1.60)])
def test_defaults_handle_real_log_habits(kind, floor):
    # Several passes back and forth, a far end saturating at the converter's floor, rows
    # shuffled and a tenth of the readings missing: defaults still calibrate, and the
    # noise table is the noise's, not the censored readings' (each bin's std within 25 %
    # of the truth; a bin that kept the censored readings reads up to half the noise).
    rng = np.random.default_rng([22, len(kind)])
    passes = sweep(kind, rng, passes=8)
    found = calibrate(passes.distance_m, passes.reading)
    near, far = passes.model.branch_m
    assert abs(found.branch.near_m - near) <= 0.1 * (far - near)
    assert abs(found.branch.far_m - far) <= 0.1 * (far - near)
    sw = sweep(kind, rng, floor=floor)
    reading = sw.reading.copy()
    reading[rng.random(reading.size) < 0.1] = np.nan
    order = rng.permutation(reading.size)
    found = calibrate(sw.distance_m[order], reading[order])
    assert found.rails[0] == pytest.approx(floor, abs=ADC_STEP_V) and np.isnan(found.rails[1])
    assert found.samples_at_rail > 0.05 * reading.size
    d = np.linspace(near, far, 10_000)
    crossing = d[np.argmax(sw.model.clean(d) <= floor)]  # where the noise-free reading meets the floor
    assert near + 0.5 * (crossing - near) < found.branch.far_m < crossing
    truth = true_bin_std(sw, found.branch[:2], found.sensor, found.table)
    np.testing.assert_array_less(np.abs(np.log(found.table.std_v / truth)), np.log(1.25))
    assert found.to_json()["samples"]["at_rail"] == found.samples_at_rail


def test_a_ranger_that_reads_0_for_no_echo_beyond_its_range_is_cut_at_that_rail():
    """An HC-SR04-like ranger: 1 cm steps, 0 for a missed echo beyond 3 m. The 0 is a rail
    although the dead zone's minimum reading (0.13 m) is about as common: it lies apart."""
    sw = sweep("ultrasonic", np.random.default_rng(11))
    reading = sw.reading.copy()
    reading[sw.distance_m > 3.0] = 0.0
    reading = np.round(reading / 0.01) * 0.01
    found = calibrate(np.round(sw.distance_m, 4), reading)
    assert found.rails[0] == 0.0 and found.samples_at_rail == np.sum(reading == 0.0)
    near, far = sw.model.branch_m
    assert abs(found.branch.far_m - far) < 0.05 * (far - near) and abs(found.branch.near_m - near) < 0.05 * (far - near)


@pytest.mark.parametrize("kind", ["GP2Y0A02YK0F", "GP2Y0A41SK", "ultrasonic"])
def test_a_sweep_far_longer_than_the_range_finds_the_branch(kind):
    # The public course log drives every sensor over 0.1-3.3 m: 58 % (GP2Y0A02YK0F) to 92 %
    # (GP2Y0A41SK) of the samples lie on the flat stretch beyond the branch (the ranger reads
    # its maximum there); with defaults (the GP2Y0A41SK's 100-400 samples on its branch fill
    # fewer than 10 bins of 30: calibrate makes fewer).
    # A slow drift beyond the branch (0.5 noise stds per metre, as a real Sharp sensor's output
    # beyond its range) is no fall: it must not stretch the branch to the sweep's end.
    index = KINDS.index(kind)
    within = []
    for r in range(3):
        sw = sweep(kind, np.random.default_rng([33, index, r]), sweep_m=(0.1, 3.3))
        near, far = max(sw.model.branch_m[0], 0.1), sw.model.branch_m[1]
        reading = sw.reading
        if r == 2:
            drift = 0.5 * sw.model.noise[1] * np.clip(sw.distance_m - far, 0.0, None)
            reading = reading + (drift if sw.model.curve.rising else -drift)
        found = calibrate(sw.distance_m, reading)
        error = np.abs(np.array(found.branch[:2]) - [near, far]) / (far - near)
        assert error.max() <= 0.10, (found.branch, near, far)
        within.append(error.max() <= 0.05)
    assert np.mean(within) >= 2 / 3, within


def test_the_issues_long_sweep_of_a_short_range_sensor():
    # The reproduction in the issue: 90 % of the samples flat beyond a 0.1-0.35 m branch; a
    # one-sided test "does it still fall from here to the end" found no fall and the branch
    # ran to the sweep's end (3.3 m).
    sw = sweep("GP2Y0A41SK", np.random.default_rng([7, 2, 4]), 3000, sweep_m=(0.1, 3.3))
    found = calibrate(sw.distance_m, sw.reading)
    error = np.abs(np.array(found.branch[:2]) - [0.1, 0.35]) / 0.25
    assert error.max() <= 0.05, found.branch
