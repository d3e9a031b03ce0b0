"""``ikf example``: example data to try every command on before a rig exists."""

from __future__ import annotations

from ikf.cli.study import seed_int


NEXT = """next, in {folder}:
  ikf calibrate samples.csv --distance enc_m --voltage ir_v -o my-sensor.json
  ikf run experiment.csv --time t --velocity v_odo --voltage ir_v --truth enc_m --table my-sensor.json
  ikf calibrate course-sweep.csv --distance laser_m --voltage ir21 -o ir21.json   (and ir710, us1)
  ikf run course.csv --time t --velocity v_cmd --truth laser_m --x0 1.2 \\
      --sensor ir_near=ir21:ir21.json --sensor ir_far=ir710:ir710.json --sensor sonar=us1:us1.json --lag sonar=0.3"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "example", help="write example logs (a calibration sweep, a robot log, a three-sensor course)",
        description="Write simulated logs as a rig's logger writes them, to try the commands on before a rig "
                    "exists: samples.csv (a GP2Y0A02YK0F calibration sweep: t, enc_m, ir_v), experiment.csv "
                    "(a robot driven by a commanded velocity with a lag and a scale error: t, v_odo, ir_v, "
                    "enc_m), course-sweep.csv (a course rig's calibration track with a GP2Y0A21YK, a "
                    "GP2Y0A710K0F and an ultrasonic ranger: t, laser_m, ir21, ir710, us1) and course.csv "
                    "(the same rig on a course: t, v_cmd, laser_m, ir21, ir710, us1; the ranger lags 0.3 s). "
                    "Fold-back, spikes, ADC steps and missing cells included. The README's commands run on "
                    "them as they are.")
    p.add_argument("-o", "--output", metavar="DIR", default="ikf-example",
                   help="folder to write them into (created; default ikf-example)")
    p.add_argument("--seed", type=seed_int, default=0, metavar="S", help="root seed of the noise (default 0)")
    p.set_defaults(handler=run_example)


def run_example(args) -> int:
    from ikf.estimation.examples import write_examples

    files = write_examples(args.output, args.seed)
    for path in files:
        print(f"wrote {path}")
    print(NEXT.format(folder=args.output))
    return 0
