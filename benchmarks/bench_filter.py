"""Filter pass speed against filterpy, side by side in one run; Monte Carlo study time.

Run on demand:  python benchmarks/bench_filter.py [--samples N]
Prints the median time of several passes of ikf's filter over an N-sample log (default
1,000,000, per-step R switched as by voltage bin, 5 % missed readings), the same pass with
the innovation gate and its cost ratio, a fused pass over one and over six sensors (both
timed in this run, their ratio printed), the one-sensor pass with the update in volts
(the curve linearised at every prediction) against the distance form on the same simulated
readings, filterpy's KalmanFilter predict/update loop over the same data, their ratio, how
long calibration of the paper's 10 x 30,000 samples takes, and how long the default Monte Carlo study
(`ikf simulate`, 200 runs) takes.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def log_data(n: int, rng: np.random.Generator):
    truth = np.cumsum(rng.normal(0, 2e-4, n))
    r = rng.choice([3e-6, 6e-5, 9e-4, 2.4e-3], n)
    z = truth + rng.normal(0, np.sqrt(r))
    z[rng.random(n) < 0.05] = np.nan
    return z, r


def time_ikf(z, r, q, repeats=7, gate=0.0):
    from ikf.estimation.filtering import filter_pass

    filter_pass(z[:100], r[:100], q, 0.0, 1e-4, gate=gate)  # compile outside the timing
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = filter_pass(z, r, q, 0.0, 1e-4, gate=gate)
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def time_fused(z, r, q, sensors: int, repeats=5):
    """A fused pass over ``sensors`` sensors (each a shifted copy of the log's readings, R per step, gate 9)."""
    from ikf.estimation.filtering import Channel, fusion_pass

    channels = [Channel(np.roll(z, 7 * s), np.roll(r, 7 * s), gate=9.0) for s in range(sensors)]
    fusion_pass([Channel(c.z[:100], c.r[:100], gate=9.0) for c in channels], q, 0.0, 1e-4)  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fusion_pass(channels, q, 0.0, 1e-4)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def time_voltage(n: int, rng: np.random.Generator, repeats=5):
    """The one-sensor pass on the built-in sensor's readings: the distance form, then the update in volts."""
    from ikf.core.noise import BinnedR, observe, reading_rule
    from ikf.estimation.filtering import VoltageUpdate, filter_pass
    from ikf.models.defaults import default_noise_table, default_sensor

    sensor, table = default_sensor(), default_noise_table()
    x = 0.7 + 0.4 * np.sin(np.arange(n) * 2e-4)
    x_dr = x + np.cumsum(rng.normal(0, 2e-4, n))
    clean = sensor.voltage(x)
    voltage = clean + table.nearest_std(clean) * rng.standard_normal(n)
    obs = observe(voltage, sensor, table)
    model, rule = BinnedR.from_table(sensor, table), reading_rule(sensor, table)
    z, r = x_dr - obs.distance_m, model.r_sequence(obs)

    def options(form, k):  # the first k steps
        if form == "distance":
            return dict(r_by_prediction=(x_dr[:k], *model.prediction_rule))
        return dict(r_by_prediction=(x_dr[:k], rule.distance_edges_m, rule.var_by_bin),
                    voltage=VoltageUpdate(voltage[:k], sensor))

    times = {}
    for form in ("distance", "voltage"):
        filter_pass(z[:100], r[:100], 4e-8, 0.0, 1e-4, gate=9.0, **options(form, 100))  # compile
        runs = []
        for _ in range(repeats):
            start = time.perf_counter()
            filter_pass(z, r, 4e-8, 0.0, 1e-4, gate=9.0, **options(form, n))
            runs.append(time.perf_counter() - start)
        times[form] = statistics.median(runs)
    return times


def time_filterpy(z, r, q):
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=1, dim_z=1)
    kf.x = np.zeros((1, 1))
    kf.P = np.array([[1e-4]])
    kf.F = np.eye(1)
    kf.H = np.eye(1)
    kf.Q = np.array([[q]])
    err = np.empty(z.size)
    start = time.perf_counter()
    for k in range(z.size):
        if z[k] == z[k]:
            kf.update(z[k], R=r[k])
        err[k] = kf.x[0, 0]
        kf.predict()
    return time.perf_counter() - start, err


def time_study():
    from ikf.estimation.study import StudyConfig, run_study
    from ikf.models.defaults import default_noise_table, default_sensor
    from ikf.models.rig import RigParams

    config = StudyConfig(RigParams(default_sensor(), default_noise_table()), runs=200, seed=0)
    run_study(config._replace(runs=2))  # warm: compile the filter
    start = time.perf_counter()
    run_study(config)
    return time.perf_counter() - start


def time_calibration(per_bin: int = 30_000):
    """Calibration of the paper's 10 bins x 30,000 samples (plus fold-back targets)."""
    from ikf.models.calibration import calibrate
    from ikf.models.defaults import default_noise_table, default_sensor

    sensor, table = default_sensor(), default_noise_table()
    rng = np.random.default_rng(1)
    distance = np.concatenate([sensor.distance(rng.uniform(0.50, 2.50, 11 * per_bin)),
                               rng.uniform(0.03, 0.19, per_bin)])
    clean = sensor.voltage(distance)
    voltage = clean + table.nearest_std(clean) * rng.standard_normal(distance.size)
    start = time.perf_counter()
    found = calibrate(distance, voltage)
    return time.perf_counter() - start, distance.size, found.samples_used


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    args = parser.parse_args()
    z, r = log_data(args.samples, np.random.default_rng(0))
    q = 4e-8
    ikf_time, result = time_ikf(z, r, q)
    filterpy_time, filterpy_err = time_filterpy(z, r, q)
    agree = float(np.max(np.abs(result.err_post - filterpy_err)))
    print(f"log of {args.samples:,} samples")
    print(f"  ikf filter_pass (median of 7)   {ikf_time * 1e3:9.1f} ms   {ikf_time / args.samples * 1e9:7.1f} ns/step")
    print(f"  filterpy KalmanFilter loop      {filterpy_time * 1e3:9.1f} ms   {filterpy_time / args.samples * 1e9:7.1f} ns/step")
    print(f"  ratio filterpy / ikf            {filterpy_time / ikf_time:9.0f} x   (max |difference| {agree:.1e} m)")
    gated_time, gated = time_ikf(z, r, q, gate=9.0)
    print(f"  ikf filter_pass, gate 9         {gated_time * 1e3:9.1f} ms   {gated_time / args.samples * 1e9:7.1f} ns/step"
          f"   ({int((gated.status == 5).sum()):,} rejected)")
    print(f"  ratio gate / no gate            {gated_time / ikf_time:9.2f} x   (target < 2 x)")
    one, six = time_fused(z, r, q, 1), time_fused(z, r, q, 6)
    print(f"  fused pass, 1 sensor, gate 9    {one * 1e3:9.1f} ms")
    print(f"  fused pass, 6 sensors, gate 9   {six * 1e3:9.1f} ms   ratio 6/1 sensors {six / one:.2f} x   "
          f"(target < 250 ms)")
    forms = time_voltage(args.samples, np.random.default_rng(1))
    print(f"  built-in sensor, R by predicted bin, gate 9: distance form {forms['distance'] * 1e3:.1f} ms, "
          f"update in volts {forms['voltage'] * 1e3:.1f} ms   ratio {forms['voltage'] / forms['distance']:.2f} x")
    seconds, n, used = time_calibration()
    print(f"calibration of {n:,} samples ({used:,} on the fitted branch and span): {seconds:.2f} s")
    print(f"default Monte Carlo study (200 runs, 5 filters + best-constant search): {time_study():.2f} s")


if __name__ == "__main__":
    main()
