"""``--sensor`` and ``--lag`` of ``ikf run`` and ``ikf simulate``: several sensors in one filter."""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from ikf.core.errors import InputValueError, ModelError
from ikf.text import cm, table

RUN_SENSOR_HELP = ("a sensor of a fused filter, NAME=COLUMN:MODEL.json (MODEL from `ikf calibrate`; "
                   "repeatable; empty cells are readings it did not give). Replaces --voltage/--table")
SIMULATE_SENSOR_HELP = ("simulate the multi-sensor robot course with a sensor NAME=KIND (repeatable; KIND: "
                        "GP2Y0A02YK0F, GP2Y0A21YK, GP2Y0A41SK, GP2Y0A710K0F, ultrasonic; each calibrated "
                        "from its own simulated sweep with `ikf calibrate`'s defaults); "
                        "--sensor default: three IR models and an ultrasonic ranger")
LAG_HELP = "the sensor NAME reads the position S seconds ago (repeatable; default 0)"


def sensor_spec(text: str) -> tuple[str, str]:
    """``NAME=REST`` -> ``(NAME, REST)``, with a one-line error for anything else."""
    if text.strip() == "default":  # simulate's default sensor set
        return "default", "default"
    name, sep, rest = text.partition("=")
    if not sep or not name.strip() or not rest.strip():
        raise argparse.ArgumentTypeError(f"expected NAME=..., got {text!r}")
    return name.strip(), rest.strip()


def lag_spec(text: str) -> tuple[str, float]:
    name, value = sensor_spec(text)
    try:
        lag = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=SECONDS, got {text!r}") from None
    if not (math.isfinite(lag) and lag >= 0):
        raise argparse.ArgumentTypeError(f"a lag must be a finite number of seconds >= 0, got {text!r}")
    return name, lag


def add_options(parser: argparse.ArgumentParser, help_text: str) -> None:
    parser.add_argument("--sensor", action="append", type=sensor_spec, metavar="NAME=...", help=help_text)
    parser.add_argument("--lag", action="append", type=lag_spec, default=[], metavar="NAME=S", help=LAG_HELP)


def lags(args, names) -> dict[str, float]:
    given = dict(args.lag)
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise InputValueError(f"--lag names no sensor: {', '.join(map(repr, unknown))} "
                              f"(sensors: {', '.join(map(repr, names))})")
    return given


def run_sensors(args):
    """The ``FusedSensor`` list of ``ikf run --sensor NAME=COLUMN:MODEL.json ...``."""
    from ikf.api import FusedSensor

    out = []
    for name, rest in args.sensor:
        column, sep, model = rest.partition(":")
        if not column:
            raise InputValueError(f"--sensor {name}={rest}: expected NAME=COLUMN:MODEL.json")
        if column.lower().endswith(".json") and not model.lower().endswith(".json"):
            raise InputValueError(f"--sensor {name}={rest}: expected NAME=COLUMN:MODEL.json (the column first, then "
                                  f"the model: {name}={model}:{column}?)")
        out.append(FusedSensor(name, column, model or None))
    given = lags(args, [s.name for s in out])
    return [s._replace(lag_s=given.get(s.name, 0.0)) for s in out]


def simulate_set(args):
    """The ``(name, kind, lag)`` set of ``ikf simulate --sensor NAME=KIND ...``."""
    from ikf.estimation.fusion import DEFAULT_SENSOR_SET
    from ikf.models.sweeps import sweep_models

    if [name for name, _ in args.sensor] == ["default"]:
        chosen = [(name, kind) for name, kind, _ in DEFAULT_SENSOR_SET]
        default_lag = {name: lag for name, _, lag in DEFAULT_SENSOR_SET}
    else:
        chosen, default_lag = list(args.sensor), {}
    known = sweep_models()
    for name, kind in chosen:
        if kind not in known:
            raise InputValueError(f"--sensor {name}={kind}: unknown sensor kind; known: {', '.join(known)}")
    given = lags(args, [name for name, _ in chosen])
    return tuple((name, kind, given.get(name, default_lag.get(name, 0.0))) for name, kind in chosen)


def filter_rows(result) -> tuple[list[str], list[list[str]]]:
    """RMSE, mean error and mean |error| per filter, cm, with 95 % CIs over runs."""
    rows = []
    runs = np.ndim(next(iter(result.filters.values())).metrics.rmse_m) > 0

    def shown(interval):
        return f"{cm(interval.mean)} [{cm(interval.low)}, {cm(interval.high)}]" if runs else cm(interval.mean)

    for name, summary in result.filters.items():
        rows.append([name, shown(summary.interval("rmse_m")), shown(summary.interval("mean_error_m")),
                     cm(summary.interval("mean_abs_error_m").mean), cm(summary.interval("max_abs_error_m").mean)])
    ci = " [95 % CI]" if runs else ""
    return ["filter", f"RMSE cm{ci}", f"mean error cm{ci}", "mean |error| cm", "max |error| cm"], rows


def count_rows(result) -> tuple[list[str], list[list[str]]]:
    counts = result.estimates["proposed"].counts()
    keys = ("used", "gated", "not_observable", "foldback_resolved", "off_branch_outliers")
    rows = [[name, *(str(c[k]) for k in keys), "-" if c["mean_nis"] is None else f"{c['mean_nis']:.2f}"]
            for name, c in counts.items()]
    return ["sensor (fused proposed)", "used", "gated", "not observable", "fold-back", "off branch", "mean NIS"], rows


def contribution_rows(result) -> tuple[list[str], list[list[str]]]:
    """Per span of the estimated position: steps there and each sensor's share of the information."""
    spans = result.estimates["proposed"].contributions()["spans"]
    names = [c.name for c in result.channels]
    rows = [[f"{s['from_m']:.2f}-{s['to_m']:.2f}", str(s["steps"]),
             *(f"{100 * s['sensors'][n]['information_share']:.0f} % ({s['sensors'][n]['rejected']} rej.)"
               for n in names)] for s in spans]
    return ["span m", "steps", *names], rows


def print_fused(result, heading: str) -> None:
    print(heading)
    for c in result.channels:
        lo, hi = c.sensor.distance_span_m
        print(f"  {c.name:12s} {c.sensor.form} curve, valid {lo:.3f}-{hi:.3f} m, lag {c.lag_s:.3g} s ({c.sensor.name})")
    print(f"Q {result.q_m2:.3e} m^2 per step (median); gate {result.gate:g}")
    print()
    print(table(*count_rows(result)))
    print()
    print("Share of the information each sensor gave the fused proposed filter, per span of its estimate")
    print(table(*contribution_rows(result)))
    if result.filters is not None:
        print()
        print("error = estimate - truth, cm" + ("; mean over runs [95 % CI]" if result.log.v_odo_mps.ndim > 1 else ""))
        print(table(*filter_rows(result)))
        if result.best_constant_r_m2:
            print("best constant R per sensor (m^2): " + ", ".join(
                f"{n} {r:.3g}" for n, r in result.best_constant_r_m2.items()))
    print_warnings(result)


def print_warnings(result) -> None:
    """The result's warnings on standard error (with --json too: the JSON also lists them)."""
    for warning in result.warnings:
        print(f"warning: {warning}", file=sys.stderr)


def refuse_one_sensor_options(args) -> None:
    """``--voltage`` and ``--table`` are one sensor's: refused with ``--sensor`` (``ikf run``, ``ikf tune``)."""
    if args.voltage is not None or args.table is not None:
        raise InputValueError("--sensor replaces --voltage and --table: give every sensor as "
                              "--sensor NAME=COLUMN:MODEL.json")


def run_fused(args) -> int:
    """``ikf run LOG.csv --time T --velocity V --sensor NAME=COL:MODEL.json ...``."""
    from ikf import api
    from ikf.io import check_outputs, json_text, write_columns

    refuse_one_sensor_options(args)
    sensors = run_sensors(args)
    check_outputs({"-o": args.output}, [args.log, args.tuned, *(s.model for s in sensors)])
    tuned = None
    if args.tuned is not None:
        from ikf.estimation.tuning import TunedFused, check_fit_sensors, read_tuned

        tuned = read_tuned(args.tuned, TunedFused)
        check_fit_sensors(tuned, [s.name for s in sensors], args.tuned)
        if args.model not in (None, tuned.error_model):  # as the one-sensor run: the fit's model, or an error
            raise ModelError(f"{args.tuned} was fitted for the error model {tuned.error_model!r}, not "
                             f"{args.model!r}: leave --model out, or tune again with `ikf tune --model {args.model}`")
        args.model = tuned.error_model
    # The API names the file in an error about the log as a whole.
    result = api.replay_fused(args.log, sensors, time=args.time, velocity=args.velocity, truth=args.truth,
                              truth_unit=args.truth_unit, time_unit=args.time_unit, x0_m=args.x0, p0_m2=args.p0,
                              gate=args.gate, q_m2=args.q,
                              q1=args.q1, velocity_scale=args.velocity_scale, check_units=not args.trust_units,
                              error_model=args.model or "random-walk", tuned=tuned, lags_given=dict(args.lag),
                              drive_lag_s=args.drive_lag, r_rule=args.r_rule)
    if args.output:
        write_columns(args.output, result.to_columns())
    if args.json:
        print(json_text(result.to_json()))
        print_warnings(result)
    else:
        print_fused(result, f"{args.log}: {result.log.n_steps} samples, {len(sensors)} sensors fused")
        if args.output:
            print(f"wrote {args.output}")
    return 0


def simulate_fused(args) -> int:
    """``ikf simulate --sensor NAME=KIND ...``: the multi-sensor course as a Monte Carlo study."""
    from ikf import api
    from ikf.io import json_text

    if args.table is not None or args.noise_scale != 1.0 or args.q is not None or args.r is not None:
        raise InputValueError("--sensor simulates its own calibrated sensors: --table, --noise-scale, --q and "
                              "--r go with the one-sensor study")
    sensor_set = simulate_set(args)
    runs = args.seeds if args.seeds_given else 20
    result = api.simulate_fused(sensor_set, runs=runs, seed=args.seed, gate=args.gate, tuned=args.tune,
                                error_model=args.model)
    if args.json:
        out = result.to_json()
        out.update(runs=runs, seed=args.seed)
        print(json_text(out))
        return 0
    print_fused(result, f"The multi-sensor robot course: {result.log.n_steps} steps at "
                        f"{1 / (result.log.time_s[1] - result.log.time_s[0]):.0f} Hz, {runs} Monte Carlo runs, "
                        f"seed {args.seed}; sensors:")
    if result.tuned is not None:
        fit = result.tuned
        print(f"Process model fitted on the runs by the innovation likelihood (no truth), used by every filter: "
              f"drive lag {fit.drive_lag_s:.3f} s, q0 {fit.q0_m2:.3e} m^2, q1 {fit.q1:.3g}, R scale "
              + ", ".join(f"{n} {v:.3g}" for n, v in fit.r_scale.items()))
    print()
    print("Paired over the same runs: fused proposed minus ..., RMSE cm [95 % CI]")
    print(table(["other filter", "difference cm"],
                [[other, "{} [{}, {}]".format(*(cm(x) for x in result.paired_difference("rmse_m", "proposed", other)))]
                 for other in result.filters if other != "proposed"]))
    return 0
