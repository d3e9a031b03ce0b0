"""``ikf simulate``, ``ikf calibrate`` and ``ikf run``: the paper's study, calibration, replay."""

from __future__ import annotations

import argparse
import json
import math
import sys

from ikf.core.errors import InputValueError
from ikf.text import cm, table, with_interval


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


def gate_value(text: str) -> float:
    """``--gate``: a chi-square threshold > 0 on the normalised innovation squared, or ``off``."""
    if text.strip().lower() == "off":
        return 0.0
    return positive_float(text)


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value == 0:
        raise argparse.ArgumentTypeError(f"expected a finite non-zero number, got {text}")
    return value


def add_gate_option(parser: argparse.ArgumentParser) -> None:
    from ikf.core.kalman import DEFAULT_GATE

    parser.add_argument("--gate", type=gate_value, default=DEFAULT_GATE, metavar="G",
                        help=f"innovation gate: reject a reading whose normalised innovation squared exceeds G "
                             f"(chi-square, default {DEFAULT_GATE:g}); 'off' turns it off")


def add_log_options(p: argparse.ArgumentParser) -> None:
    """The columns of a recorded log, the sensor model, the start, the gate, the velocity scale."""
    p.add_argument("log", metavar="LOG.csv")
    p.add_argument("--time", required=True, metavar="COL", help="column of sample times, s")
    p.add_argument("--velocity", required=True, metavar="COL",
                   help="column of odometry velocity, m/s (positive when moving away from the sensor)")
    p.add_argument("--voltage", required=True, metavar="COL", help="column of IR voltage, V")
    p.add_argument("--truth", metavar="COL", help="column of reference position, m (enables metrics)")
    add_model_option(p)
    p.add_argument("--x0", type=positive_float, metavar="M",
                   help="start position, m (default: the robust median of the first readings that agree)")
    add_gate_option(p)
    p.add_argument("--velocity-scale", type=finite_float, default=1.0, metavar="S",
                   help="multiply the velocity column by S (e.g. -1 for the other direction, 0.01 for cm/s)")


def read_run_log(args):
    """The log of :func:`add_log_options`, its velocity scaled by ``--velocity-scale``."""
    from ikf.io import read_log
    from ikf.models.log import Log

    log = read_log(args.log, time=args.time, velocity=args.velocity, voltage=args.voltage, truth=args.truth)
    if args.velocity_scale != 1.0:
        log = Log(log.time_s, args.velocity_scale * log.v_odo_mps, log.voltage_v, log.x_ref_m, log.r_true_m2)
    return log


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
    p.add_argument("--scenario", choices=("paper", "robot"), default="paper",
                   help="paper: the paper's rail (default); robot: a robot driven by a commanded velocity "
                        "(0.8-0.9 scale error, lag), visiting the fold-back region, with spikes, dropouts and "
                        "ADC quantisation")
    p.add_argument("--noise-scale", type=positive_float, default=1.0, metavar="K",
                   help="multiply the noise table's std by K (the simulated sensor's and the filters' alike)")
    add_gate_option(p)
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.set_defaults(handler=simulate_command)

    p = subparsers.add_parser(
        "calibrate", help="calibration samples -> sensor curve + noise table (JSON)",
        description="Fit the sensor's voltage-distance curve on its valid far branch and the "
                    "per-voltage-bin noise table (the paper's section 2.2.1) from a CSV of "
                    "reference distances (m) and voltages (V).")
    p.add_argument("data", metavar="DATA.csv")
    p.add_argument("--distance", required=True, metavar="COL", help="column of reference distances, m")
    p.add_argument("--voltage", required=True, metavar="COL", help="column of sensor voltages, V")
    p.add_argument("--bins", type=positive_int, default=10, metavar="N", help="number of voltage bins (default 10)")
    p.add_argument("--vmin", type=float, default=0.56, metavar="V", help="lowest bin edge, V (default 0.56)")
    p.add_argument("--vmax", type=float, default=2.44, metavar="V", help="highest bin edge, V (default 2.44)")
    p.add_argument("--min-distance", type=positive_float, metavar="M", help="use samples from this distance on, m")
    p.add_argument("--max-distance", type=positive_float, metavar="M", help="use samples up to this distance, m")
    p.add_argument("--min-count", type=positive_int, default=30, metavar="N",
                   help="fewest samples a bin may have (default 30)")
    p.add_argument("-o", "--output", default="sensor-model.json", metavar="TABLE.json",
                   help="where to write the sensor model (default sensor-model.json)")
    p.set_defaults(handler=calibrate_command)

    p = subparsers.add_parser(
        "run", help="replay a recorded log through both filters",
        description="Replay a recorded experiment (time, odometry velocity, IR voltage and "
                    "optionally the reference position) through the conventional and proposed "
                    "filters. Distances in metres, voltages in volts; an empty or NaN voltage is a "
                    "dropped sample (a missed observation).")
    add_log_options(p)
    p.add_argument("--q", type=positive_float, metavar="Q", help="process noise per step, m^2")
    p.add_argument("--r", type=positive_float, metavar="R", help="conventional filter's constant R, m^2")
    p.add_argument("--q1", type=float, default=None, metavar="Q1",
                   help="speed term of the process noise q0 + q1 (v dt)^2 (default 3)")
    p.add_argument("--tuned", metavar="T.json", help="q0, q1 and the R scale fitted by `ikf tune`")
    p.add_argument("--p0", type=positive_float, metavar="P0",
                   help="prior variance of the start position, m^2 (default: the first usable reading's R)")
    p.add_argument("-o", "--output", metavar="OUT.csv", help="write the estimates to this CSV")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.set_defaults(handler=run_command)


def simulate_command(args) -> int:
    from ikf.estimation.study import PAPER_TABLE1_CM, StudyConfig, run_study
    from ikf.models.rig import RigParams
    from ikf.reports import tables

    from ikf.core.scenarios import PaperScenario, RobotScenario
    from ikf.estimation.tuning import scaled_table

    sensor, noise = load_model(args.table)
    noise = scaled_table(noise, args.noise_scale ** 2)
    scenario = RobotScenario() if args.scenario == "robot" else PaperScenario()
    result = run_study(StudyConfig(RigParams(sensor, noise), scenario=scenario, runs=args.seeds, seed=args.seed,
                                   q_m2=args.q, r_conventional_m2=args.r, gate=args.gate))
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
        return 0
    sc = result.config.scenario
    if args.scenario == "robot":
        print(f"The robot scenario: {' -> '.join(f'{w:.2f}' for w in sc.waypoints_m)} m from the sensor, "
              f"{1 / sc.dt_s:.0f} Hz, {result.log.n_steps} steps; {args.seeds} Monte Carlo runs, seed {args.seed}")
    else:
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
    print(f"RMSE, cm; gate {args.gate:g} (chi-square on the NIS; 0 = off); mean [95 % CI], paired difference to dead reckoning")
    print(table(*rmse_rows(result)))
    print()
    print("RMSE per voltage bin of the reading, cm (bins the path visits)")
    print(table(*tables.per_bin_rmse_rows(result, sensor, noise)))
    return 0


def count_rows(estimates) -> tuple[list[str], list[list[str]]]:
    """Per filter: readings used, rejected by the gate, not observable by prediction, fold-back, NIS."""
    rows = []
    for name, est in estimates.items():
        c = est.counts()
        rows.append([name, str(c["readings_used"]), str(c["rejected_by_gate"]), str(c["not_observable_by_prediction"]),
                     str(c["foldback_resolved"]), str(c["off_branch_outliers"]),
                     "-" if c["mean_nis"] is None else f"{c['mean_nis']:.2f}"])
    return ["filter", "used", "gated", "not observable", "fold-back", "off branch", "mean NIS"], rows


def rmse_rows(result) -> tuple[list[str], list[list[str]]]:
    """RMSE of every filter of a study with its CI and the paired difference to dead reckoning."""
    rows = []
    for name in [*result.filters, "best_constant"]:
        summary = result.best_constant if name == "best_constant" else result.filters[name]
        d = result.paired_difference("rmse_m", name, "dead_reckoning")
        rows.append([name, with_interval(summary.interval("rmse_m"), 2),
                     "-" if name == "dead_reckoning" else with_interval(d, 2, sign=True)])
    return ["filter", "RMSE", "minus dead reckoning"], rows


def calibrate_command(args) -> int:
    from ikf.io import atomic_write_text, model_to_json, read_columns
    from ikf.core.noise import bin_r, pooled_r
    from ikf.models.calibration import calibrate

    data = read_columns(args.data, {"distance": args.distance, "voltage": args.voltage}).values
    found = calibrate(data["distance"], data["voltage"], bins=args.bins, vmin=args.vmin, vmax=args.vmax,
                      min_distance=args.min_distance, max_distance=args.max_distance,
                      min_count=args.min_count, name=f"calibrated from {args.data}",
                      source=f"calibration of {args.data}")
    sensor, noise = found.sensor, found.table
    r_bins = bin_r(sensor, noise)
    peak_m = None if math.isnan(found.peak_distance_m) else found.peak_distance_m
    extra = {"calibration": {"samples_used": found.samples_used, "outliers_rejected": found.outliers_rejected,
                             "samples_off_branch": found.samples_off_branch, "peak_distance_m": peak_m,
                             "pooled_r_m2": pooled_r(sensor, noise), "r_bins_m2": r_bins.tolist()}}
    atomic_write_text(args.output, model_to_json(sensor, noise, extra))
    d_lo, d_hi = sensor.distance_span_m
    peak = "none in the samples" if peak_m is None else f"{peak_m:.3f} m"
    print(f"{args.data}: {found.samples_used} samples used, {found.outliers_rejected} rejected as spikes, "
          f"{found.samples_off_branch} off the branch or span")
    print(f"valid branch {d_lo:.3f}-{d_hi:.3f} m ({sensor.voltage_span_v[0]:.3f}-{sensor.voltage_span_v[1]:.3f} V); "
          f"fold-back peak: {peak}")
    rows = []
    for b in range(noise.n_bins):
        low, high = noise.std_ci_v[b]
        rows.append([str(b), f"{noise.edges_v[b]:.3f}-{noise.edges_v[b + 1]:.3f}", f"{noise.mean_v[b]:.4f}",
                     f"{1000 * noise.std_v[b]:.2f} [{1000 * low:.2f}, {1000 * high:.2f}]",
                     f"{noise.variance_v2[b]:.3e}", str(noise.count[b]), cm(r_bins[b] ** 0.5)])
    print(table(["bin", "volts", "mean V", "std mV [95 % CI]", "variance V^2", "count", "sigma_L cm"], rows))
    print(f"pooled R (conventional filter's default) {pooled_r(sensor, noise):.3e} m^2")
    print(f"wrote {args.output}")
    return 0


def run_command(args) -> int:
    from ikf.estimation.study import PAPER_TABLE2_CM, replay
    from ikf.estimation.study import DEFAULT_Q1
    from ikf.estimation.tuning import read_tuned, scaled_table
    from ikf.io import write_columns
    from ikf.reports import tables

    sensor, noise = load_model(args.table)
    log = read_run_log(args)
    if args.q1 is not None and not (math.isfinite(args.q1) and args.q1 >= 0):
        raise InputValueError(f"--q1 must be a finite number >= 0, got {args.q1}")
    options = dict(q_m2=args.q, r_conventional_m2=args.r, x0_m=args.x0, p0_m2=args.p0, gate=args.gate)
    default_options = dict(options, q1=DEFAULT_Q1 if args.q1 is None else args.q1)
    if args.tuned:
        tuned = read_tuned(args.tuned)
        result = replay(log, sensor, scaled_table(noise, tuned.r_scale),
                        **dict(options, q0_m2=tuned.q0_m2, q1=tuned.q1))
    else:
        result = replay(log, sensor, noise, **default_options)
    for warning in result.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if args.output:
        conv, prop = result.estimates["conventional"], result.estimates["proposed"]
        columns = {"time_s": log.time_s, "voltage_v": log.voltage_v, "ir_distance_m": prop.observations.distance_m,
                   "bin": prop.observations.bin, "observed": prop.result.observed, "x_dr_m": prop.x_dr_m,
                   "x_hat_conventional_m": conv.x_hat_m, "sigma_conventional_m": conv.sigma_m,
                   "x_hat_proposed_m": prop.x_hat_m, "sigma_proposed_m": prop.sigma_m,
                   "gain_conventional": conv.result.gain, "gain_proposed": prop.result.gain}
        for name, est in (("conventional", conv), ("proposed", prop)):
            if est.result.status is not None:  # 0 used, 1 missed, 2 not observable, 3 off branch, 4 fold-back, 5 gated
                columns[f"status_{name}"] = est.result.status
        if log.x_ref_m is not None:
            columns["truth_m"] = log.x_ref_m
        write_columns(args.output, columns)
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
        return 0
    print(table(*count_rows(result.estimates)))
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
        if args.tuned:
            default = replay(log, sensor, noise, **default_options)
            print()
            print(f"tuned ({args.tuned}) against the default Q and R, RMSE cm")
            print(table(["filter", "tuned", "default"],
                        [[name, cm(result.filters[name].interval("rmse_m").mean),
                          cm(default.filters[name].interval("rmse_m").mean)] for name in ("conventional", "proposed")]))
    if args.output:
        print(f"wrote {args.output}", file=sys.stderr if args.json else sys.stdout)
    return 0
