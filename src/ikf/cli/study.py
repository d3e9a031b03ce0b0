"""``ikf simulate``, ``ikf calibrate`` and ``ikf run``: the paper's study, calibration, replay."""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from ikf.core.errors import InputValueError
from ikf.text import cm, parse_number, table, with_interval


def add_model_option(parser: argparse.ArgumentParser) -> None:
    """``--table``: a sensor model file from ``ikf calibrate`` (default: the built-in sensor)."""
    parser.add_argument("--table", metavar="TABLE.json",
                        help="sensor model (curve + noise table) from `ikf calibrate`; default: the "
                             "built-in SHARP GP2Y0A02YK0F with the assumed default noise table")


def add_max_hours_option(parser: argparse.ArgumentParser, work: str) -> None:
    """``--max-hours``: refuse work projected (from its first half second) to take longer."""
    parser.add_argument("--max-hours", type=positive_float, default=24.0, metavar="H",
                        help=f"refuse a {work} projected to take longer than this (default 24), judged from the pace "
                             "of its first half second; one projected beyond a minute says how long on stderr")


def notice(command: str):
    """A one-line note on stderr from ``ikf COMMAND`` (e.g. how long a run will take)."""
    return lambda message: print(f"ikf {command}: {message}", file=sys.stderr, flush=True)


def load_model(path: str | None):
    """The :class:`~ikf.api.SensorModel` of ``--table``, or the built-in one (:func:`ikf.api.load_model`)."""
    from ikf.api import load_model as load

    return load(path)


def _whole_number(minimum: int, what: str, maximum: int | None = None):
    """An argparse type for whole numbers >= ``minimum`` (and <= ``maximum``)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r:.40}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what} >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"expected {what} <= {maximum}, got {value}")
        return value

    return parse


positive_int = _whole_number(1, "a whole number")
#: numpy's SeedSequence uses a seed whole, however large.
seed_int = _whole_number(0, "a seed, a whole number")
#: A seed that reaches an FMU travels as an FMI Integer (32 bits): larger ones would wrap.
FMU_SEED_MAX = 2 ** 31 - 1
fmu_seed_int = _whole_number(0, "a seed, a whole number", FMU_SEED_MAX)


#: A study shows its progress bar once it has run this long, s.
PROGRESS_DELAY_S = 2.0


def add_trust_units_option(parser: argparse.ArgumentParser) -> None:
    """``--trust-units``: accept a log's velocity and time that look like cm/s or ms."""
    parser.add_argument("--trust-units", action="store_true",
                        help="accept velocities above 10 (m/s) and time steps above 1 (s), which are "
                             "otherwise refused as likely cm/s or ms, and gaps in time over 100 steps")


def add_distance_unit_option(parser: argparse.ArgumentParser, column: str = "--distance",
                             option: str = "--distance-unit") -> None:
    """``--distance-unit`` (``option``): the unit a log's distance column (``column``) is in, converted to m as
    it is read (``ikf calibrate --distance-unit``, ``ikf run --truth-unit``)."""
    from ikf.io import DISTANCE_UNITS

    parser.add_argument(option, choices=tuple(DISTANCE_UNITS), default="m",
                        help=f"the unit of the {column} column (default m), converted to m as it is read; "
                             "every other distance option stays in m")


def add_time_unit_option(parser: argparse.ArgumentParser) -> None:
    """``--time-unit``: the unit of a log's ``--time`` column (``ikf run``, ``tune``, ``report``)."""
    from ikf.models.log import TIME_UNITS

    parser.add_argument("--time-unit", choices=tuple(TIME_UNITS), default="s",
                        help="the unit of the --time column (default s; ms for an Arduino's millis(), us for "
                             "micros(), ns for a ROS export's %%time), converted to s as it is read")


def add_truth_unit_option(parser: argparse.ArgumentParser) -> None:
    """``--truth-unit``: the unit of a log's ``--truth`` column (``ikf run``, ``tune``, ``report``)."""
    from ikf.io import TRUTH_UNIT_OPTION

    add_distance_unit_option(parser, "--truth", TRUTH_UNIT_OPTION)


def check_finite_estimates(result, time_s) -> None:
    """A filter whose estimate is not finite is an error (its arithmetic overflowed), never dashes.

    Checks the estimates ``result`` keeps, and the per-run figures of every run.
    """
    from ikf.core.errors import ModelError

    summaries = dict(result.filters or {})
    if getattr(result, "best_constant", None) is not None:
        summaries["best_constant"] = result.best_constant
    # The variance too: a filter whose P overflowed falls back on dead reckoning, with a
    # finite estimate and an infinite claimed uncertainty.
    bad = {name: ~(np.isfinite(est.x_hat_m) & np.isfinite(est.result.p_post)) for name, est in result.estimates.items()}
    where = {name: f"from time {float(time_s[np.argwhere(b)[0][0]]):g} s on" for name, b in bad.items() if b.any()}
    where.update({name: f"in run {int(np.argmax(~np.isfinite(s.metrics.rmse_m)))}" for name, s in summaries.items()
                  if name not in where and not np.isfinite(s.metrics.rmse_m).all()})
    if where:
        name, text = next(iter(where.items()))
        raise ModelError(f"the {name} filter's estimate is not finite {text} (Q = {result.q_m2:g} m^2, "
                         f"R = {result.r_conventional_m2:g} m^2): its arithmetic overflowed; give a smaller "
                         "--q or --r")


def finite_float(text: str) -> float:
    """An argparse type for finite numbers, written as data files write them (no ``1_0``, ``nan``)."""
    try:
        return parse_number(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r:.40}") from None


def positive_float(text: str) -> float:
    value = finite_float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value


def gate_value(text: str) -> float:
    """``--gate``: a chi-square threshold > 0 on the normalised innovation squared, or ``off``."""
    if text.strip().lower() == "off":
        return 0.0
    return positive_float(text)


def nonnegative_float(text: str) -> float:
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def nonzero_float(text: str) -> float:
    """An argparse type for finite numbers other than 0 (a scale)."""
    value = finite_float(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"expected a finite non-zero number, got {text}")
    return value


def add_gate_option(parser: argparse.ArgumentParser) -> None:
    from ikf.core.kalman import DEFAULT_GATE

    parser.add_argument("--gate", type=gate_value, default=DEFAULT_GATE, metavar="G",
                        help=f"innovation gate: reject a reading whose normalised innovation squared exceeds G "
                             f"(chi-square, default {DEFAULT_GATE:g}); 'off' turns it off")


def add_update_option(parser: argparse.ArgumentParser) -> None:
    from ikf.core.kalman import DEFAULT_UPDATE, UPDATES

    parser.add_argument("--update", choices=UPDATES, default=None,
                        help="the proposed filter's update: 'distance', the paper's, on the distance inverted "
                             "from the reading with R in m^2; 'voltage', in the sensor's own units, linearised at "
                             "the prediction with the table's sigma_V^2 (no inverse; default "
                             f"{DEFAULT_UPDATE}, with any --model, chosen by the Monte Carlo studies: see the "
                             "README); one sensor only")


#: How the run and simulate commands name each ``--update``.
UPDATE_WORDS = {"distance": "on the distance inverted from the reading (the paper's form)",
                "voltage": "in volts, linearised at the prediction (sigma_V^2 of the predicted bin)"}


def refuse_fused_update(args) -> None:
    """``--update`` is the one-sensor filter's: refused with ``--sensor`` (the fused filter's is the distance form)."""
    if args.update is not None:
        raise InputValueError("--update is for one sensor (--voltage, or the paper's simulation); with --sensor "
                              "the fused filter updates on each sensor's distance")


def add_error_model_option(p, default: str | None, which: str) -> None:
    """``--model``: the filters' error model (``run``, ``simulate``, ``tune``)."""
    p.add_argument("--model", choices=("random-walk", "scale", "bias"), default=default,
                   help="error model: the paper's random walk, or with a drift state estimated alongside: a "
                        "scale error of the velocity (a commanded velocity the robot does not quite reach) or a "
                        f"velocity bias ({which})")


def add_log_options(p: argparse.ArgumentParser, fused: bool = False) -> None:
    """The columns of a recorded log, the sensor model, the start, the gate, the velocity scale.

    ``fused``: ``--voltage`` may be replaced by one ``--sensor`` per sensor (``ikf run``).
    """
    p.add_argument("log", metavar="LOG.csv")
    p.add_argument("--time", required=True, metavar="COL",
                   help="column of sample times, s (or as --time-unit says; a time of day or an ISO-8601 date and "
                        "time is read as such); every COL is a name in the header, or, in a file without one, "
                        "the column's number counting from 1")
    add_time_unit_option(p)
    p.add_argument("--velocity", required=True, metavar="COL",
                   help="column of odometry velocity, m/s (positive when moving away from the sensor)")
    p.add_argument("--voltage", required=not fused, metavar="COL",
                   help="column of IR voltage, V" + (" (one sensor; or give --sensor)" if fused else ""))
    if fused:
        from ikf.cli import fusion

        fusion.add_options(p, fusion.RUN_SENSOR_HELP)
    p.add_argument("--truth", metavar="COL",
                   help="column of reference position, m (or as --truth-unit says; enables metrics)")
    add_truth_unit_option(p)
    add_model_option(p)
    p.add_argument("--x0", type=positive_float, metavar="M",
                   help="start position, m (default: the robust median of the first readings that agree)")
    add_gate_option(p)
    p.add_argument("--velocity-scale", type=nonzero_float, default=1.0, metavar="S",
                   help="multiply the velocity column by S (e.g. -1 for the other direction, 0.01 for cm/s)")
    add_trust_units_option(p)


def log_reading(args) -> dict:
    """How :func:`ikf.api.replay` and :func:`ikf.api.tune` read the log of :func:`add_log_options`
    (one sensor): its columns, the velocity's scale, the truth's unit, and whether to check units."""
    return dict(time=args.time, velocity=args.velocity, voltage=args.voltage, truth=args.truth,
                velocity_scale=args.velocity_scale, truth_unit=args.truth_unit, time_unit=args.time_unit,
                check_units=not args.trust_units)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="the paper's simulation as a Monte Carlo study (Table 1 analog)",
        description="Simulate the paper's scenario (60 cm towards the sensor, 35 cm back) for many "
                    "seeds and compare the conventional (constant R), proposed (R per voltage bin) "
                    "and oracle (true R) indirect Kalman filters, and the best constant R.")
    p.add_argument("--seeds", type=positive_int, default=None, metavar="N",
                   help="Monte Carlo runs (default 200; 20 with --sensor)")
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
    add_update_option(p)
    from ikf.cli import fusion

    fusion.add_options(p, fusion.SIMULATE_SENSOR_HELP)
    p.add_argument("--tune", action="store_true",
                   help="fit the process model (drive lag, Q, R scales; with --sensor each sensor's lag too) on the "
                        "simulated runs first, as `ikf tune` does from a log (no truth), and run every filter with it")
    add_error_model_option(p, "random-walk", "default random-walk; every filter's, the tuned fit's too")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar (shown on a terminal for a long study)")
    add_max_hours_option(p, "study")
    p.set_defaults(handler=simulate_command)

    p = subparsers.add_parser(
        "calibrate", help="calibration samples -> sensor curve + noise table (JSON)",
        description="Fit the sensor's reading-distance curve on its valid branch and the "
                    "per-bin noise table (the paper's section 2.2.1) from a CSV of reference "
                    "distances (m; cm or mm with --distance-unit) and readings (V, or as the rig logs "
                    "them: mV or ADC counts, a ranger's m, cm or mm). Rows with an empty, NaN, NA or "
                    "inf cell are dropped; the rows may come in any order; a file without a header "
                    "names its columns by number (--distance 1 --voltage 2). The valid "
                    "branch is found at both ends (fold-back peak, far-end noise floor), the "
                    "curve form and the bins are chosen from the data.")
    p.add_argument("data", metavar="DATA.csv")
    p.add_argument("--distance", required=True, metavar="COL",
                   help="column of reference distances, m (or as --distance-unit says)")
    p.add_argument("--voltage", required=True, metavar="COL",
                   help="column of sensor readings, V (or as logged: mV or ADC counts, a ranger's m, cm or mm)")
    add_distance_unit_option(p)
    p.add_argument("--curve", choices=("auto", "sharp", "spline", "linear"), default="auto",
                   help="curve form: sharp V = a/(L+b)+c (IR), monotone spline, linear (ultrasonic); "
                        "default auto: the simplest whose cross-validated residual is within 1 %% of the best")
    p.add_argument("--bins", type=positive_int, metavar="N",
                   help="number of bins (default 10, or fewer, down to 3, when the valid branch has too few samples "
                        "for 10 bins of --min-count each; given, a bin short of samples is an error)")
    p.add_argument("--bins-by", choices=("auto", "width", "count"), default="auto",
                   help="equal-width bins (the paper's), equal sample counts, or auto (default): "
                        "equal width if every bin gets --min-count samples, else equal count")
    p.add_argument("--vmin", type=finite_float, metavar="V", help="lowest bin edge (default: the valid branch's lowest reading)")
    p.add_argument("--vmax", type=finite_float, metavar="V", help="highest bin edge (default: the valid branch's highest reading)")
    p.add_argument("--min-distance", type=positive_float, metavar="M",
                   help="use samples from this distance on, m (whatever --distance-unit)")
    p.add_argument("--max-distance", type=positive_float, metavar="M",
                   help="use samples up to this distance, m (whatever --distance-unit)")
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
    add_log_options(p, fused=True)
    p.add_argument("--q", type=positive_float, metavar="Q", help="process noise per step, m^2")
    p.add_argument("--r", type=positive_float, metavar="R", help="conventional filter's constant R, m^2")
    p.add_argument("--q1", type=float, default=None, metavar="Q1",
                   help="speed term of the process noise q0 + q1 (v dt)^2 (default 3)")
    p.add_argument("--tuned", metavar="T.json", help="q0, q1 and the R scale fitted by `ikf tune`")
    p.add_argument("--drive-lag", type=nonnegative_float, metavar="S",
                   help="the drive follows the logged (commanded) velocity with a first-order lag of S s "
                        "(default: the --tuned fit's, else 0; `ikf tune` estimates it)")
    p.add_argument("--r-rule", choices=("per-bin", "continuous"), default="per-bin",
                   help="the proposed filter's R: the paper's step function per voltage bin (default), or the "
                        "calibration's continuous noise fit at the predicted position (model files from this "
                        "version's `ikf calibrate`)")
    add_update_option(p)
    add_error_model_option(p, None, "default: the paper's random walk, or the --tuned fit's; tune with the same "
                                    "--model")
    p.add_argument("--p0", type=positive_float, metavar="P0",
                   help="prior variance of the start position, m^2 (default: the first usable reading's R)")
    p.add_argument("-o", "--output", metavar="OUT.csv", help="write the estimates to this CSV")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.set_defaults(handler=run_command)


def simulate_command(args) -> int:
    from ikf import api

    args.seeds_given = args.seeds is not None
    if args.sensor:
        from ikf.cli.fusion import simulate_fused

        refuse_fused_update(args)
        return simulate_fused(args)
    if args.seeds is None:
        args.seeds = 200
    from ikf.estimation.study import PAPER_TABLE1_CM
    from ikf.io import json_text
    from ikf.reports import tables
    from ikf.core.errors import ModelError
    from ikf.core.pace import Pace
    from ikf.reports.progress import progress_for

    bar = progress_for(1, args.quiet, delay_s=PROGRESS_DELAY_S)
    pace = Pace(f"{args.seeds} Monte Carlo runs", args.max_hours * 3600.0, "give fewer --seeds, or raise the limit "
                "(--max-hours)", lambda message: bar.note(f"ikf simulate: {message}"), ModelError)

    def progress(done, total):  # the study counts passes over its chunks of runs, not runs
        pace.update(done, total)
        bar.show(done, total, f"passes over the {args.seeds} runs")

    try:
        result = api.simulate(load_model(args.table), runs=args.seeds, seed=args.seed,
                              q_m2=args.q, r_m2=args.r, scenario=args.scenario, gate=args.gate,
                              noise_scale=args.noise_scale, update=args.update, progress=progress,
                              tune=args.tune, error_model=args.model)
    finally:
        bar.close()
    sensor, noise = result.config.rig.sensor, result.config.rig.table
    check_finite_estimates(result, result.log.time_s)
    if args.json:
        print(json_text(result.to_json()))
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
    print(f"update         proposed filter: {UPDATE_WORDS[result.config.update]}")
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


def check_distance_options_in_metres(args, *options) -> None:
    """With ``--distance-unit`` cm or mm, refuse distance options (``(name, value)``, in m)
    beyond any range sensor's reach: they were given in the column's unit."""
    from ikf.io import DISTANCE_UNITS
    from ikf.models.calibration import MAX_PLAUSIBLE_DISTANCE_M

    if args.distance_unit == "m":
        return
    for name, value in options:
        if value is not None and value > MAX_PLAUSIBLE_DISTANCE_M:
            raise InputValueError(f"{name} {value:g} is in m whatever --distance-unit (at most "
                                  f"{MAX_PLAUSIBLE_DISTANCE_M:g} m): {value:g} {args.distance_unit} is "
                                  f"{name} {value * DISTANCE_UNITS[args.distance_unit]:g}")


def calibration_notes(found) -> list[str]:
    """Lines on what the log's habits did to a calibration: the reference's out-of-range
    code, its own noise, rows sharing one noise sample, rows sorted by distance."""
    lines = []
    if found.samples_at_code:
        lines.append(f"reference: {found.samples_at_code} rows read {found.reference_code:g} m, the reference's "
                     "out-of-range code (no distance): dropped")
    reference, dependence, std = found.reference, found.dependence, found.table.std_v
    if reference is not None and math.isfinite(reference.std_m) and reference.std_m > 0:
        measured = (std ** 2 + reference.bin_std ** 2) ** 0.5
        worst = float((reference.bin_std / measured).max())
        if worst > 0.05:
            lines.append(f"reference noise {1000 * reference.std_m:.2f} mm (its row-to-row roughness): up to "
                         f"{100 * worst:.0f} % of a bin's spread, taken out of the stds in quadrature"
                         + (f"; it makes up most of the spread in bin {', '.join(map(str, reference.dominated))}, "
                            "kept at half the measured std" if reference.dominated else ""))
    if found.lag is not None and found.lag.rows != 0:
        lines.append(f"reading lag: the readings lag the reference by {found.lag.rows:+.2f} rows"
                     + (f" (+-{found.lag.std_error:.2f}; approach and retreat disagree)" if not found.lag.given else "")
                     + ": the distances were shifted by it")
    if dependence is not None and dependence.rows_per_sample > 1.05:
        lines.append(f"noise: consecutive rows share their noise, {dependence.rows_per_sample:.1f} rows per independent "
                     "sample (a logger faster than the sensor updates): the std intervals count that many times "
                     "fewer samples")
    if dependence is not None and not dependence.row_order:
        lines.append("rows not in time order (sorted by distance, or shuffled): the reference's own noise cannot be told from the row order (none is "
                     "taken out of the stds) and rows sharing one noise sample may be hidden; a log in time order "
                     "tells both")
    return lines


def calibrate_command(args) -> int:
    import shlex

    from ikf import api
    from ikf.core.errors import InputValueError
    from ikf.core.noise import bin_r, pooled_r
    from ikf.io import atomic_write_text, check_outputs, model_to_json

    if args.plot is not None and not args.plot.lower().endswith((".png", ".pdf")):
        raise InputValueError(f"--plot {args.plot}: the figure is written as .png or .pdf; name the file so")
    check_outputs({"-o": args.output, "--plot": args.plot}, [args.data])
    check_distance_options_in_metres(args, ("--min-distance", args.min_distance), ("--max-distance", args.max_distance))
    found = api.calibrate(args.data, distance=args.distance, voltage=args.voltage, curve=args.curve, bins=args.bins,
                          bins_by=args.bins_by, vmin=args.vmin, vmax=args.vmax, min_distance=args.min_distance,
                          max_distance=args.max_distance, min_count=args.min_count,
                          distance_unit=args.distance_unit)
    for note in found.notes:  # rows of the file it could not read and skipped, as `ikf run` says them
        print(f"warning: {note}", file=sys.stderr)
    sensor, noise = found.sensor, found.table
    r_bins = bin_r(sensor, noise)
    command = ["ikf", "calibrate", args.data, "--distance", args.distance, "--voltage", args.voltage,
               "--curve", args.curve, "--bins-by", args.bins_by, "--min-count", str(args.min_count)]
    if args.distance_unit != "m":
        command += ["--distance-unit", args.distance_unit]
    for option, value in (("--bins", args.bins), ("--vmin", args.vmin), ("--vmax", args.vmax),
                          ("--min-distance", args.min_distance),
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
    converted = "" if args.distance_unit == "m" else f" (distances read in {args.distance_unit}, shown in m)"
    print(f"{args.data}{converted}: {found.samples_total} rows, {found.samples_not_finite} dropped (empty, NaN, NA, "
          "inf or distance <= 0); "
          f"{found.samples_used} samples used, {found.outliers_rejected} rejected as spikes, "
          f"{found.samples_off_branch} off the branch or span")
    peak = "none in the samples" if math.isnan(b.peak_m) else f"{b.peak_m:.3f} m"
    change = "rise" if b.rising else "fall"
    where = "end of the dead zone" if found.sensor_kind == "linear" else "fold-back peak"
    # Nothing dropped: the branch starts at the first sample (a peak in the first station is no fold-back).
    near_end = (f"near end {b.dropped_near} samples dropped ({where}: {peak})" if b.dropped_near else
                "near end at the sweep's first sample (no sample before it: the sensor's range may start closer)")
    far_end = (f"far end {b.dropped_far} dropped (no significant {change} beyond)" if b.dropped_far else
               f"far end at the sweep's last sample (the readings still {change} there: the sensor's range may "
               "reach further)")
    print(f"valid branch {b.near_m:.3f}-{b.far_m:.3f} m ({sensor.voltage_span_v[0]:.3f}-{sensor.voltage_span_v[1]:.3f} "
          f"{unit}), found in the data: {near_end}, {far_end}")
    for line in calibration_notes(found):
        print(line)
    print(f"curve: {found.curve.form} ({found.curve.reason})")
    print(f"bins: {noise.n_bins}, {found.bins_by}" + (f" ({found.bins_note})" if found.bins_note else ""))
    # Noise in millivolts (or mm) where the unit is V (or m); counts and cm as they are.
    milli, std_unit = (1000, f"m{unit}") if unit in ("V", "m") else (1, unit)
    rows = []
    for k in range(noise.n_bins):
        low, high = noise.std_ci_v[k]
        rows.append([str(k), f"{noise.edges_v[k]:.3f}-{noise.edges_v[k + 1]:.3f}", f"{noise.mean_v[k]:.4f}",
                     f"{milli * noise.std_v[k]:.2f} [{milli * low:.2f}, {milli * high:.2f}]",
                     f"{noise.variance_v2[k]:.3e}", str(noise.count[k]), f"{100 * found.spike_fraction[k]:.1f}",
                     cm(r_bins[k] ** 0.5)])
    print(table(["bin", unit, f"mean {unit}", f"std {std_unit} [95 % CI]", f"variance {unit}^2", "count", "spikes %",
                 "sigma_L cm"], rows))
    print(f"pooled R (conventional filter's default) {pooled_r(sensor, noise):.3e} m^2")
    if args.plot is not None:
        print(f"drew {args.plot}")
    print(f"wrote {args.output}")
    return 0


def run_command(args) -> int:
    from ikf import api
    from ikf.cli.fusion import print_warnings
    from ikf.estimation.study import PAPER_TABLE2_CM
    from ikf.io import check_outputs, json_text, write_columns
    from ikf.reports import tables

    if args.q is not None and args.q1 is not None:
        raise InputValueError(f"--q {args.q:g} sets a constant Q per step and --q1 {args.q1:g} the speed term of the "
                              "default Q = q0 + q1 (v dt)^2: give one of them")
    if args.sensor:
        from ikf.cli.fusion import run_fused

        refuse_fused_update(args)
        return run_fused(args)
    if args.voltage is None:
        raise InputValueError("give the sensor's column with --voltage COL (one sensor) or each sensor with "
                              "--sensor NAME=COLUMN:MODEL.json")
    check_outputs({"-o": args.output}, [args.log, args.table, args.tuned])
    model = load_model(args.table)
    if args.q1 is not None and not (math.isfinite(args.q1) and args.q1 >= 0):
        raise InputValueError(f"--q1 must be a finite number >= 0, got {args.q1}")
    options = dict(q_m2=args.q, r_m2=args.r, x0_m=args.x0, p0_m2=args.p0, gate=args.gate, q1=args.q1,
                   error_model=args.model, drive_lag_s=args.drive_lag, r_rule=args.r_rule, update=args.update)
    if args.tuned is not None:  # its own file's errors, before the log's
        from ikf.estimation.tuning import Tuned, read_tuned

        read_tuned(args.tuned, Tuned)
    # Read, checked (units, travel, usable readings, start, direction) and replayed by the API, which
    # names the file in an error about the log as a whole; `ikf tune` reads and checks it the same way.
    result = api.replay(args.log, model, **options, tuned=args.tuned, **log_reading(args))
    log = result.log
    check_finite_estimates(result, log.time_s)
    print_warnings(result)
    if args.output:
        write_columns(args.output, result.to_columns())
    if args.json:
        print(json_text(result.to_json()))
        return 0
    print(table(*count_rows(result.estimates)))
    missed = result.estimates["proposed"].observations.missed_counts()
    print(f"{args.log}: {log.n_steps} samples over {log.time_s[-1] - log.time_s[0]:.2f} s; "
          f"missed readings: {', '.join(f'{k} {v}' for k, v in missed.items()) or 'none'}")
    print(f"Q              {result.q_m2:.3e} m^2 per step ({result.q_source})")
    print(f"conventional R {result.r_conventional_m2:.3e} m^2 ({result.r_source})")
    print(f"update         proposed filter: {UPDATE_WORDS[result.update]}")
    if result.final_drift() is not None:
        unit = "of the commanded travel not travelled" if result.error_model == "scale" else "m/s of velocity bias"
        print(f"drift at the end ({result.error_model}): " + ", ".join(
            f"{name} {value:+.4f}" for name, value in result.final_drift().items()) + f" ({unit})")
    if result.filters is None:
        print("no --truth column: estimates only" + ("" if args.output else " (use -o OUT.csv to write them)"))
    else:
        print()
        scored = int(np.isfinite(log.x_ref_m).sum())
        over = "" if scored == log.n_steps else f" (over the {scored} of {log.n_steps} rows with a truth)"
        print(f"Table 2 analog: error = estimate - truth, cm{over}")
        print(table(*tables.error_rows(result.filters, PAPER_TABLE2_CM)))
        print("(paper: the mean error of the paper's Table 2, its own experiment on its own rig; for scale, "
              "not a figure this log should reach)")
        if args.tuned:
            default = api.replay(args.log, model, **options, **log_reading(args))
            print()
            print(f"tuned ({args.tuned}) against the default Q and R, RMSE cm")
            print(table(["filter", "tuned", "default"],
                        [[name, cm(result.filters[name].interval("rmse_m").mean),
                          cm(default.filters[name].interval("rmse_m").mean)] for name in ("conventional", "proposed")]))
    if args.output:
        print(f"wrote {args.output}", file=sys.stderr if args.json else sys.stdout)
    return 0
