"""The report's figures: each function returns a drawer ``draw(fig, rect)`` for a page.

All figures are vector graphics with labelled axes and units (SI computed, centimetres
and millivolts shown). A drawer only reads the computed values it is given.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

from ikf.core.kalman import FOLDBACK, GATED, NOT_OBSERVABLE, OFF_BRANCH, USED
from ikf.core.noise import bin_distance_edges, pooled_r
from ikf.estimation.study import Estimate, ReplayResult, StudyResult
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve
from ikf.reports.content import CalibrationDemo, NoiseLevel, RunTrace
from ikf.reports.layout import Drawer, Rect
from ikf.reports.tables import FILTER_LABELS

COLORS = {"truth": "black", "conventional": "#d62728", "proposed": "#1f77b4", "oracle": "#2ca02c",
          "best_constant": "#9467bd", "proposed_by_reading": "#17becf", "dead_reckoning": "0.45", "ir": "0.6",
          "proposed_no_gate": "#17becf", "conventional_no_gate": "#ff9896", "foldback": "#fdd9b5"}
#: Most calibration samples drawn as points (a stride through all of them).
MAX_POINTS = 4000
#: Label margins inside a figure's region, inches.
PAD = dict(left_in=0.62, bottom_in=0.42, right_in=0.12, top_in=0.22)


def first_run(array: np.ndarray) -> np.ndarray:
    """Run 0 of a batch array ``(T, B)``, or the array itself ``(T,)``."""
    return array[:, 0] if array.ndim == 2 else array


def legend(ax, **kwargs) -> None:
    ax.legend(loc=kwargs.pop("loc", "best"), frameon=True, **kwargs)


def sample_stride(n: int, limit: int = MAX_POINTS) -> int:
    """Stride that draws at most ``limit`` of ``n`` points."""
    return max(1, math.ceil(n / limit))


# -- section 3: sensor characterisation ----------------------------------------------
def voltage_distance(sensor: SensorCurve, table: NoiseTable, demo: CalibrationDemo) -> Drawer:
    """The paper's Fig. 2: samples, the sensor's curve, the fitted curve and the bin edges."""

    def draw(fig: Figure, rect: Rect) -> None:
        ax = fig.add_subplot(rect.inset(**dict(PAD, right_in=0.45)).gridspec(fig)[0])
        stride = sample_stride(demo.distance_m.size)
        ax.plot(100 * demo.distance_m[::stride], demo.voltage_v[::stride], ".", ms=1.2, color=COLORS["ir"],
                label=f"calibration samples (every {stride}th of {demo.distance_m.size:,})", rasterized=False)
        l_min, l_max = sensor.distance_span_m
        grid = np.linspace(max(demo.distance_m.min(), 1e-3), l_max, 600)
        ax.plot(100 * grid, sensor.voltage(grid), color=COLORS["truth"], lw=1.1, label="sensor curve (model)")
        fitted = demo.result.sensor
        f_lo, f_hi = fitted.distance_span_m
        fit_grid = np.linspace(f_lo, f_hi, 400)
        ax.plot(100 * fit_grid, fitted.voltage(fit_grid), "--", color=COLORS["proposed"], lw=1.0,
                label="curve fitted by calibrate()")
        for b, edge in enumerate(table.edges_v):
            ax.axhline(edge, color="0.3", lw=0.5, ls=":")
        centres = 0.5 * (table.edges_v[:-1] + table.edges_v[1:])
        for b, v in enumerate(centres):
            ax.text(1.01, v, f"bin {b}", transform=ax.get_yaxis_transform(), fontsize=6.5, va="center",
                    color="0.25", parse_math=False)
        if sensor.foldback_distance_m.size:
            ax.axvspan(100 * demo.distance_m.min(), 100 * l_min, color="0.9", zorder=0,
                       label="fold-back (not inverted)")
        ax.set_xlabel("distance between sensor and reflector L / cm")
        ax.set_ylabel("sensor output voltage V / V")
        ax.set_xlim(100 * demo.distance_m.min(), 100 * l_max)
        legend(ax, loc="upper right")

    return draw


def bin_noise(sensor: SensorCurve, table: NoiseTable, calibrated: NoiseTable, r_bins_m2: np.ndarray) -> Drawer:
    """The paper's Fig. 3: per-bin std with confidence intervals, in mV and in cm."""
    scale = np.sqrt(r_bins_m2) / table.std_v  # m per V, the bin's rms over its span
    sigma_conv_cm = 100 * math.sqrt(pooled_r(sensor, table))
    centres = 0.5 * (table.edges_v[:-1] + table.edges_v[1:])
    level = f"{100 * calibrated.confidence:.0f} %"

    def panel(ax, true, est, ci, unit_scale, ylabel):
        ax.plot(centres, unit_scale * true, "s", mfc="none", color=COLORS["truth"], ms=5,
                label="true (the table the rig simulates)")
        err = np.abs(unit_scale * ci.T - unit_scale * est)
        ax.errorbar(centres, unit_scale * est, yerr=err, fmt="o", ms=3, color=COLORS["proposed"],
                    capsize=2.5, lw=0.9, label=f"calibrated, {level} CI")
        for edge in table.edges_v:
            ax.axvline(edge, color="0.75", lw=0.5)
        ax.set_xlabel("bin mean voltage / V")
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0)

    def draw(fig: Figure, rect: Rect) -> None:
        gs = rect.inset(**PAD).gridspec(fig, 1, 2, wspace=0.3)
        ax_v, ax_l = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
        panel(ax_v, table.std_v, calibrated.std_v, calibrated.std_ci_v, 1000.0, "voltage noise std σ_V / mV")
        ax_v.set_title("in volts")
        panel(ax_l, table.std_v * scale, calibrated.std_v * scale, calibrated.std_ci_v * scale[:, None],
              100.0, "distance noise std σ_L = σ_V / |dV/dL| / cm")
        ax_l.axhline(sigma_conv_cm, color=COLORS["conventional"], lw=1.0, ls="--",
                     label=f"conventional filter's √R = {sigma_conv_cm:.3f} cm")
        ax_l.set_title("in centimetres")
        legend(ax_v, loc="upper right")
        legend(ax_l, loc="upper right")

    return draw


# -- section 4: simulation -------------------------------------------------------------
def _low_voltage_window(result: StudyResult, table: NoiseTable) -> tuple[float, float]:
    """From the start to a little after the cart first leaves the lowest voltage bin, s.

    The bin is the noise-free voltage's at the true position; a fifth of the run if the
    path starts elsewhere.
    """
    time = result.log.time_s
    bins = table.bin_index(result.config.rig.sensor.voltage(first_run(result.log.x_ref_m)))
    leaves = np.flatnonzero(bins != 0)
    end = leaves[0] if bins[0] == 0 and leaves.size else time.size // 5
    return float(time[0]), float(time[min(time.size - 1, int(1.25 * end))])


def distance_over_time(result: StudyResult, table: NoiseTable) -> Drawer:
    """The paper's Fig. 4: true distance, IR readings and the three filters' estimates (run 0)."""
    time = result.log.time_s
    truth = 100 * first_run(result.log.x_ref_m)
    ir = 100 * first_run(result.estimates["proposed"].observations.distance_m)
    names = ("conventional", "proposed", "oracle")
    t0, t1 = _low_voltage_window(result, table)

    def lines(ax, zoom: bool):
        ax.plot(time, ir, ".", ms=1.5 if zoom else 0.8, color=COLORS["ir"], label="IR sensor reading")
        ax.plot(time, truth, color=COLORS["truth"], lw=1.4, label="true (encoder)")
        for name in names:
            ax.plot(time, 100 * first_run(result.estimates[name].x_hat_m), color=COLORS[name], lw=0.9,
                    label=FILTER_LABELS[name])
        ax.set_xlabel("time / s")
        ax.set_ylabel("distance / cm")

    def draw(fig: Figure, rect: Rect) -> None:
        gs = rect.inset(**PAD).gridspec(fig, 2, 1, hspace=0.38, height_ratios=[1.25, 1])
        ax, zoom = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
        lines(ax, False)
        ax.set_title("whole run")
        legend(ax, loc="upper right", ncol=2)
        lines(zoom, True)
        inside = (time >= t0) & (time <= t1)
        lo, hi = np.nanmin(truth[inside]), np.nanmax(truth[inside])
        span = max(hi - lo, 1.0)
        zoom.set_xlim(t0, t1)
        zoom.set_ylim(lo - 0.15 * span - 2.0, hi + 0.15 * span + 2.0)
        zoom.set_title("start of the run: the cart in the lowest, noisiest voltage bin")

    return draw


def _error_panel(ax, time, est: Estimate, x_ref, name: str, n_runs: int) -> None:
    """Run 0's error with its own ±2σ band, and the ±2 RMS error over all runs."""
    error = 100 * (first_run(est.x_hat_m) - first_run(x_ref))
    sigma = 100 * first_run(est.sigma_m)
    which = " (run 0)" if n_runs > 1 else ""
    ax.fill_between(time, -2 * sigma, 2 * sigma, color=COLORS[name], alpha=0.18, lw=0,
                    label=f"filter's own ±2σ{which}")
    ax.plot(time, error, color=COLORS[name], lw=0.8, label=f"error{which}")
    if est.x_hat_m.ndim == 2 and n_runs > 1:
        rms = 100 * np.sqrt(np.mean((est.x_hat_m - x_ref) ** 2, axis=1))
        ax.plot(time, 2 * rms, "--", color="black", lw=0.7, label=f"±2 × RMS error over {n_runs} runs")
        ax.plot(time, -2 * rms, "--", color="black", lw=0.7)
    ax.axhline(0.0, color="0.3", lw=0.5)
    ax.set_ylabel("error / cm")
    ax.set_title(FILTER_LABELS.get(name, name), loc="left")


def error_over_time(result: StudyResult) -> Drawer:
    """The paper's Fig. 5: estimate - truth over time, each filter with its 2-sigma band."""
    names = ("conventional", "proposed", "oracle")
    time = result.log.time_s

    def draw(fig: Figure, rect: Rect) -> None:
        gs = rect.inset(**PAD).gridspec(fig, len(names), 1, hspace=0.42)
        axes = []
        for k, name in enumerate(names):
            ax = fig.add_subplot(gs[k], sharex=axes[0] if axes else None, sharey=axes[0] if axes else None)
            _error_panel(ax, time, result.estimates[name], result.log.x_ref_m, name, result.log.n_runs or 1)
            axes.append(ax)
        limit = max(abs(np.array(ax.get_ylim())).max() for ax in axes)
        axes[0].set_ylim(-limit, limit)
        axes[-1].set_xlabel("time / s")
        legend(axes[0], loc="upper right", ncol=3)

    return draw


def constant_r_search(result: StudyResult) -> Drawer:
    """RMSE of a constant-R filter against its R, with the conventional, best and proposed marked."""
    grid_r, grid_rmse = result.best_constant_search
    conv = result.filters["conventional"]
    best = result.best_constant
    prop = result.filters["proposed"].interval("rmse_m").mean

    def draw(fig: Figure, rect: Rect) -> None:
        ax = fig.add_subplot(rect.inset(**PAD).gridspec(fig)[0])
        ax.semilogx(grid_r, 100 * grid_rmse, "o-", ms=2.5, color="0.3", label="constant R (search grid)")
        ax.plot([conv.r_m2], [100 * conv.interval("rmse_m").mean], "s", color=COLORS["conventional"], ms=6,
                label=f"conventional, R = {conv.r_m2:.3g} m²")
        ax.plot([best.r_m2], [100 * best.interval("rmse_m").mean], "D", color=COLORS["best_constant"], ms=6,
                label=f"best constant, R = {best.r_m2:.3g} m²")
        ax.axhline(100 * prop, color=COLORS["proposed"], lw=1.0, label="proposed (R per bin)")
        ax.set_ylim(0.9 * 100 * min(prop, float(np.min(grid_rmse))), None)
        ax.set_xlabel("constant measurement noise variance R / m²")
        ax.set_ylabel("RMSE over all runs / cm")
        legend(ax, loc="upper center")

    return draw


# -- section 7: replay -------------------------------------------------------------------
def replay_distance(replayed: ReplayResult) -> Drawer:
    """The paper's Fig. 6: the recorded log's readings, truth (if any) and both estimates."""
    log = replayed.log
    prop = replayed.estimates["proposed"]

    def draw(fig: Figure, rect: Rect) -> None:
        ax = fig.add_subplot(rect.inset(**PAD).gridspec(fig)[0])
        ax.plot(log.time_s, 100 * prop.observations.distance_m, ".", ms=1.0, color=COLORS["ir"],
                label="IR sensor reading")
        ax.plot(log.time_s, 100 * prop.x_dr_m, color=COLORS["dead_reckoning"], lw=0.8, ls="--",
                label="dead reckoning (odometry)")
        if log.x_ref_m is not None:
            ax.plot(log.time_s, 100 * log.x_ref_m, color=COLORS["truth"], lw=1.3, label="truth (encoder)")
        for name in ("conventional", "proposed"):
            ax.plot(log.time_s, 100 * replayed.estimates[name].x_hat_m, color=COLORS[name], lw=0.9,
                    label=FILTER_LABELS[name])
        ax.set_xlabel("time / s")
        ax.set_ylabel("distance / cm")
        legend(ax, loc="upper right", ncol=2)

    return draw


def replay_error(replayed: ReplayResult) -> Drawer:
    """The paper's Fig. 7: each filter's error (or, without truth, its correction) with ±2σ."""
    log = replayed.log
    names = ("conventional", "proposed")

    def draw(fig: Figure, rect: Rect) -> None:
        gs = rect.inset(**PAD).gridspec(fig, len(names), 1, hspace=0.4)
        axes = []
        for k, name in enumerate(names):
            est = replayed.estimates[name]
            ax = fig.add_subplot(gs[k], sharex=axes[0] if axes else None, sharey=axes[0] if axes else None)
            if log.x_ref_m is not None:
                _error_panel(ax, log.time_s, est, log.x_ref_m, name, 1)
            else:
                sigma = 100 * est.sigma_m
                correction = 100 * (est.x_hat_m - est.x_dr_m)
                ax.fill_between(log.time_s, correction - 2 * sigma, correction + 2 * sigma, color=COLORS[name],
                                alpha=0.18, lw=0, label="±2σ")
                ax.plot(log.time_s, correction, color=COLORS[name], lw=0.8, label="estimate - dead reckoning")
                ax.set_ylabel("correction / cm")
                ax.set_title(FILTER_LABELS[name], loc="left")
            axes.append(ax)
        axes[-1].set_xlabel("time / s")
        legend(axes[0], loc="upper right", ncol=2)

    return draw


# -- section 5: the Table 1 analog by noise level ----------------------------------------
def noise_levels(levels: tuple[NoiseLevel, ...], paper_cm: dict[str, float]) -> Drawer:
    """Mean signed error (with and without the gate) and RMSE of both filters against the noise scale."""
    scales = np.array([level.scale for level in levels])

    def series(name: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
        values = np.array([tuple(level.filters[name].interval(metric)) for level in levels])  # mean, low, high
        return 100 * values[:, 0], 100 * np.abs(values[:, 1:].T - values[:, 0])

    def draw(fig: Figure, rect: Rect) -> None:
        gs = rect.inset(**dict(PAD, top_in=0.3)).gridspec(fig, 1, 2, wspace=0.28)
        ax_e, ax_r = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
        for k, name in enumerate(("conventional", "proposed")):
            offset = 0.04 * (2 * k - 1)
            mean, err = series(name, "mean_error_m")
            ax_e.errorbar(scales + offset, mean, yerr=err, fmt="o-", ms=4, capsize=2.5, color=COLORS[name],
                          label=f"{FILTER_LABELS[name]}, gate")
            mean, err = series(f"{name}_no_gate", "mean_error_m")
            ax_e.errorbar(scales + offset, mean, yerr=err, fmt="o--", ms=4, mfc="white", capsize=2.5,
                          color=COLORS[name], lw=0.8, label=f"{FILTER_LABELS[name]}, no gate")
            ax_e.axhline(paper_cm[name], color=COLORS[name], lw=0.8, ls=":",
                         label=f"paper's Table 1, {FILTER_LABELS[name]}: {paper_cm[name]:+.2f} cm")
            mean, err = series(name, "rmse_m")
            ax_r.errorbar(scales + offset, mean, yerr=err, fmt="o-", ms=4, capsize=2.5, color=COLORS[name],
                          label=FILTER_LABELS[name])
        mean, err = series("oracle", "rmse_m")
        ax_r.errorbar(scales, mean, yerr=err, fmt="s-", ms=3, capsize=2.5, color=COLORS["oracle"], lw=0.8,
                      label=FILTER_LABELS["oracle"])
        ax_e.axhline(0.0, color="0.3", lw=0.5)
        for ax in (ax_e, ax_r):
            ax.set_xticks(scales)
            ax.set_xticklabels([f"x{k:g}" for k in scales])
            ax.set_xlabel("noise table's std times")
        ax_e.set_ylabel("mean signed error (estimate - truth) / cm")
        ax_e.set_title("mean signed error (the paper's \"error value\")")
        ax_r.set_ylabel("RMSE / cm")
        ax_r.set_ylim(bottom=0)
        ax_r.set_title("RMSE")
        ax_e.set_ylim(1.12 * min(paper_cm.values()), None)
        legend(ax_e, loc="lower left", fontsize=6.0, bbox_to_anchor=(0.0, 0.07))
        legend(ax_r, loc="upper left")

    return draw


# -- section 6: the robot scenario ----------------------------------------------------------
#: How the readings are marked by the proposed filter's screening: marker, colour, size, label.
SCREEN_MARKS = {
    USED: (".", "0.55", 1.6, "reading, used"),
    NOT_OBSERVABLE: (".", "0.82", 1.6, "reading, not observable (prediction outside the span)"),
    GATED: ("x", "#7b1fa2", 3.0, "reading rejected by the gate"),
    FOLDBACK: ("^", "#e65100", 3.0, "fold-back resolved (rejected)"),
    OFF_BRANCH: ("s", "#2e7d32", 2.2, "off the branch while predicted inside"),
}


#: Room below the robot figure's axes for its legend, inches.
LEGEND_IN = 0.95


def near_region(sensor: SensorCurve) -> str:
    """What the stretch closer than the valid branch is called: fold-back where the curve folds back."""
    return "fold-back region" if sensor.foldback_distance_m.size else "region closer than the valid branch"


def _first_visit(trace: RunTrace, below_m: float, margin_s: float = 6.0) -> tuple[float, float]:
    """The time window around the first stretch the truth spends closer than ``below_m``, s."""
    time = trace.time_s
    inside = np.flatnonzero(trace.truth_m < below_m)
    if not inside.size:
        return float(time[0]), float(time[-1])
    start = inside[0]
    gaps = np.flatnonzero(np.diff(inside) > 1)
    stop = inside[gaps[0]] if gaps.size else inside[-1]
    return max(float(time[start]) - margin_s, float(time[0])), min(float(time[stop]) + margin_s, float(time[-1]))


def robot_run(trace: RunTrace, sensor: SensorCurve, table: NoiseTable) -> Drawer:
    """Run 0 of the robot scenario: truth, dead reckoning, estimates, and the readings as screened."""
    time = trace.time_s
    near_m = sensor.distance_span_m[0]
    edges = bin_distance_edges(sensor, table)
    span_cm = 100 * float(edges.min()), 100 * float(edges.max())
    top_cm = 100 * max(float(np.max(trace.truth_m)), max(float(np.max(x)) for x in trace.estimates_m.values())) + 15
    t0, t1 = _first_visit(trace, near_m)

    def lines(ax, zoom: bool) -> None:
        ax.axhspan(0.0, 100 * near_m, color=COLORS["foldback"], lw=0, zorder=0,
                   label=f"{near_region(sensor)} (closer than {100 * near_m:.0f} cm)")
        for edge in span_cm:
            ax.axhline(edge, color="0.4", lw=0.6, ls=":", zorder=1)
        scale = 1.6 if zoom else 1.0
        for code, (marker, color, size, label) in SCREEN_MARKS.items():
            pick = (trace.status == code) & np.isfinite(trace.reading_m)
            if pick.any():
                ax.plot(time[pick], 100 * trace.reading_m[pick], marker, ms=size * scale if marker != "." else size,
                        mew=0.6, color=color, ls="none", label=label, zorder=2 if code in (USED, NOT_OBSERVABLE) else 4)
        ax.plot(time, 100 * trace.truth_m, color=COLORS["truth"], lw=1.3, label="true position", zorder=3)
        ax.plot(time, 100 * trace.dead_reckoning_m, color=COLORS["dead_reckoning"], lw=0.9, ls="--",
                label="dead reckoning", zorder=3)
        for name, x in trace.estimates_m.items():
            ax.plot(time, 100 * x, color=COLORS[name], lw=0.9, label=FILTER_LABELS[name], zorder=3)
        ax.set_ylabel("distance / cm")

    def draw(fig: Figure, rect: Rect) -> None:
        gs = rect.inset(**dict(PAD, top_in=0.25, bottom_in=LEGEND_IN)).gridspec(fig, 3, 1, hspace=0.72,
                                                                               height_ratios=[1.3, 1.1, 0.9])
        ax, zoom, err = (fig.add_subplot(gs[k]) for k in range(3))
        lines(ax, False)
        ax.set_ylim(0, top_cm)
        ax.set_xlim(time[0], time[-1])
        ax.set_title("whole run 0 (dotted: the table's span, where the sensor observes)")
        handles, labels = ax.get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=6.3, frameon=True,
                   bbox_to_anchor=(rect.left + rect.width / 2, rect.bottom), bbox_transform=fig.transFigure)
        lines(zoom, True)
        inside = (time >= t0) & (time <= t1)
        zoom.set_xlim(t0, t1)
        zoom.set_ylim(0, 100 * float(np.max(trace.truth_m[inside])) + 25)
        zoom.set_title(f"the first visit to the {near_region(sensor)}")
        zoom.set_xlabel("time / s")
        for name, x in trace.estimates_m.items():
            if name == "proposed":
                sigma = 100 * trace.sigma_m[name]
                e = 100 * (x - trace.truth_m)
                err.fill_between(time, e - 2 * sigma, e + 2 * sigma, color=COLORS[name], alpha=0.18, lw=0)
        limit = 1.25 * max(float(np.max(np.abs(x - trace.truth_m))) for x in trace.estimates_m.values()) * 100
        err.plot(time, 100 * (trace.dead_reckoning_m - trace.truth_m), color=COLORS["dead_reckoning"], lw=0.9,
                 ls="--")
        for name, x in trace.estimates_m.items():
            err.plot(time, 100 * (x - trace.truth_m), color=COLORS[name], lw=0.8)
        err.axhline(0.0, color="0.3", lw=0.5)
        err.set_ylim(-limit, limit)
        err.set_xlim(time[0], time[-1])
        err.set_ylabel("error / cm")
        err.set_xlabel("time / s")
        err.set_title("estimate - truth (shaded: the proposed filter's own ±2σ; dashed: dead reckoning)")

    return draw
