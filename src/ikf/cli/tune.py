"""``ikf tune``: fit the process noise ``q0 + q1 (v dt)^2`` and a scale on R to a log."""

from __future__ import annotations

import json

from ikf.cli.study import add_log_options, load_model, read_run_log
from ikf.text import table


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "tune", help="fit Q = q0 + q1 (v dt)^2 and an R scale to a log by its innovation likelihood",
        description="Fit the speed-dependent process noise Q = q0 + q1 (v dt)^2 and a scale on every "
                    "bin's R by maximising the innovation likelihood of the proposed filter on the log "
                    "(no truth needed); `ikf run --tuned T.json` uses the result.")
    add_log_options(p)
    p.add_argument("-o", "--output", default="tuned.json", metavar="T.json",
                   help="where to write the fit (default tuned.json)")
    p.set_defaults(handler=tune_command)


def tune_command(args) -> int:
    from ikf.estimation.tuning import tune
    from ikf.io import atomic_write_text, check_outputs

    check_outputs({"-o": args.output}, [args.log, args.table])
    sensor, noise, _ = load_model(args.table)
    log = read_run_log(args)
    tuned = tune(log, sensor, noise, x0_m=args.x0, gate=args.gate)
    atomic_write_text(args.output, json.dumps(tuned.to_json(), indent=2) + "\n")
    print(table(["", "q0 m^2", "q1", "R scale", "-log L"],
                [["tuned", f"{tuned.q0_m2:.3e}", f"{tuned.q1:.3g}", f"{tuned.r_scale:.3g}", f"{tuned.neg_log_likelihood:.1f}"],
                 ["default", "", "", "1", f"{tuned.default_neg_log_likelihood:.1f}"]]))
    print(f"{tuned.readings} readings in the likelihood; wrote {args.output}")
    return 0
