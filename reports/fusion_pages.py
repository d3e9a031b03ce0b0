"""Section 10 of the report: several range sensors in one filter, on the simulated course.

Lays out :class:`~ikf.reports.content.FusedCourse` (from :mod:`ikf.estimation.fusion` and
:func:`ikf.estimation.tuning.tune_fused`): the fused filters against each other, each
sensor alone and dead reckoning; which sensor gave the information where; run 0 as a
figure; the steady-state gain per span; and the lags the log itself reveals.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

from ikf.core.kalman import DEFAULT_GATE, FOLDBACK, GATED, OFF_BRANCH, USED
from ikf.text import cm, with_interval
from ikf.reports.content import FUSED_RUNS
from ikf.reports.figures import COLORS, PAD
from ikf.reports.layout import Drawer, PageWriter, Rect
from ikf.reports.tables import TableRows, verdict

#: The fused study's filters in table order: name -> label (each sensor alone follows the oracle).
FUSED_LABELS = {"proposed": "fused proposed", "conventional": "fused conventional",
                "best_constant": "best constant R per sensor", "oracle": "fused oracle"}
#: One colour per sensor, in the order of the sensor set.
SENSOR_COLORS = ("#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf")
#: Screening codes that count as a rejection (the gate, fold-back, off the branch).
REJECTED = (GATED, FOLDBACK, OFF_BRANCH)
#: Room below the figure's axes for its legend, inches.
LEGEND_IN = 0.55


def filter_label(name: str) -> str:
    """A fused study's filter as the tables name it."""
    if name.startswith("alone:"):
        return f"{name[6:]} alone"
    return FUSED_LABELS.get(name, name.replace("_", " "))


def filter_order(result) -> list[str]:
    """The study's filters: the fused ones, each sensor alone, dead reckoning."""
    first = [name for name in FUSED_LABELS if name in result.filters]
    alone = [name for name in result.filters if name.startswith("alone:")]
    return first + alone + [name for name in result.filters if name not in first and name not in alone]


def filter_rows(result) -> TableRows:
    """RMSE and largest error per filter with 95 % CIs, and the fused proposed filter minus each, paired, cm."""
    rows = []
    for name in filter_order(result):
        s = result.filters[name]
        if name == "proposed":
            paired, said = "-", ""
        else:
            d = result.paired_difference("rmse_m", "proposed", name)
            paired, said = with_interval(d, sign=True), verdict(d)
        rows.append([filter_label(name), with_interval(s.interval("rmse_m")),
                     with_interval(s.interval("max_abs_error_m")), paired, said])
    return TableRows(["filter", "RMSE cm", "max |error| cm", "proposed - this, RMSE cm", "proposed is"], rows)


def contribution_rows(result) -> TableRows:
    """Per span of the fused proposed estimate: steps, and each sensor's share of the information and rejections.

    A sensor with no reading there shows "-"; its rejections are the share of the
    readings it gave there that the gate, fold-back or the branch rejected.
    """
    spans = result.estimates["proposed"].contributions()["spans"]
    names = [c.name for c in result.channels]
    rows = []
    for span in spans:
        cells = [f"{100 * span['from_m']:.0f}-{100 * span['to_m']:.0f}", f"{span['steps']:,}"]
        for name in names:
            s = span["sensors"][name]
            seen = s["used"] + s["rejected"]
            cells += ([f"{100 * s['information_share']:.1f}", f"{s['rejected']:,} ({100 * s['rejected'] / seen:.0f} %)"]
                      if seen else ["-", "-"])
        rows.append(cells)
    headers = ["span cm", "steps"]
    for name in names:
        headers += [f"{name}\nshare %", f"{name}\nrejected"]
    return TableRows(headers, rows)


def gain_rows(gains, names) -> TableRows:
    """Steady state per span: the combined R (as std), posterior std, total gain and each sensor's gain."""
    rows = []
    for g in gains:
        rows.append([f"{100 * g.from_m:.0f}-{100 * g.to_m:.0f}", cm(math.sqrt(g.r_combined_m2)),
                     cm(math.sqrt(g.p_post_m2)), f"{g.gain:.4f}"]
                    + [f"{g.sensor_gain[n]:.3g}" if n in g.sensor_gain else "-" for n in names])
    return TableRows(["span cm", "sqrt R combined cm", "sqrt P+ cm", "gain K"] + [f"K {n}" for n in names], rows)


def sensor_rows(course) -> TableRows:
    """The sensor set: kind, valid span, lag simulated and given, pooled and best constant R (as std, cm), counts."""
    from ikf.core.noise import pooled_r

    result = course.result
    counts = result.estimates["proposed"].counts()
    kinds = {name: kind for name, kind, _ in course.sensor_set}
    rows = []
    for c in result.channels:
        lo, hi = c.sensor.distance_span_m
        n = counts[c.name]
        rows.append([c.name, kinds[c.name], f"{100 * lo:.0f}-{100 * hi:.0f}",
                     f"{course.lags.true_lag_s[c.name]:g}", f"{c.lag_s:g}", cm(math.sqrt(pooled_r(c.sensor, c.table))),
                     cm(math.sqrt(result.best_constant_r_m2[c.name])),
                     f"{n['used'] / course.runs:,.0f}",
                     f"{sum(n[k] for k in ('gated', 'foldback_resolved', 'off_branch_outliers')) / course.runs:,.0f}",
                     "-" if n["mean_nis"] is None else f"{n['mean_nis']:.2f}"])
    return TableRows(["sensor", "kind", "valid cm", "lag s", "lag given s", "pooled sqrt R cm", "best sqrt R cm",
                      "used / run", "rejected / run", "mean NIS"], rows)


def course_run(trace, names) -> Drawer:
    """Figure: run 0 with every sensor's readings (rejected ones marked), truth, dead reckoning, the fused estimate."""
    time = trace.time_s
    top_cm = 100 * float(np.nanmax(trace.truth_m)) + 40

    def draw(fig: Figure, rect: Rect) -> None:
        gs = rect.inset(**dict(PAD, top_in=0.25, bottom_in=LEGEND_IN + 0.42)).gridspec(
            fig, 2, 1, hspace=0.42, height_ratios=[1.6, 1.0])
        ax, err = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
        for s, name in enumerate(names):
            color = SENSOR_COLORS[s % len(SENSOR_COLORS)]
            reading = 100 * trace.reading_m[:, s]
            status = trace.status[:, s]
            has = np.isfinite(reading)
            rejected = has & np.isin(status, REJECTED)
            used = has & (status == USED)
            idle = has & ~rejected & ~used
            ax.plot(time[idle], reading[idle], ".", ms=1.0, color=color, alpha=0.15, zorder=1)
            ax.plot(time[used], reading[used], ".", ms=1.4, color=color, label=f"{name} reading, used", zorder=2)
            ax.plot(time[rejected], reading[rejected], "x", ms=3.0, mew=0.6, color=color,
                    label=f"{name} reading, rejected", zorder=4)
        ax.plot(time, 100 * trace.truth_m, color=COLORS["truth"], lw=1.2, label="true position", zorder=3)
        ax.plot(time, 100 * trace.dead_reckoning_m, color=COLORS["dead_reckoning"], lw=0.9, ls="--",
                label="dead reckoning", zorder=3)
        ax.plot(time, 100 * trace.estimate_m, color=COLORS["proposed"], lw=0.9, label="fused proposed", zorder=3)
        ax.set_ylim(0, top_cm)
        ax.set_xlim(time[0], time[-1])
        ax.set_ylabel("distance / cm")
        ax.set_title("run 0: each sensor's readings inverted on its valid branch (x: rejected; faint: not asked)")
        sigma = 100 * trace.sigma_m
        e = 100 * (trace.estimate_m - trace.truth_m)
        err.fill_between(time, e - 2 * sigma, e + 2 * sigma, color=COLORS["proposed"], alpha=0.25, lw=0,
                         label="fused proposed ±2σ (its own)")
        err.plot(time, e, color=COLORS["proposed"], lw=0.8, label="fused proposed")
        err.plot(time, 100 * (trace.dead_reckoning_m - trace.truth_m), color=COLORS["dead_reckoning"], lw=0.9,
                 ls="--", label="dead reckoning")
        limit = 1.4 * max(float(np.max(np.abs(e))), float(np.max(2 * sigma)))
        err.axhline(0.0, color="0.3", lw=0.5)
        err.set_ylim(-limit, limit)
        err.set_xlim(time[0], time[-1])
        err.set_xlabel("time / s")
        err.set_ylabel("error / cm")
        err.set_title("estimate - truth (dead reckoning leaves the axis)")
        err.legend(loc="upper left", ncol=3, fontsize=6.3, frameon=True)
        handles, labels = ax.get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=6.3, frameon=True,
                   bbox_to_anchor=(rect.left + rect.width / 2, rect.bottom), bbox_transform=fig.transFigure)

    return draw


def _intro(course) -> str:
    result, runs = course.result, course.runs
    log = result.log
    dt = float(log.time_s[1] - log.time_s[0])
    kinds = {name: kind for name, kind, _ in course.sensor_set}
    sensors = ", ".join(f"{c.name} ({kinds[c.name]}"
                        + (f", lagging {course.lags.true_lag_s[c.name]:g} s" if course.lags.true_lag_s[c.name] else "")
                        + ")" for c in result.channels)
    return (f"A robot driven to and from a wall between {100 * float(np.min(log.x_ref_m)):.0f} and "
            f"{100 * float(np.max(log.x_ref_m)):.0f} cm ({log.n_steps:,} steps of {1000 * dt:.0f} ms, "
            f"{log.n_steps * dt:.0f} s per run) with {len(result.channels)} range sensors looking at it: {sensors}. "
            "Each sensor is simulated with its own true curve, fold-back, noise floor, spikes and quantisation, "
            "readings missing at random; each filter's model comes from a simulated calibration sweep of that "
            f"sensor with `ikf calibrate`'s defaults. The odometry is the commanded velocity, which the drive follows "
            f"with a first-order lag of {course.lags.true_drive_lag_s:g} s at a speed scale drawn per run. "
            f"{runs} Monte Carlo runs (this report's --seeds, at most {FUSED_RUNS}) with root seed "
            f"{course.seed}, exactly as `ikf simulate --sensor default --seeds {runs} --seed {course.seed}`. "
            "The fused filter updates with every sensor that observes at a step, one reading after the other, each "
            f"with its own R rule, its own gate ({DEFAULT_GATE:g}) and its own acceptance by prediction; a sensor "
            "that lags is compared with the dead-reckoned position that far back. Fused proposed: each sensor's R "
            "by the bin the filter predicts; fused conventional: one constant R per sensor, its pooled variance; "
            "best constant R per sensor: searched on these runs (coordinate descent on a log grid); oracle: each "
            "reading's true R; each sensor alone: the proposed filter with that sensor only. Every filter starts "
            f"at the true position; Q = the speed-dependent default (median {result.q_m2:.3e} m^2 per step).")


def _verdict(result) -> str:
    f = result.filters
    rmse = {name: f[name].interval("rmse_m").mean for name in f}
    alone = {name: value for name, value in rmse.items() if name.startswith("alone:")}
    best_alone = min(alone, key=alone.get)
    beaten = [name for name in f
              if name != "proposed" and result.paired_difference("rmse_m", "proposed", name).high < 0]
    not_beaten = [filter_label(name) for name in f if name != "proposed" and name not in beaten]
    text = (f"The fused proposed filter reaches an RMSE of {with_interval(f['proposed'].interval('rmse_m'))} cm; the "
            f"best single sensor, {best_alone[6:]}, alone {with_interval(f[best_alone].interval('rmse_m'))} cm, dead "
            f"reckoning {with_interval(f['dead_reckoning'].interval('rmse_m'))} cm. Paired over the same runs it is "
            f"significantly better than {len(beaten)} of the {len(f) - 1} other filters"
            + (f"; not significantly better than: {', '.join(not_beaten)}" if not_beaten else "")
            + f". Its RMSE is {abs(100 * (rmse['proposed'] / rmse['oracle'] - 1)):.1f} % "
            f"{'below' if rmse['proposed'] < rmse['oracle'] else 'above'} the oracle's "
            f"({'within' if rmse['proposed'] <= 1.1 * rmse['oracle'] else 'outside'} 10 % of it).")
    return text


def _tuned_intro(course) -> str:
    from ikf.core.noise import pooled_r

    result, fit = course.result, course.tuned.tuned
    rmse = {name: result.filters[name].interval("rmse_m").mean for name in ("proposed", "oracle")}
    factors = ", ".join(f"{c.name} {result.best_constant_r_m2[c.name] / pooled_r(c.sensor, c.table):.2g}"
                        for c in result.channels)
    oracle = (f"{100 * rmse['oracle']:.2f} cm, "
              + (f"{100 * (1 - rmse['oracle'] / rmse['proposed']):.1f} % below" if rmse["oracle"] < rmse["proposed"]
                 else f"{100 * (rmse['oracle'] / rmse['proposed'] - 1):.1f} % above"))
    lags = ", ".join(f"{name} {lag:.2f} s" for name, lag in fit.lag_s.items())
    scales = ", ".join(f"{name} {scale:.2f}" for name, scale in fit.r_scale.items())
    return ("What limits the filters of the first table is their process model: the drive's lag is not modelled and Q is the "
            "untuned default, so the error is mostly the dead reckoning's mismatch, which no R can mend. The "
            f"oracle, with each reading's true R, reaches {oracle} the fused proposed filter's "
            f"{100 * rmse['proposed']:.2f} cm; the best constant R per sensor, searched on the truth, is "
            f"{factors} times each sensor's pooled R: it makes up for the wrong Q by scaling R, tuning the Q/R "
            "ratio on the very runs it is scored on. As a user runs it: `ikf tune --sensor ...` fits, from the "
            "log alone (the innovation likelihood; here one fit over the runs, every lag starting at 0), a drive "
            f"lag of {fit.drive_lag_s:.2f} s (simulated {course.lags.true_drive_lag_s:g} s, a first-order lag "
            f"discretised otherwise), sensor lags {lags}, q0 {fit.q0_m2:.2e} m^2, q1 {fit.q1:.3g} and R scales "
            f"{scales}; then every filter below, the best constant R per sensor too (still searched on the "
            "truth), runs with that same process model.")


def _contribution_text(course) -> str:
    spans = course.result.estimates["proposed"].contributions()["spans"]
    names = [c.name for c in course.result.channels]
    runs = []  # consecutive spans led by the same sensor: [sensor, first span, last span, shares]
    for span in spans:
        shares = {n: span["sensors"][n]["information_share"] for n in names}
        top = max(shares, key=shares.get)
        if runs and runs[-1][0] == top:
            runs[-1][2:] = [span, runs[-1][3] + [shares[top]]]
        else:
            runs.append([top, span, span, [shares[top]]])
    useless = [n for n in names if max(span["sensors"][n]["information_share"] for span in spans) < 0.05]
    parts = [f"{top} from {100 * first['from_m']:.0f} to {100 * last['to_m']:.0f} cm ("
             + (f"{100 * shares[0]:.0f} %" if len(shares) == 1
                else f"{100 * min(shares):.0f}-{100 * max(shares):.0f} %")
             + " of the information)" for top, first, last, shares in runs]
    text = "The largest share per span: " + "; ".join(parts) + "."
    if useless:
        one = len(useless) == 1
        text += (f" {', '.join(useless)} never give{'s' if one else ''} as much as 5 % of a span's information: "
                 + ("it could be dropped, but need not be, as its noise model down-weights it." if one else
                    "they could be dropped, but need not be, as their noise models down-weight them."))
    return text


def _lag_text(course) -> str:
    lags = course.lags
    fit = lags.fit
    d, t = lags.default.filters, lags.tuned.filters
    lagging = [name for name, lag in lags.true_lag_s.items() if lag]
    found = ", ".join(f"{name}'s {fit.lag_s[name]:.2f} s (simulated {lags.true_lag_s[name]:g} s)" for name in lagging)
    others = max((fit.lag_s[name] for name in fit.lag_s if name not in lagging), default=0.0)
    return (f"Lags from the log alone. `ikf run --sensor ...` without --lag assumes no lag anywhere. On run 0 of the "
            f"course, with no truth, tune_fused (the fit of `ikf tune --sensor ...`, here of the lags only: the "
            "drive's and each sensor's on a grid refined between its points, Q and every R scale left at their "
            f"defaults, to keep the report short) finds a drive lag of {fit.drive_lag_s:.2f} s (simulated "
            f"{lags.true_drive_lag_s:g} s) and the "
            f"{found}; the other sensors' lags at most {others:.2f} s. The innovation likelihood -log L falls from "
            f"{fit.default_neg_log_likelihood:.0f} to {fit.neg_log_likelihood:.0f} over {fit.readings:,} readings. "
            f"Replayed from the default start, the fused proposed filter's RMSE on run 0 falls from "
            f"{cm(d['proposed'].metrics.rmse_m, 2)} cm with every lag 0 to {cm(t['proposed'].metrics.rmse_m, 2)} cm "
            f"with the fitted lags (conventional {cm(d['conventional'].metrics.rmse_m, 2)} -> "
            f"{cm(t['conventional'].metrics.rmse_m, 2)} cm; dead reckoning of the command "
            f"{cm(d['dead_reckoning'].metrics.rmse_m, 2)} cm, of the lagged command "
            f"{cm(t['dead_reckoning'].metrics.rmse_m, 2)} cm). The Monte Carlo study above gives the filters each "
            "sensor's simulated lag but not the drive's.")


def write(writer: PageWriter, content) -> None:
    """Lay out section 10 (the writer is already on the section's first page)."""
    course = content.fusion
    result = course.result
    names = [c.name for c in result.channels]
    writer.paragraph(_intro(course))
    rows = sensor_rows(course)
    writer.table(rows.headers, rows.rows, left_columns=2, caption=
                 "The sensor set: kind, valid branch of its calibrated curve, simulated lag and the lag the filters "
                 "are "
                 "given; its pooled noise and the searched best constant noise as a standard deviation; and how the "
                 f"fused proposed filter screened its readings (mean per run over {course.runs} runs; rejected: by "
                 "the gate, as fold-back or off the branch). Mean NIS: of the used readings.")
    rows = filter_rows(result)
    writer.table(rows.headers, rows.rows,
                 f"The multi-sensor course: error = estimate - truth, cm, mean over {course.runs} Monte Carlo runs "
                 "[95 % confidence interval], and the fused proposed filter's RMSE minus each filter's, paired over "
                 "the same runs (negative: the fused proposed filter is better).")
    writer.paragraph(_verdict(result))
    rows = contribution_rows(result)
    writer.table(rows.headers, rows.rows,
                 "Which sensor is useful where: per span of the fused proposed filter's estimate (steps over all "
                 f"{course.runs} runs), each sensor's share of the information the filter took in (the sum of 1/R "
                 "over its used readings, over all sensors' sum) and its rejected readings (gate, fold-back, off "
                 "the branch; in brackets the share of its readings there). \"-\": the sensor gave no reading there.")
    writer.paragraph(_contribution_text(course))
    writer.figure(4.8, course_run(course.trace, names),
                  "Run 0 of the multi-sensor course. Top: the true position, dead reckoning of the commanded "
                  "velocity, the fused proposed estimate, and every sensor's readings inverted on its valid branch, "
                  "coloured by sensor; x: readings the fused filter rejected; faint: readings it did not ask (the "
                  "predicted position outside that sensor's span, where its inverted reading means nothing). Bottom: "
                  "estimate - truth with the "
                  "filter's own ±2σ band.")
    rows = gain_rows(course.gains, names)
    writer.table(rows.headers, rows.rows,
                 "Steady state per distance span (ikf.estimation.fusion.span_gains): every sensor whose valid branch "
                 "holds the span's middle, with its bin's R there, updates together, so the span is the scalar "
                 f"random walk with R = 1 / sum(1 / R_s) (combined, shown as a std) at the study's median Q "
                 f"({result.q_m2:.3e} m^2 per step); the total gain K and each sensor's share of it, P+ / R_s. "
                 "\"-\": the sensor does not observe there.")
    writer.paragraph(_lag_text(course))
    if course.tuned is not None:
        writer.paragraph(_tuned_intro(course))
        rows = filter_rows(course.tuned)
        writer.table(rows.headers, rows.rows,
                     f"The multi-sensor course as a user runs it (`ikf simulate --sensor default --tune`): the "
                     f"process model fitted on the same {course.runs} runs by `ikf tune` (no truth), every filter "
                     "with it; columns as in the first table of this section.")
        writer.paragraph(_verdict(course.tuned))

