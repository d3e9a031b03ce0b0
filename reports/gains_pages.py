"""Section 8 of the report: the steady-state gain analysis per bin and covariance truthfulness.

Lays out :class:`~ikf.reports.content.GainAnalysis` (from :mod:`ikf.estimation.steady_state` and
:mod:`ikf.estimation.truthfulness`); imported only when those are installed.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

from ikf.text import cm
from ikf.reports.figures import COLORS, PAD, legend
from ikf.reports.layout import PageWriter, Rect
from ikf.reports.tables import FILTER_LABELS, TableRows


def steady_rows(gains) -> TableRows:
    """Steady state per bin: covariance (as std, cm), gain, pole, time constant, settling."""
    rows = [[str(b.index), f"{b.v_low:.3f}-{b.v_high:.3f}", cm(b.sigma_l), cm(math.sqrt(b.p_prior), 4),
             cm(math.sqrt(b.p_post), 4), f"{b.gain:.4g}", f"{b.pole:.5f}", f"{b.tau_steps:.1f}", f"{b.tau_s:.3f}",
             str(b.settle_steps_1pct), f"{b.enbw_hz:.3g}"] for b in gains.bins]
    return TableRows(["bin", "volts", "sigma_L cm", "sqrt P- cm", "sqrt P+ cm", "gain K", "pole", "tau steps",
                      "tau s", "1 % settle steps", "ENBW Hz"], rows)


def sensitivity_rows(gains) -> TableRows:
    """Sensitivities of the gain, and the conventional filter's gain and NEES in each bin."""
    rows = [[str(b.index), f"{b.dgain_dr:.3e}", f"{b.dgain_dq:.3e}", f"{100 * b.dgain_std10_rel:+.1f} %",
             f"{b.gain_conventional:.4g}", f"{100 * b.gain_conventional_error:+.0f} %",
             f"{b.nees_conventional:.2f}"] for b in gains.bins]
    return TableRows(["bin", "dK/dR 1/m^2", "dK/dQ 1/m^2", "K change, std +10 %", "K conventional",
                      "K conv / K - 1", "conventional NEES"], rows)


def nees_rows(truth, table) -> TableRows:
    """Mean NEES per voltage bin of each filter, with the chi-square band for its samples."""
    rows = []
    first = truth.filters[0]
    for b in range(table.n_bins):
        if first.per_bin_count[b] == 0:
            continue
        low, high = first.per_bin_band[b]
        rows.append([str(b), f"{table.edges_v[b]:.3f}-{table.edges_v[b + 1]:.3f}", f"{int(first.per_bin_count[b]):,}"]
                    + [f"{f.per_bin_nees[b]:.2f}" for f in truth.filters] + [f"{low:.3f}-{high:.3f}"])
    rows.append(["all", "", f"{int(sum(first.per_bin_count)):,}"] + [f"{f.mean_nees:.2f}" for f in truth.filters]
                + [""])
    return TableRows(["bin", "volts", "samples"] + [FILTER_LABELS.get(f.name, f.name) for f in truth.filters]
                     + [f"{100 * truth.confidence:.0f} % band"], rows)


def gain_and_tau(gains):
    """Figure: each bin's steady gain and time constant, beside the conventional filter's."""
    centres = np.array([b.v_mean for b in gains.bins])
    gain, tau = gains.column("gain"), gains.column("tau_s")
    conv_gain = gains.bins[0].gain_conventional
    conv_tau = -gains.dt / math.log(1.0 - conv_gain) if 0 < conv_gain < 1 else float("nan")

    def draw(fig: Figure, rect: Rect) -> None:
        gs = rect.inset(**PAD).gridspec(fig, 1, 2, wspace=0.32)
        ax_k, ax_t = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
        ax_k.semilogy(centres, gain, "o-", color=COLORS["proposed"], ms=3.5, label="proposed: R of the bin")
        ax_k.axhline(conv_gain, color=COLORS["conventional"], ls="--", label="conventional: one R")
        ax_k.set_xlabel("bin mean voltage / V")
        ax_k.set_ylabel("steady-state Kalman gain K")
        ax_t.semilogy(centres, tau, "o-", color=COLORS["proposed"], ms=3.5, label="proposed")
        ax_t.axhline(conv_tau, color=COLORS["conventional"], ls="--", label="conventional")
        ax_t.set_xlabel("bin mean voltage / V")
        ax_t.set_ylabel("time constant τ / s")
        for ax in (ax_k, ax_t):
            for edge in (gains.bins[0].v_low, *[b.v_high for b in gains.bins]):
                ax.axvline(edge, color="0.8", lw=0.5)
            legend(ax, loc="best")

    return draw


def transient_matrix(transients: np.ndarray):
    """Figure: steps for the covariance to settle within 1 % after a switch from bin i to j."""

    def draw(fig: Figure, rect: Rect) -> None:
        ax = fig.add_subplot(rect.inset(**dict(PAD, right_in=1.0, left_in=1.4)).gridspec(fig)[0])
        n = transients.shape[0]
        shown = np.where(transients > 0, transients, np.nan)
        mesh = ax.pcolormesh(np.arange(n + 1) - 0.5, np.arange(n + 1) - 0.5, np.log10(shown), cmap="Blues",
                             shading="flat", vmin=0, vmax=math.log10(max(int(transients.max()), 10)))
        limit = np.nanmax(np.log10(shown)) if np.isfinite(shown).any() else 1.0
        for i in range(n):
            for j in range(n):
                dark = np.isfinite(shown[i, j]) and math.log10(shown[i, j]) > 0.6 * limit
                ax.text(j, i, str(int(transients[i, j])), ha="center", va="center", fontsize=6.5,
                        color="white" if dark else "black", parse_math=False)
        ax.set_xticks(range(n))
        ax.set_yticks(range(n))
        ax.set_xlim(-0.5, n - 0.5)
        ax.set_ylim(n - 0.5, -0.5)
        ax.set_xlabel("to bin j")
        ax.set_ylabel("from bin i")
        ax.grid(False)
        bar = fig.colorbar(mesh, ax=ax, fraction=0.05, pad=0.03)
        bar.set_label("log10 steps to settle")

    return draw


def nees_over_time(truth):
    """Figure: average NEES over runs at each step, with the chi-square band."""
    low, high = truth.band

    def draw(fig: Figure, rect: Rect) -> None:
        ax = fig.add_subplot(rect.inset(**PAD).gridspec(fig)[0])
        ax.axhspan(low, high, color="0.85", lw=0, label=f"{100 * truth.confidence:.0f} % band for {truth.runs} runs")
        for f in truth.filters:
            ax.semilogy(truth.time_s, f.nees, color=COLORS.get(f.name, "0.3"), lw=0.8,
                        label=f"{FILTER_LABELS.get(f.name, f.name)} ({100 * f.inside_band:.0f} % of steps in band)")
        ax.axhline(1.0, color="black", lw=0.6)
        ax.set_xlabel("time / s")
        ax.set_ylabel("average NEES over runs")
        legend(ax, loc="upper right")

    return draw


def write(writer: PageWriter, content) -> None:
    """Lay out section 8 (the writer is already on the section's first page)."""
    analysis = content.gains
    gains, table = analysis.table, content.inputs.table
    writer.paragraph(
        f"What the filter settles to in each voltage bin if the readings stayed in it: the paper's scalar "
        f"{gains.model} error model with Q = {gains.q:.3e} m^2 per step at dt = {1000 * gains.dt:g} ms; each "
        f"bin's R from its voltage noise; the discrete Riccati equation solved {gains.method} "
        f"(ikf.estimation.steady_state), sensitivities by CasADi automatic differentiation. The conventional "
        f"filter's one R = {gains.r_conventional:.3e} m^2 is shown beside every bin.")
    rows = steady_rows(gains)
    writer.table(rows.headers, rows.rows, "Steady state per bin: prior and posterior std of the position "
                 "error, gain, pole (1 - K), time constant, steps to settle within 1 %, and equivalent noise "
                 "bandwidth.")
    writer.figure(2.8, gain_and_tau(gains),
                  "Steady-state gain and time constant against the bin's mean voltage. The noisier low-voltage "
                  "bins get a smaller gain and a slower filter; the conventional filter uses one gain everywhere.")
    rows = sensitivity_rows(gains)
    writer.table(rows.headers, rows.rows,
                 "Sensitivities and the conventional filter per bin: dK/dR and dK/dQ; the relative gain error if "
                 "the bin's std were 10 % larger than measured; the conventional gain, how far it is from the "
                 "bin's optimum, and its expected NEES there (1 is truthful, above 1 over-confident).")
    writer.figure(3.6, transient_matrix(analysis.transients),
                  "Switching transients: steps for the prior covariance, starting from bin i's steady state, to "
                  "stay within 1 % of bin j's after the readings move into bin j (ikf.estimation.steady_state."
                  "switching_transients).")
    truth = analysis.truthfulness
    if truth is None:
        writer.paragraph("Covariance truthfulness needs a Monte Carlo batch of at least 2 runs; this report "
                         f"has {content.study.config.runs}.", style="italic")
        return
    writer.heading("Covariance truthfulness")
    writer.paragraph(
        f"Does each filter's own covariance P tell the truth? Over the {truth.runs} runs, the average NEES "
        "(squared error divided by P) at each step should lie in the chi-square band; above it the filter "
        f"claims more accuracy than it has. Samples are binned by "
        + ("the noise-free voltage at the true position." if truth.bin_source == "truth"
           else "the voltage of the reading."))
    writer.figure(3.0, nees_over_time(truth),
                  "Average normalised estimation error squared over the runs at each step, with the chi-square "
                  "band of a truthful filter (ikf.estimation.truthfulness).")
    rows = nees_rows(truth, table)
    writer.table(rows.headers, rows.rows,
                 "Mean NEES per voltage bin over all runs and steps in the bin; the band assumes independent "
                 "samples, which samples of one run are not, so it is only a guide.")
