"""``ikf tune``: fit the process noise ``q0 + q1 (v dt)^2`` and a scale on R to a log."""

from __future__ import annotations

import json

from ikf.cli.fusion import print_warnings
from ikf.cli.study import add_error_model_option, add_log_options, load_model, log_reading
from ikf.text import table


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "tune", help="fit Q = q0 + q1 (v dt)^2 and an R scale to a log by its innovation likelihood",
        description="Fit the speed-dependent process noise Q = q0 + q1 (v dt)^2 and a scale on every "
                    "bin's R by maximising the innovation likelihood of the proposed filter on the log "
                    "(no truth needed); `ikf run --tuned T.json` uses the result.")
    add_log_options(p, fused=True)
    add_error_model_option(p, "random-walk", "default random-walk: the model to fit for; with a drift state its "
                                             "own Q is fitted too, and `run --tuned` takes the model from the fit")
    p.add_argument("-o", "--output", default="tuned.json", metavar="T.json",
                   help="where to write the fit (default tuned.json)")
    p.set_defaults(handler=tune_command)


def tune_command(args) -> int:
    from ikf import api
    from ikf.estimation.study import DRIFT_PRIORS
    from ikf.io import atomic_write_text, check_outputs

    if args.sensor:
        return tune_fused_command(args)
    if args.voltage is None:
        from ikf.core.errors import InputValueError

        raise InputValueError("give the sensor's column with --voltage COL (one sensor) or each sensor with "
                              "--sensor NAME=COLUMN:MODEL.json")

    check_outputs({"-o": args.output}, [args.log, args.table])
    # The log read and checked as `ikf run` reads and checks it (api.tune: the same code).
    found = api.tune(args.log, load_model(args.table), x0_m=args.x0, gate=args.gate, error_model=args.model,
                     **log_reading(args))
    print_warnings(found)  # as `ikf run` prints them
    tuned = found.fit
    atomic_write_text(args.output, json.dumps(tuned.to_json(), indent=2) + "\n")
    drift = tuned.drift_q_per_s is not None
    print(table(["", "q0 m^2", "q1", "R scale", "drive lag s"] + (["drift Q /s"] if drift else []) + ["-log L"],
                [["tuned", f"{tuned.q0_m2:.3e}", f"{tuned.q1:.3g}", f"{tuned.r_scale:.3g}", f"{tuned.drive_lag_s:.2f}"]
                 + ([f"{tuned.drift_q_per_s:.3g}"] if drift else []) + [f"{tuned.neg_log_likelihood:.1f}"],
                 ["default", "", "3", "1", "0"] + ([f"{DRIFT_PRIORS[args.model][0]:.3g}"] if drift else [])
                 + [f"{tuned.default_neg_log_likelihood:.1f}"]]))
    print(f"error model {tuned.error_model}")
    print(f"{tuned.readings} readings in the likelihood; wrote {args.output}")
    return 0


def tune_fused_command(args) -> int:
    """``ikf tune LOG --sensor ...``: Q, each sensor's R scale and its lag."""
    from ikf import api
    from ikf.cli.fusion import refuse_one_sensor_options, run_sensors
    from ikf.io import atomic_write_text, check_outputs

    refuse_one_sensor_options(args)
    sensors = run_sensors(args)
    check_outputs({"-o": args.output}, [args.log, *(s.model for s in sensors)])
    # The log read and checked as `ikf run --sensor` reads and checks it (api.tune_fused: the same code).
    found = api.tune_fused(args.log, sensors, time=args.time, velocity=args.velocity, truth=args.truth,
                           truth_unit=args.truth_unit, time_unit=args.time_unit, x0_m=args.x0, gate=args.gate,
                           error_model=args.model,
                           velocity_scale=args.velocity_scale, check_units=not args.trust_units)
    print_warnings(found)  # as `ikf run` prints them
    tuned = found.fit
    atomic_write_text(args.output, json.dumps(tuned.to_json(), indent=2) + "\n")
    print(f"Q = q0 + q1 (v dt)^2: q0 {tuned.q0_m2:.3e} m^2, q1 {tuned.q1:.3g}; drive lag {tuned.drive_lag_s:.2f} s")
    print(table(["sensor", "R scale", "lag s"],
                [[name, f"{tuned.r_scale[name]:.3g}", f"{tuned.lag_s[name]:.2f}"] for name in tuned.r_scale]))
    print(f"-log L {tuned.neg_log_likelihood:.1f} (defaults {tuned.default_neg_log_likelihood:.1f}) over "
          f"{tuned.readings} readings; wrote {args.output}")
    return 0
