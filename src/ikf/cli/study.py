"""``ikf simulate``, ``ikf calibrate`` and ``ikf run``: the paper's study, calibration, replay."""

from __future__ import annotations

import argparse
import json
import math
import sys

from ikf.text import cm, table


def add_model_option(parser: argparse.ArgumentParser) -> None:
    """``--table``: a sensor model file from ``ikf calibrate`` (default: the built-in sensor)."""
    parser.add_argument("--table", metavar="TABLE.json",
                        help="sensor model (curve + noise table) from `ikf calibrate`; default: the "
                             "built-in SHARP GP2Y0A02YK0F with the assumed default noise table")


def load_model(path: str | None):
    """The sensor curve and noise table of ``--table``, or the built-in defaults."""
    if path is None:
        from ikf.models.defaults import default_noise_table, default_sensor

        return default_sensor(), default_noise_table()
    from ikf.io import read_model

    return read_model(path)


def _whole_number(minimum: int, what: str):
    """An argparse type for whole numbers >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what} >= {minimum}, got {value}")
        return value

    return parse


positive_int = _whole_number(1, "a whole number")
seed_int = _whole_number(0, "a seed, a whole number")


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="the paper's simulation as a Monte Carlo study (Table 1 analog)",
        description="Simulate the paper's scenario (60 cm towards the sensor, 35 cm back) for many "
                    "seeds and compare the conventional (constant R), proposed (R per voltage bin) "
                    "and oracle (true R) indirect Kalman filters, and the best constant R.")
    p.add_argument("--seeds", type=positive_int, default=200, metavar="N", help="Monte Carlo runs (default 200)")
    p.add_argument("--seed", type=seed_int, default=0, metavar="S", help="root seed (default 0)")
    add_model_option(p)
    p.add_argument("--q", type=positive_float, metavar="Q", help="process noise per step, m^2 (default: from the odometry model)")
    p.add_argument("--r", type=positive_float, metavar="R", help="conventional filter's constant R, m^2 (default: pooled variance)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.set_defaults(handler=simulate_command)

    p = subparsers.add_parser(
        "calibrate", help="calibration samples -> sensor curve + noise table (JSON)",
        description="Fit the sensor's reading-distance curve on its valid branch and the "
                    "per-bin noise table (the paper's section 2.2.1) from a CSV of reference "
                    "distances (m) and readings (V, or a linear ranger's own unit). Rows with an "
                    "empty or NaN cell are dropped; the rows may come in any order. The valid "
                    "branch is found at both ends (fold-back peak, far-end noise floor), the "
                    "curve form and the bins are chosen from the data.")
    p.add_argument("data", metavar="DATA.csv")
    p.add_argument("--distance", required=True, metavar="COL", help="column of reference distances, m")
    p.add_argument("--voltage", required=True, metavar="COL", help="column of sensor readings, V (or m for a ranger)")
    p.add_argument("--curve", choices=("auto", "sharp", "spline", "linear"), default="auto",
                   help="curve form: sharp V = a/(L+b)+c (IR), monotone spline, linear (ultrasonic); "
                        "default auto: the simplest whose cross-validated residual is within 1 %% of the best")
    p.add_argument("--bins", type=positive_int, default=10, metavar="N", help="number of bins (default 10)")
    p.add_argument("--bins-by", choices=("auto", "width", "count"), default="auto",
                   help="equal-width bins (the paper's), equal sample counts, or auto (default): "
                        "equal width if every bin gets --min-count samples, else equal count")
    p.add_argument("--vmin", type=float, metavar="V", help="lowest bin edge (default: the valid branch's lowest reading)")
    p.add_argument("--vmax", type=float, metavar="V", help="highest bin edge (default: the valid branch's highest reading)")
    p.add_argument("--min-distance", type=positive_float, metavar="M", help="use samples from this distance on, m")
    p.add_argument("--max-distance", type=positive_float, metavar="M", help="use samples up to this distance, m")
    p.add_argument("--min-count", type=positive_int, default=30, metavar="N",
                   help="fewest samples a bin may have (default 30)")
    p.add_argument("--plot", metavar="CAL.png", help="draw the calibration (samples, curve, branch, bins, noise) "
                                                     "to this .png or .pdf")
    p.add_argument("-o", "--output", default="sensor-model.json", metavar="TABLE.json",
                   help="where to write the sensor model (default sensor-model.json)")
    p.set_defaults(handler=calibrate_command)

    p = subparsers.add_parser(
        "run", help="replay a recorded log through both filters",
        description="Replay a recorded experiment (time, odometry velocity, IR voltage and "
                    "optionally the reference position) through the conventional and proposed "
                    "filters. Distances in metres, voltages in volts; an empty or NaN voltage is a "
                    "dropped sample (a missed observation).")
    p.add_argument("log", metavar="LOG.csv")
    p.add_argument("--time", required=True, metavar="COL", help="column of sample times, s")
    p.add_argument("--velocity", required=True, metavar="COL",
                   help="column of odometry velocity, m/s (positive when moving away from the sensor)")
    p.add_argument("--voltage", required=True, metavar="COL", help="column of IR voltage, V")
    p.add_argument("--truth", metavar="COL", help="column of reference position, m (enables metrics)")
    add_model_option(p)
    p.add_argument("--q", type=positive_float, metavar="Q", help="process noise per step, m^2")
    p.add_argument("--r", type=positive_float, metavar="R", help="conventional filter's constant R, m^2")
    p.add_argument("--x0", type=positive_float, metavar="M",
                   help="start position, m (default: the first usable IR reading)")
    p.add_argument("--p0", type=positive_float, metavar="P0",
                   help="prior variance of the start position, m^2 (default: the first usable reading's R)")
    p.add_argument("-o", "--output", metavar="OUT.csv", help="write the estimates to this CSV")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.set_defaults(handler=run_command)


def simulate_command(args) -> int:
    from ikf.estimation.study import PAPER_TABLE1_CM, StudyConfig, run_study
    from ikf.models.rig import RigParams
    from ikf.reports import tables

    sensor, noise = load_model(args.table)
    result = run_study(StudyConfig(RigParams(sensor, noise), runs=args.seeds, seed=args.seed,
                                   q_m2=args.q, r_conventional_m2=args.r))
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
        return 0
    sc = result.config.scenario
    start, turn, end = sc.waypoints_m
    print(f"The paper's scenario: {start:.2f} m -> {turn:.2f} m -> {end:.2f} m from the sensor, "
          f"{1 / sc.dt_s:.0f} Hz, {result.log.n_steps} steps; {args.seeds} Monte Carlo runs, seed {args.seed}")
    print(f"sensor:        {sensor.name}")
    print(f"noise table:   {noise.n_bins} bins over {noise.edges_v[0]:.2f}-{noise.edges_v[-1]:.2f} V; {noise.source}")
    print(f"Q              {result.q_m2:.3e} m^2 per step ({result.q_source})")
    print(f"conventional R {result.r_conventional_m2:.3e} m^2 ({result.r_source})")
    print(f"best constant  {result.best_constant.r_m2:.3e} m^2 (lowest RMSE found by a search on these runs)")
    print()
    print("Table 1 analog: error = estimate - reference, cm; mean over runs [95 % confidence interval]")
    print(table(*tables.error_rows(tables.study_summaries(result), PAPER_TABLE1_CM)))
    print("(paper: the mean error of its own MATLAB simulation, whose rig parameters it does not give)")
    print()
    print("Paired over the same runs, cm")
    print(table(*tables.paired_rows(result)))
    print()
    print("RMSE per voltage bin of the reading, cm (bins the path visits)")
    print(table(*tables.per_bin_rmse_rows(result, sensor, noise)))
    return 0


def calibrate_command(args) -> int:
    import shlex

    from ikf.core.errors import InputValueError
    from ikf.core.noise import bin_r, pooled_r
    from ikf.io import atomic_write_text, model_to_json, read_columns
    from ikf.models.calibration import calibrate

    if args.plot is not None and not args.plot.lower().endswith((".png", ".pdf")):
        raise InputValueError(f"--plot {args.plot}: the figure is written as .png or .pdf; name the file so")
    data = read_columns(args.data, {"distance": args.distance, "voltage": args.voltage},
                        optional=frozenset({"distance", "voltage"})).values
    found = calibrate(data["distance"], data["voltage"], curve=args.curve, bins=args.bins, bins_by=args.bins_by,
                      vmin=args.vmin, vmax=args.vmax, min_distance=args.min_distance,
                      max_distance=args.max_distance, min_count=args.min_count,
                      name=f"calibrated from {args.data}", source=f"calibration of {args.data}")
    sensor, noise = found.sensor, found.table
    r_bins = bin_r(sensor, noise)
    command = ["ikf", "calibrate", args.data, "--distance", args.distance, "--voltage", args.voltage,
               "--curve", args.curve, "--bins", str(args.bins), "--bins-by", args.bins_by,
               "--min-count", str(args.min_count)]
    for option, value in (("--vmin", args.vmin), ("--vmax", args.vmax), ("--min-distance", args.min_distance),
                          ("--max-distance", args.max_distance), ("--plot", args.plot)):
        if value is not None:
            command += [option, str(value)]
    extra = {"calibration": found.to_json() | {"pooled_r_m2": pooled_r(sensor, noise), "r_bins_m2": r_bins.tolist(),
                                              "command": shlex.join(command + ["-o", args.output])}}
    if args.plot is not None:
        from ikf.reports.calibration_plot import save_calibration_plot

        save_calibration_plot(found, args.plot)
    atomic_write_text(args.output, model_to_json(sensor, noise, extra))
    b = found.branch
    unit = sensor.unit
    print(f"{args.data}: {found.samples_total} rows, {found.samples_not_finite} dropped (empty, NaN or distance <= 0); "
          f"{found.samples_used} samples used, {found.outliers_rejected} rejected as spikes, "
          f"{found.samples_off_branch} off the branch or span")
    peak = "none in the samples" if math.isnan(b.peak_m) else f"{b.peak_m:.3f} m"
    print(f"valid branch {b.near_m:.3f}-{b.far_m:.3f} m ({sensor.voltage_span_v[0]:.3f}-{sensor.voltage_span_v[1]:.3f} "
          f"{unit}), found in the data: near end {b.dropped_near} samples dropped (fold-back peak: {peak}), "
          f"far end {b.dropped_far} dropped (no significant {'rise' if b.rising else 'fall'} beyond)")
    print(f"curve: {found.curve.form} ({found.curve.reason})")
    print(f"bins: {noise.n_bins}, {found.bins_by}")
    rows = []
    for k in range(noise.n_bins):
        low, high = noise.std_ci_v[k]
        rows.append([str(k), f"{noise.edges_v[k]:.3f}-{noise.edges_v[k + 1]:.3f}", f"{noise.mean_v[k]:.4f}",
                     f"{1000 * noise.std_v[k]:.2f} [{1000 * low:.2f}, {1000 * high:.2f}]",
                     f"{noise.variance_v2[k]:.3e}", str(noise.count[k]), f"{100 * found.spike_fraction[k]:.1f}",
                     cm(r_bins[k] ** 0.5)])
    print(table(["bin", unit, f"mean {unit}", f"std m{unit} [95 % CI]", f"variance {unit}^2", "count", "spikes %",
                 "sigma_L cm"], rows))
    print(f"pooled R (conventional filter's default) {pooled_r(sensor, noise):.3e} m^2")
    if args.plot is not None:
        print(f"drew {args.plot}")
    print(f"wrote {args.output}")
    return 0


def run_command(args) -> int:
    from ikf.estimation.study import PAPER_TABLE2_CM, replay
    from ikf.io import read_log, write_columns
    from ikf.reports import tables

    sensor, noise = load_model(args.table)
    log = read_log(args.log, time=args.time, velocity=args.velocity, voltage=args.voltage, truth=args.truth)
    result = replay(log, sensor, noise, q_m2=args.q, r_conventional_m2=args.r, x0_m=args.x0, p0_m2=args.p0)
    if args.output:
        conv, prop = result.estimates["conventional"], result.estimates["proposed"]
        columns = {"time_s": log.time_s, "voltage_v": log.voltage_v, "ir_distance_m": prop.observations.distance_m,
                   "bin": prop.observations.bin, "observed": prop.result.observed, "x_dr_m": prop.x_dr_m,
                   "x_hat_conventional_m": conv.x_hat_m, "sigma_conventional_m": conv.sigma_m,
                   "x_hat_proposed_m": prop.x_hat_m, "sigma_proposed_m": prop.sigma_m,
                   "gain_conventional": conv.result.gain, "gain_proposed": prop.result.gain}
        if log.x_ref_m is not None:
            columns["truth_m"] = log.x_ref_m
        write_columns(args.output, columns)
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
        return 0
    missed = result.estimates["proposed"].observations.missed_counts()
    print(f"{args.log}: {log.n_steps} samples over {log.time_s[-1] - log.time_s[0]:.2f} s; "
          f"missed readings: {', '.join(f'{k} {v}' for k, v in missed.items()) or 'none'}")
    print(f"Q              {result.q_m2:.3e} m^2 per step ({result.q_source})")
    print(f"conventional R {result.r_conventional_m2:.3e} m^2 ({result.r_source})")
    if result.filters is None:
        print("no --truth column: estimates only" + ("" if args.output else " (use -o OUT.csv to write them)"))
    else:
        print()
        print("Table 2 analog: error = estimate - truth, cm")
        print(table(*tables.error_rows(result.filters, PAPER_TABLE2_CM)))
    if args.output:
        print(f"wrote {args.output}", file=sys.stderr if args.json else sys.stdout)
    return 0
