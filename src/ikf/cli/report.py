"""``ikf report``: the whole study on one sensor model, as a PDF for a design review."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from ikf.cli.study import (add_model_option, add_time_unit_option, add_truth_unit_option, add_trust_units_option,
                           fmu_seed_int, load_model, nonzero_float, positive_int)
from ikf.core.errors import ReportError

DEFAULT_OUTPUT = "ikf-report.pdf"
LOG_COLUMNS = ("time", "velocity", "voltage", "truth")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report", help="the whole study as a PDF report (figures, tables, provenance)",
        description="Run the paper's study on a sensor model (default: the built-in SHARP GP2Y0A02YK0F) "
                    "and write a PDF for a design review: set-up and assumptions, sensor "
                    "characterisation, the Monte Carlo simulation (Table 1 analog), the replay of a "
                    "recorded log (Table 2 analog, with --log), gain analysis, co-simulation and "
                    "provenance. The same inputs and seed give the same bytes.")
    p.add_argument("-o", "--output", default=DEFAULT_OUTPUT, metavar="FILE.pdf",
                   help=f"where to write the report (default {DEFAULT_OUTPUT} in the current folder)")
    add_model_option(p)
    p.add_argument("--log", metavar="LOG.csv", help="a recorded experiment to replay (section 7)")
    p.add_argument("--time", metavar="COL", help="the log's column of sample times, s (or as --time-unit says; "
                                                  "a COL is a name in the header, or its number counting from 1)")
    add_time_unit_option(p)
    p.add_argument("--velocity", metavar="COL", help="the log's column of odometry velocity, m/s")
    p.add_argument("--voltage", metavar="COL", help="the log's column of IR voltage, V")
    p.add_argument("--truth", metavar="COL",
                   help="the log's column of reference position, m (or as --truth-unit says; enables Table 2)")
    add_truth_unit_option(p)
    p.add_argument("--velocity-scale", type=nonzero_float, default=1.0, metavar="S",
                   help="multiply the log's velocity column by S (e.g. -1 for the other direction, 0.01 for cm/s), "
                        "as `ikf run --velocity-scale`")
    p.add_argument("--seeds", type=positive_int, metavar="N",
                   help="Monte Carlo runs (default 200, or 20 with --quick)")
    p.add_argument("--seed", type=fmu_seed_int, default=0, metavar="S",
                   help="root seed (default 0; at most 2^31-1, as it also seeds the co-simulation's FMUs)")
    add_trust_units_option(p)
    p.add_argument("--quick", action="store_true",
                   help="a draft: 20 runs and fewer calibration samples, every section (about a minute of CPU: "
                        "most of it builds the native FMUs and draws the pages)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=report_command)


def log_columns(args) -> dict[str, str] | None:
    """The log's column names by role, or None without ``--log``; checks they come together."""
    given = {role: getattr(args, role) for role in LOG_COLUMNS if getattr(args, role) is not None}
    if args.log is None:
        if given:
            verb = "names a column" if len(given) == 1 else "name columns"
            raise ReportError(f"--{', --'.join(given)} {verb} of a log: give the log with --log LOG.csv")
        return None
    missing = [f"--{role}" for role in LOG_COLUMNS[:3] if role not in given]
    if missing:
        raise ReportError(f"--log needs {', '.join(missing)} to name the log's columns")
    return given


def log_settings(args) -> list[tuple[str, object, object]]:
    """``(option, value, default)`` of the options that say how the log is read besides its columns."""
    return [("--time-unit", args.time_unit, "s"), ("--truth-unit", args.truth_unit, "m"),
            ("--velocity-scale", args.velocity_scale, 1.0)]


def content_command(args, runs: int) -> str:
    """The command line that decides the report's content (no output path, no --quiet)."""
    words = ["ikf", "report", "--seed", str(args.seed), "--seeds", str(runs)]
    if args.quick:
        words.append("--quick")
    if args.table is not None:
        words += ["--table", args.table]
    if args.log is not None:
        words += ["--log", args.log]
        for role in LOG_COLUMNS:
            if getattr(args, role) is not None:
                words += [f"--{role}", getattr(args, role)]
        for option, value, default in log_settings(args):
            if value != default:
                words += [option, f"{value:g}" if isinstance(value, float) else str(value)]
        if args.trust_units:
            words.append("--trust-units")
    return shlex.join(words)


def report_command(args) -> int:
    from ikf import api
    from ikf.io import check_outputs, is_stream
    from ikf.reports.build import TOTAL_STEPS
    from ikf.reports.content import QUICK_RUNS
    from ikf.reports.progress import progress_for

    output = Path(args.output)
    check_outputs({"-o": output}, [args.table, args.log])
    if output.suffix.lower() != ".pdf" and not is_stream(output):  # e.g. -o run.csv: a data file, not a report
        raise ReportError(f"{output}: the report is a PDF; give -o a name ending in .pdf")
    from ikf.cosim.native_build import c_compiler

    c_compiler()  # the co-simulation section builds native FMUs: refuse now, not after minutes of work
    columns = log_columns(args)
    model = load_model(args.table)
    log = None if columns is None else api.read_log(args.log, **columns, check_units=not args.trust_units,
                                                    truth_unit=args.truth_unit, velocity_scale=args.velocity_scale,
                                                    time_unit=args.time_unit)
    for note in () if log is None else log.notes:  # as `ikf run` gives them
        print(f"warning: {note}", file=sys.stderr)
    runs = args.seeds if args.seeds is not None else (QUICK_RUNS if args.quick else 200)
    progress = progress_for(TOTAL_STEPS, args.quiet)
    try:
        api.report(output, model, log=log, log_columns=columns, log_path=args.log, runs=runs, seed=args.seed,
                   quick=args.quick, command=content_command(args, runs), progress=progress,
                   check_units=not args.trust_units)
    finally:
        progress.close()
    print(output)
    return 0
