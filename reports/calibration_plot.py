"""The figure of ``ikf calibrate --plot``: a calibration to judge by eye.

Left: every sample against its reference distance (spikes marked, samples off the valid
branch greyed), the fitted curve, the detected branch limits and the bin edges. Right: the
standard deviation per bin with its confidence interval, the continuous noise fit and
the spike fraction per bin. Readings in mV (mm for a ranger reporting metres), distances
in cm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ikf.io import atomic_write
from ikf.models.calibration import CalibrationResult
from ikf.reports.figures import sample_stride

#: Most samples drawn as points (a stride through them; spikes are all drawn).
MAX_SAMPLES = 8000


def calibration_figure(found: CalibrationResult) -> Figure:
    """The two-panel figure of a calibration (see the module's description)."""
    sensor, table, branch, samples = found.sensor, found.table, found.branch, found.samples
    unit = sensor.unit
    fig = Figure(figsize=(10.0, 4.2), layout="constrained")
    ax, ax_n = fig.subplots(1, 2, width_ratios=[1.45, 1.0])

    d_cm = 100.0 * samples.distance_m
    stride = sample_stride(d_cm.size, MAX_SAMPLES)
    off = ~samples.on_branch & ~samples.spike
    on = samples.on_branch & ~samples.spike
    ax.scatter(d_cm[off][::stride], samples.reading[off][::stride], s=3, color="0.75", lw=0,
               label="off the valid branch", rasterized=True)
    ax.scatter(d_cm[on][::stride], samples.reading[on][::stride], s=3, color="#1f77b4", lw=0, alpha=0.6,
               label=f"samples used ({found.samples_used:,})", rasterized=True)
    ax.scatter(d_cm[samples.spike], samples.reading[samples.spike], s=14, marker="x", color="#d62728", lw=0.8,
               label=f"spikes rejected ({found.outliers_rejected:,})")
    grid = np.linspace(*sensor.distance_span_m, 400)
    ax.plot(100.0 * grid, sensor.voltage(grid), color="black", lw=1.6, label=f"fitted curve ({found.curve.form})")
    for limit, what in ((branch.near_m, "near end"), (branch.far_m, "far end")):
        ax.axvline(100.0 * limit, color="#2ca02c", lw=1.0, ls="--")
        ax.annotate(f"{what} {100 * limit:.1f} cm", (100.0 * limit, 0.0), xycoords=("data", "axes fraction"),
                    xytext=(3, 6), textcoords="offset points", fontsize=7, color="#2ca02c", rotation=90,
                    va="bottom")
    for edge in table.edges_v:
        ax.axhline(edge, color="#ff7f0e", lw=0.5, alpha=0.6)
    ax.plot([], [], color="#ff7f0e", lw=0.5, label=f"bin edges ({table.n_bins}, {found.bins_by})")
    # A few spikes at the ADC's rails must not squash the curve.
    finite = samples.reading[np.isfinite(samples.reading)]
    lo, hi = np.percentile(finite, [0.5, 99.5])
    lo, hi = min(lo, *sensor.voltage_span_v), max(hi, *sensor.voltage_span_v)
    ax.set_ylim(lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo))
    ax.set_xlabel("reference distance / cm")
    ax.set_ylabel(f"reading / {unit}")
    ax.set_title("samples, fitted curve, valid branch and bins", fontsize=9)
    ax.legend(loc="best", fontsize=7, markerscale=2)

    scale, small = (1000.0, f"m{unit}")
    centre = 0.5 * (table.edges_v[:-1] + table.edges_v[1:])
    low, high = table.std_ci_v.T
    ax_n.errorbar(table.mean_v, scale * table.std_v, yerr=[scale * (table.std_v - low), scale * (high - table.std_v)],
                  fmt="o", ms=4, capsize=3, color="#1f77b4",
                  label=f"std per bin, {100 * table.confidence:.0f} % CI")
    fit = table.continuous
    if fit is not None:
        if fit.variable == "distance":
            span = np.linspace(*fit.span, 200)
            x, y = sensor.voltage(span), fit.std(span)
        else:
            x = np.linspace(*fit.span, 200)
            y = fit.std(x)
        order = np.argsort(x)
        ax_n.plot(x[order], scale * y[order], color="black", lw=1.2, label=f"continuous fit (vs {fit.variable})")
    for edge in table.edges_v:
        ax_n.axvline(edge, color="#ff7f0e", lw=0.5, alpha=0.6)
    ax_n.set_xlabel(f"noise-free reading / {unit}")
    ax_n.set_ylabel(f"noise std / {small}")
    ax_n.set_ylim(bottom=0.0)
    spikes = ax_n.twinx()
    spikes.bar(centre, 100.0 * found.spike_fraction, width=0.8 * np.diff(table.edges_v), color="#d62728",
               alpha=0.18, label="spikes per bin")
    spikes.set_ylabel("spikes / %", color="#d62728")
    spikes.set_ylim(0.0, max(10.0, 250.0 * float(found.spike_fraction.max())))
    ax_n.set_zorder(spikes.get_zorder() + 1)
    ax_n.patch.set_visible(False)
    ax_n.set_title("noise per bin and its continuous fit", fontsize=9)
    handles = ax_n.get_legend_handles_labels()
    extra = spikes.get_legend_handles_labels()
    ax_n.legend(handles[0] + extra[0], handles[1] + extra[1], loc="best", fontsize=7)
    return fig


def save_calibration_plot(found: CalibrationResult, path) -> Path:
    """Draw :func:`calibration_figure` to ``path`` (.png at 150 dpi, or .pdf)."""
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    fig = calibration_figure(found)
    return atomic_write(path, lambda handle: fig.savefig(handle, format=fmt, dpi=150))
