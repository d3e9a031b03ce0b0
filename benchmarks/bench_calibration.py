"""Calibration with defaults over repeated realistic sweeps: branch, curve, noise coverage.

Run on demand:  python benchmarks/bench_calibration.py [--sweeps N] [--samples N]
For each sensor kind of :mod:`ikf.models.sweeps` (default 40 sweeps of 3,000 samples,
seeds ``[2026, kind, sweep]``) prints: failures; the detected branch ends against the
true ones in % of the true branch length (mean, worst, fraction within 5 %); the curve
error against the true curve in noise stds (median RMS, worst max); the fraction of
sweeps in which each bin's 95 % CI covers the truth (worst bin, mean over bins, all bins
at once; beside it, what an exact 95 % interval's worst bin would read in as many sweeps);
the curve forms ``auto`` chose; and the median time per calibration. ``--robustness``
repeats the branch and coverage figures under generator settings beyond the defaults,
among them 8 passes of the rig and a converter floor the far end saturates at.
``--oracle`` adds the far end the same knee fit places when told the true curve's shape
(:func:`oracle_far_m`): how far the samples themselves let the far end be placed.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from ikf.core.errors import CalibrationError
from ikf.models.calibration import _kink, calibrate, local_noise
from ikf.models.sweeps import SHARP_UPDATE_S, sweep, sweep_models, true_bin_std


#: Generator settings beyond each kind's defaults (``--robustness``): noise 20-150 mV (in
#: the ranger's unit: 2-15 mm), 1 and 3 % spikes, one- and two-sided, 2,000 and 6,000 samples.
VARIANTS = {
    "noise 20 mV": {"noise": (0.020, 0.020)},
    "noise 150 mV": {"noise": (0.150, 0.150)},
    "spikes 1 %, two-sided": {"spike_fraction": 0.01, "two_sided": True},
    "spikes 3 %, one-sided": {"spike_fraction": 0.03, "two_sided": False},
    "2,000 samples": {"samples": 2000},
    "6,000 samples": {"samples": 6000},
    "8 passes": {"passes": 8},
    "floor (ADC saturates)": {"floor": None},
    # The public log the issue is built on drives every sensor over 0.1-3.3 m: up to 90 % of
    # the samples lie on the flat stretch beyond a short branch (the GP2Y0A41SK's 100-400
    # samples on its branch fill fewer than 10 bins of 30: calibrate makes fewer).
    "course log 0.1-3.3 m": {"sweep_m": (0.1, 3.3)},
    # Real rigs' habits: a 100 Hz logger on a sensor that updates every 38.3 +- 9.6 ms (one
    # noise sample on about 4 rows), a laser reference with 3 mm of its own noise, and a
    # reading 60 ms (1 row) behind the reference.
    "100 Hz logger, sensor held 38 ms": {"samples": 17_647, "rate_hz": 100.0, "update_s": SHARP_UPDATE_S},
    "laser reference noise 3 mm": {"reference_noise_m": 0.003},
    "reading 60 ms behind the reference": {"lag_s": 0.06},
}
#: The ``floor`` variant: the converter's lowest reading, above each kind's far-end reading
#: (the ranger, reporting metres, has none).
FLOORS = {"GP2Y0A02YK0F": 0.50, "GP2Y0A21YK": 0.45, "GP2Y0A41SK": 0.40, "GP2Y0A710K0F": 1.60}


def oracle_far_m(sw, found) -> float:
    """The far end the branch's knee fit places when told the true curve's shape: the
    noise-free reading (not flattened beyond the floor) as its coordinate, its offset and
    scale fitted, the knee free beyond the middle of the detected branch, on the same
    samples, noise weights and spike rejection. Not an estimator (real data come without
    their curve): the spread the samples leave the far end even with the shape known."""
    d, v = found.samples.distance_m, found.samples.reading
    y = -v if found.branch.rising else v
    start = int(np.searchsorted(d, found.branch.near_m))
    middle = 0.5 * (found.branch.near_m + found.branch.far_m)
    shape = (lambda L: -sw.model.curve.voltage(L)) if found.branch.rising else sw.model.curve.voltage
    index = _kink(d, y, local_noise(y, d), (start, d.size), (middle, d[-1]), False, shape, 1)[0]
    return float(d[index])


def measure(kind: str, index: int, sweeps: int, samples: int, oracle: bool = False, **changes) -> dict:
    ends, rms, worst, covered, forms, seconds, failures, best = [], [], [], [], {}, [], [], []
    if kind == "ultrasonic" and "noise" in changes:  # the ranger's unit is m: 2-15 mm
        changes["noise"] = tuple(0.1 * x for x in changes["noise"])
    if "floor" in changes:
        changes["floor"] = FLOORS.get(kind, 0.0)
    options = {key: changes.pop(key) for key in ("bins", "min_count") if key in changes}  # calibrate()'s
    for r in range(sweeps):
        sw = sweep(kind, np.random.default_rng([2026, index, r]), samples, **changes)
        start = time.perf_counter()
        try:
            found = calibrate(sw.distance_m, sw.reading, **options)
        except CalibrationError as exc:
            failures.append(str(exc))
            continue
        seconds.append(time.perf_counter() - start)
        near, far = sw.model.branch_m
        near = max(near, sw.model.sweep_m[0])  # a sweep that starts on the branch: its first distance
        if sw.model.floor > 0:  # the far end is then where the noise-free reading meets the floor
            d = np.linspace(near, far, 10_000)
            far = float(d[np.argmax(sw.model.clean(d) <= sw.model.floor)]) if sw.model.clean(far) <= sw.model.floor else far
        length = far - near
        ends.append([(found.branch.near_m - near) / length, (found.branch.far_m - far) / length])
        if oracle:
            best.append((oracle_far_m(sw, found) - far) / length)
        d = np.linspace(max(near, found.branch.near_m), min(far, found.branch.far_m), 500)
        truth = sw.model.clean(d)
        ratio = np.abs(found.sensor.voltage(d) - truth) / sw.model.noise_std(truth)
        rms.append(float(np.sqrt(np.mean(ratio ** 2))))
        worst.append(float(ratio.max()))
        std = true_bin_std(sw, found.branch[:2], found.sensor, found.table)
        low, high = found.table.std_ci_v.T
        covered.append((low <= std) & (std <= high))
        forms[found.curve.form] = forms.get(found.curve.form, 0) + 1
    # Sweeps with fewer bins (a short branch: calibrate makes as many as its samples fill) are
    # padded with NaN: per-bin figures then count the sweeps that had the bin.
    width = max((c.size for c in covered), default=0)
    covered = np.array([np.r_[c.astype(float), np.full(width - c.size, np.nan)] for c in covered])
    ends = 100 * np.array(ends)
    return {"failures": failures, "ends": ends, "rms": rms, "worst": worst, "covered": covered,
            "forms": forms, "seconds": seconds, "oracle": 100 * np.array(best)}


def misses(ends: np.ndarray) -> str:
    """Which end missed the true one by more than 5 % of its length, and in which direction
    (``ends`` in %, shape (sweeps, 2): near, far; positive = beyond the true end's distance)."""
    near, far = ends[:, 0], ends[:, 1]
    return (f"near end late {int(np.sum(near > 5))}, early {int(np.sum(near < -5))}; "
            f"far end early {int(np.sum(far < -5))}, late {int(np.sum(far > 5))}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweeps", type=int, default=40)
    parser.add_argument("--samples", type=int, default=3000)
    parser.add_argument("--kinds", default=",".join(sweep_models()), help="comma-separated sensor kinds")
    parser.add_argument("--oracle", action="store_true",
                        help="also the far end placed knowing the true curve's shape (what the samples allow)")
    parser.add_argument("--robustness", action="store_true",
                        help="instead: branch and coverage under each of VARIANTS, one line each")
    args = parser.parse_args()
    if args.robustness:
        robustness(args)
        return
    print(f"{args.sweeps} sweeps of {args.samples:,} samples per kind, calibrate() with defaults")
    for index, kind in enumerate(sweep_models()):
        if kind not in args.kinds.split(","):
            continue
        m = measure(kind, index, args.sweeps, args.samples, oracle=args.oracle)
        e, c = m["ends"], m["covered"]
        within = np.mean(np.max(np.abs(e), axis=1) <= 5.0)
        print(f"{kind}: {len(m['failures'])} failed; forms {m['forms']}; "
              f"{statistics.median(m['seconds']):.2f} s per calibration (median)")
        print(f"  branch near end {e[:, 0].mean():+.1f} % (worst {np.abs(e[:, 0]).max():.1f}), far end "
              f"{e[:, 1].mean():+.1f} % (worst {np.abs(e[:, 1]).max():.1f}); both within 5 %: {100 * within:.0f} % "
              "of sweeps")
        print(f"  ends beyond 5 %: {misses(e)}; sd of the ends {e[:, 0].std():.1f} %, {e[:, 1].std():.1f} %")
        if args.oracle:
            o = m["oracle"]
            print(f"  far end with the true curve's shape (oracle): {o.mean():+.1f} % (sd {o.std():.1f}, worst "
                  f"{np.abs(o).max():.1f}); within 5 %: {100 * np.mean(np.abs(o) <= 5.0):.0f} % of sweeps (detected: "
                  f"{100 * np.mean(np.abs(e[:, 1]) <= 5.0):.0f} %)")
        print(f"  curve error / noise std: RMS median {statistics.median(m['rms']):.2f}, max worst "
              f"{max(m['worst']):.2f}")
        per_bin = np.nanmean(c, axis=0)
        # A bin whose true coverage is 95 % falls below this in a run this long 1 time in 40.
        low = 0.95 - 1.96 * np.sqrt(0.95 * 0.05 / c.shape[0])
        # What an exact 95 % interval would show as its worst of these bins (median over
        # 2,000 simulated runs of as many sweeps): the measured worst is to be judged against it.
        exact = np.random.default_rng(0).binomial(c.shape[0], 0.95, (2000, c.shape[1])).min(axis=1)
        print(f"  an exact 95 % interval's worst bin over {c.shape[0]} sweeps: median "
              f"{np.median(exact) / c.shape[0]:.3f}, 5th percentile {np.quantile(exact, 0.05) / c.shape[0]:.3f}")
        print(f"  95 % CI covers the true bin std: per bin {np.array2string(per_bin, precision=2)}; worst bin "
              f"{per_bin.min():.3f}, mean {np.nanmean(c):.3f}, all bins at once {np.all(c != 0, axis=1).mean():.2f}; bins below "
              f"{low:.3f} (95 % binomial bound at {c.shape[0]} sweeps): {int(np.sum(per_bin < low))}")
        for message in m["failures"][:3]:
            print(f"  failure: {message}")


def robustness(args):
    print(f"{args.sweeps} sweeps per kind and variant, calibrate() with defaults")
    for index, kind in enumerate(sweep_models()):
        if kind not in args.kinds.split(","):
            continue
        for label, changes in VARIANTS.items():
            changes = dict(changes)
            m = measure(kind, index, args.sweeps, changes.pop("samples", args.samples), **changes)
            e, c = m["ends"], m["covered"]
            within = np.mean(np.max(np.abs(e), axis=1) <= 5.0) if len(e) else float("nan")
            coverage = f"{np.nanmean(c):.3f}" if c.size else "-"
            print(f"{kind:13s} {label:22s} failed {len(m['failures']):2d}; both ends within 5 %: "
                  f"{100 * within:3.0f} %; worst near {np.abs(e[:, 0]).max():4.1f} %, far {np.abs(e[:, 1]).max():4.1f} %; "
                  f"CI coverage {coverage}; {misses(e)}", flush=True)
            for message in m["failures"][:2]:
                print(f"    failure: {message}")


if __name__ == "__main__":
    main()
