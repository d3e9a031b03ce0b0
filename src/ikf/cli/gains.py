"""``ikf gains``: the steady-state gain analysis per voltage bin (CasADi)."""

from __future__ import annotations

import argparse

from ikf.cli.study import add_model_option, load_model
from ikf.text import NUMBER, cm, table

MODEL_CHOICES = ("random-walk", "drift", "bias", "scale")
#: run's and tune's names for the same error models: their ``bias`` is this command's ``drift``.
MODEL_ALIASES = {"bias": "drift"}


def _number(text: str) -> float:
    """Any number, written as data files write them (not ``1_0``), or ``nan``/``inf``: the range
    checks are the analysis's, so the message names the quantity."""
    word = text.strip()
    if NUMBER.fullmatch(word) is None and word.lower() not in ("nan", "inf", "+inf", "-inf"):
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r:.40}")
    return float(word)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "gains", help="steady-state Kalman gain, covariance and settling per voltage bin",
        description="Solve the indirect Kalman filter's Riccati equation for each voltage bin's R "
                    "(closed form for the paper's random-walk error model, scipy's DARE solver for "
                    "the two-state drift model) and show per bin the steady covariance, gain, pole, "
                    "time constant, settling steps, sensitivities (implicit function theorem with "
                    "CasADi's partial derivatives) and the conventional filter's constant-R gain beside "
                    "it. Variances in m^2; sigma_L in cm. Parameters whose steady state double "
                    "precision cannot resolve (time constant over 1e9 steps, or a gain within 1e-9 "
                    "of 1) are refused with the reason.")
    add_model_option(p)
    p.add_argument("--q", type=_number, metavar="Q",
                   help="position-error process noise per step, m^2 (default: the study's, from the "
                        "odometry model on the paper's scenario at --dt)")
    p.add_argument("--model", choices=MODEL_CHOICES, default="random-walk",
                   help="error model: the paper's scalar random walk (default) or drift (position error + "
                        "odometry velocity bias; `bias` as ikf run and tune call it); `scale` has no single "
                        "steady state and is refused")
    p.add_argument("--dt", type=_number, default=0.01, metavar="T", help="sampling time, s (default 0.01)")
    p.add_argument("--q-bias", type=_number, metavar="QB",
                   help="drift model: bias random-walk variance per step, (m/s)^2 "
                        "(default 1e-6 (m/s)^2/s * dt = 1e-8 at 100 Hz)")
    p.add_argument("--r", type=_number, metavar="R",
                   help="the conventional filter's constant R, m^2 (default: pooled variance of the table)")
    p.add_argument("--sensor", action="append", metavar="NAME=MODEL.json",
                   help="a sensor of a fused filter (repeatable): the steady state per distance span with every "
                        "sensor that observes there")
    p.add_argument("--json", action="store_true", help="print the table as one JSON object")
    p.add_argument("-o", "--output", metavar="GAINS.csv", help="write one row per bin to this CSV")
    p.set_defaults(handler=gains_command)


def fused_gains_command(args) -> int:
    """``ikf gains --sensor NAME=MODEL.json ...``: the fused filter's steady state per distance span."""
    from ikf import api
    from ikf.cli.fusion import sensor_spec
    from ikf.core.errors import InputValueError
    from ikf.estimation import fusion
    from ikf.io import json_text, write_columns

    if args.table is not None or args.model != "random-walk" or args.r is not None:
        raise InputValueError("--sensor takes each sensor's model itself; --table, --model drift (bias) and --r go with "
                              "the one-sensor analysis")
    specs = []
    for text in args.sensor:
        try:
            specs.append(sensor_spec(text))
        except argparse.ArgumentTypeError as exc:
            raise InputValueError(f"--sensor: {exc}") from None
    channels = fusion.check_channels(fusion.SensorChannel(name, *api.load_model(path)[:2]) for name, path in specs)
    if args.q is None:
        q, q_source = api.default_gain_q(api.load_model(None), args.dt)
    else:
        q, q_source = args.q, "given"
    gains = fusion.span_gains(channels, q)
    names = [c.name for c in channels]
    if args.output:
        columns = {"from_m": [g.from_m for g in gains], "to_m": [g.to_m for g in gains]}
        for n in names:
            columns[f"r_{n}_m2"] = [g.r_m2.get(n, float("nan")) for g in gains]
            columns[f"gain_{n}"] = [g.sensor_gain.get(n, 0.0) for g in gains]
        for key in ("r_combined_m2", "p_prior_m2", "p_post_m2", "gain"):
            columns[key] = [getattr(g, key) for g in gains]
        import numpy as np

        write_columns(args.output, {k: np.asarray(v, dtype=float) for k, v in columns.items()})
    if args.json:
        print(json_text({"q_m2": q, "q_source": q_source, "dt_s": args.dt, "sensors": names,
                         "spans": [g.to_json() for g in gains]}))
        return 0
    print(f"Q {q:.3e} m^2 per step ({q_source}); dt {args.dt:g} s; random-walk error model")
    rows = [[f"{g.from_m:.2f}-{g.to_m:.2f}", *(cm(g.r_m2[n] ** 0.5, 2) if n in g.r_m2 else "-" for n in names),
             cm(g.r_combined_m2 ** 0.5, 3), cm(g.p_post_m2 ** 0.5, 3), f"{g.gain:.4f}",
             *(f"{g.sensor_gain[n]:.4f}" if n in g.sensor_gain else "-" for n in names)] for g in gains]
    print(table(["span m", *(f"sigma {n} cm" for n in names), "sigma fused cm", "sigma P+ cm", "K",
                 *(f"K {n}" for n in names)], rows))
    print("sigma: each sensor's R at the span's middle (its bin's), '-' where it does not observe; fused: "
          "1/sum(1/R); K n: each sensor's share of the gain, P+/R_n")
    if args.output:
        print(f"wrote {args.output}")
    return 0


def _e(x: float) -> str:
    return f"{x:.3e}"


def _defaults_note(args, q: float) -> str:
    """What an out-of-range message should add about parameters the user did not give."""
    notes = []
    if args.q is None:
        notes.append(f"Q = {q:.4g} m^2 is the odometry model's error growth per step of dt = {args.dt:g} s "
                     "(set it with --q)")
    if args.model == "drift" and args.q_bias is None:
        notes.append("Q_b is the default 1e-6 (m/s)^2/s * dt (set it with --q-bias)")
    return f" ({'; '.join(notes)})" if notes else ""


def _error_model(name: str) -> str:
    """The analysed error model for ``--model NAME`` (run's ``bias`` is ``drift``; ``scale`` is refused)."""
    from ikf.core.errors import InputValueError

    if name == "scale":
        raise InputValueError("--model scale: its drift state enters the position error as v dt s, so the steady "
                              "state changes with the velocity and there is no one gain to analyse; --model bias "
                              "(drift) is the same filter with a velocity bias instead")
    return MODEL_ALIASES.get(name, name)


def gains_command(args) -> int:
    from ikf import api

    args.model = _error_model(args.model)
    if args.sensor:
        return fused_gains_command(args)
    from ikf.estimation.steady_state import OutOfRange, switching_transients
    from ikf.io import check_outputs, json_text, write_columns

    check_outputs({"-o": args.output}, [args.table])
    model = load_model(args.table)
    if args.q is None:
        q, q_source = api.default_gain_q(model, args.dt) if args.q_bias is None or args.model == "drift" \
            else (None, None)
    else:
        q, q_source = args.q, "given"
    try:
        gt = api.gain_table(model, q_m2=q, error_model=args.model, dt_s=args.dt, q_bias=args.q_bias, r_m2=args.r)
    except OutOfRange as exc:
        raise OutOfRange(f"{exc}{_defaults_note(args, q)}") from None
    sensor, noise = model.sensor, model.table
    if args.output:
        write_columns(args.output, gt.csv_columns())
    if args.json:
        out = gt.to_json()
        out["q_source"] = q_source
        print(json_text(out))
        return 0
    print(f"sensor:      {sensor.name}")
    print(f"noise table: {noise.n_bins} bins over {noise.edges_v[0]:.2f}-{noise.edges_v[-1]:.2f} V; {noise.source}")
    model_text = "random walk e(k+1) = e(k) + w" if gt.model == "random-walk" else \
        f"drift e(k+1) = e(k) + dt b(k) + w, b(k+1) = b(k) + w_b, Q_b = {gt.q_bias:.3e} (m/s)^2"
    print(f"model:       {model_text}; DARE by {gt.method}")
    print(f"Q            {gt.q:.3e} m^2 per step ({q_source}); dt {gt.dt:g} s")
    print(f"conventional R {gt.r_conventional:.3e} m^2 for every bin"
          f"{' (pooled variance of the table)' if args.r is None else ''}")
    print()
    rows = []
    for b in gt.bins:
        rows.append([str(b.index), f"{b.v_low:.3f}-{b.v_high:.3f}", f"{1000 * b.sigma_v:.1f}", cm(b.sigma_l, 2),
                     _e(b.r), _e(b.p_prior), _e(b.p_post), f"{b.gain:.4f}", f"{b.pole:.4f}",
                     f"{b.tau_steps:.0f} / {b.tau_s:.2f}", f"{b.settle_steps_5pct} / {b.settle_steps_1pct}",
                     f"{b.enbw_hz:.2f}", f"{b.dgain_dr:.3g}", f"{b.dgain_dq:.3g}", f"{100 * b.dgain_std10_rel:+.1f}",
                     f"{b.gain_conventional:.4f}", f"{100 * b.gain_conventional_error:+.0f}",
                     f"{b.nees_conventional:.2f}"])
    print(table(["bin", "volts", "sigma_V mV", "sigma_L cm", "R m^2", "P- m^2", "P+ m^2", "K", "pole",
                 "tau steps / s", "settle 5%/1%", "ENBW Hz", "dK/dR", "dK/dQ", "dK std+10% %",
                 "K conv", "K conv err %", "NEES conv"], rows))
    print("K, P: position-error components; pole: spectral radius of (I - K H) F; settle: steps of the slowest "
          "mode to 5 % / 1 %;")
    print("dK std+10%: first-order change of K if the bin's std were 10 % larger; K conv err: the constant-R gain "
          "against this bin's optimal one;")
    print("NEES conv: the conventional filter's actual steady error variance over the one it claims, in this bin "
          "(> 1 over-confident).")
    transients = switching_transients(gt)
    print()
    print("Switching transients: steps for the covariance to come within 1 % of bin j's steady state, "
          "starting from bin i's")
    print(table(["from \\ to"] + [str(j) for j in range(gt.n_bins)],
                [[str(i)] + [str(int(x)) for x in row] for i, row in enumerate(transients)]))
    if args.output:
        print(f"wrote {args.output}")
    return 0
