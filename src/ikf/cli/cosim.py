"""``ikf fmu build`` and ``ikf cosim``: FMUs and co-simulation (logic in :mod:`cosim`)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from ikf.cli.study import (add_max_hours_option, add_model_option, finite_float, fmu_seed_int, load_model,
                            notice, positive_float)
from ikf.text import cm, table

FMU_KINDS = ("estimator", "sensor", "odometry", "rig", "cart_c")


def register(subparsers) -> None:
    fmu = subparsers.add_parser(
        "fmu", help=f"build FMI 2.0 co-simulation FMUs ({', '.join(FMU_KINDS)})",
        description="Build the toolkit's models as FMI 2.0 co-simulation FMUs.")
    sub = fmu.add_subparsers(dest="fmu_command", metavar="SUBCOMMAND")
    b = sub.add_parser("build", help="build one FMU",
                       description="Build the estimator, the IR sensor, the odometry or the rig (rail cart) "
                                   "as an FMU; cart_c is the same cart in C, compiled with the system compiler.")
    b.add_argument("kind", choices=FMU_KINDS)
    add_model_option(b)
    b.add_argument("-o", "--output", metavar="FILE.fmu", help="where to write it (default KIND.fmu)")
    b.set_defaults(handler=fmu_build_command)
    # Bound now: `p` is the cosim parser by the time a handler runs.
    fmu.set_defaults(handler=lambda args, parser=fmu: (parser.print_help(sys.stderr), 2)[1])

    p = subparsers.add_parser(
        "cosim", help="co-simulate FMUs: a system file, or the estimator around a plant FMU",
        description="Run a co-simulation described by SYSTEM.toml, or (with --plant) wire the IR sensor, "
                    "odometry and estimator FMUs around any plant FMU with a position output "
                    "(distance = offset + scale * position).")
    p.add_argument("system", nargs="?", metavar="SYSTEM.toml", help="system description (TOML or JSON)")
    p.add_argument("--plant", metavar="PLANT.fmu", help="quick form: the plant FMU")
    p.add_argument("--position", metavar="VAR", help="quick form: the plant's position output, m")
    p.add_argument("--velocity", metavar="VAR",
                   help="quick form: the plant's velocity output, m/s (default: the position's finite difference)")
    p.add_argument("--offset", type=finite_float, default=0.0, metavar="M", help="quick form: sensor offset, m (default 0)")
    p.add_argument("--scale", type=finite_float, default=1.0, metavar="S",
                   help="quick form: sign/scale from position to distance (default 1)")
    p.add_argument("--stop", type=positive_float, metavar="T", help="quick form: stop time, s (default: the plant's)")
    p.add_argument("--step", type=positive_float, metavar="H", help="quick form: step, s (default: the plant's or 0.01)")
    p.add_argument("--seed", type=fmu_seed_int, default=0, metavar="S",
                   help="quick form: noise seed (default 0, at most 2^31-1: an FMI Integer)")
    add_model_option(p)
    p.add_argument("--ssp", metavar="OUT.ssp", help="also export the system as an SSP file")
    p.add_argument("-o", "--output", metavar="OUT.csv", help="write every recorded variable to this CSV")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    add_max_hours_option(p, "run (before it starts if even the fastest master step could not finish in time)")
    p.set_defaults(handler=cosim_command)


def fmu_build_command(args) -> int:
    from ikf import api
    from ikf.cosim.build import fmu_identity
    from ikf.io import check_outputs
    from fmpy.validation import validate_fmu

    output = args.output or f"{args.kind}.fmu"
    check_outputs({"-o": output}, [args.table])
    model = load_model(args.table)
    path = api.build_fmu(args.kind, output, model)
    identity = fmu_identity(path)
    problems = validate_fmu(str(path))
    print(f"wrote {path}: {identity['model_name']} (FMI {identity['fmi_version']} co-simulation, "
          f"guid {identity['guid']}); fmpy validate: {'ok' if not problems else '; '.join(problems)}")
    return 0 if not problems else 2


def cosim_command(args) -> int:
    from ikf import api
    from ikf.cosim.setups import quick_system
    from ikf.cosim.system import load_system
    from ikf.core.errors import CosimError
    from ikf.io import check_outputs, json_text, scratch_folder

    outputs = {"-o": args.output, "--ssp": args.ssp}
    check_outputs(outputs, [args.system, args.plant, args.table])
    # Working files (the quick form's FMUs, the unpacked FMUs) go beside the output, else
    # into the cache folder: never into the system's temporary folder.
    beside = args.output or args.ssp
    with scratch_folder(None if beside is None else Path(beside).parent, "ikf_quick_") as workdir:
        if args.plant is not None:
            if args.system is not None:
                raise CosimError("give either SYSTEM.toml or --plant, not both")
            if args.position is None:
                raise CosimError("--plant needs --position VAR (the plant's position output)")
            sensor, noise, _ = load_model(args.table)
            system = quick_system(args.plant, args.position, workdir, velocity=args.velocity, offset=args.offset,
                                  scale=args.scale, stop=args.stop, step=args.step, seed=args.seed,
                                  table=noise, sensor=sensor)
        elif args.system is not None:
            system = load_system(args.system)
        else:
            raise CosimError("give a system description SYSTEM.toml, or --plant PLANT.fmu --position VAR")
        check_outputs(outputs, [spec.path for spec in system.fmus])
        if args.ssp:
            from ikf.cosim.ssp import export_ssp

            export_ssp(system, args.ssp)
        # Streamed: the rows go to the file as they are made, nothing grows with the steps.
        result = api.run_system(system, output=args.output, record=False, workdir=workdir,
                                max_wall_s=args.max_hours * 3600.0,
                                notice=notice("cosim"))
    if result.metrics is not None:  # after writing: the recorded values show where it went wrong
        for name, metrics in result.metrics.items():
            if not math.isfinite(float(metrics.rmse_m)):
                raise CosimError(f"{name}: the estimate is not finite, so it has no error figures"
                                 + (f"; the recorded values are in {args.output}" if args.output else ""))
    if args.json:
        print(json_text(result.to_json()))
    else:
        print(f"{system.name}: {len(system.fmus)} FMUs, {len(system.connections)} connections, "
              f"{result.points} communication points of {system.step_s:g} s to {result.end_s:g} s; "
              f"{result.real_time_factor:.1f}x real time")
        if result.metrics is not None:
            rows = [[name.replace("_", " "), cm(float(m.mean_error_m), sign=True), cm(float(m.mean_abs_error_m)),
                     cm(float(m.rmse_m)), cm(float(m.max_abs_error_m)), f"{100 * float(m.missed_fraction):.1f} %"]
                    for name, m in result.metrics.items()]
            print(f"error = estimate - {system.truth}, cm")
            print(table(["filter", "mean error", "mean |error|", "RMSE", "max |error|", "missed"], rows))
    if args.ssp:
        print(f"wrote {args.ssp}", file=sys.stderr if args.json else sys.stdout)
    if args.output:
        print(f"wrote {args.output}", file=sys.stderr if args.json else sys.stdout)
    return 0
