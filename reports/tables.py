"""The report's tables as rows of strings (no drawing): centimetres at this display edge.

Every number comes from the computed :class:`~ikf.reports.content.ReportContent`; the
formatting primitives are the command line's (:mod:`ikf.text`), so a figure reads the
same in the PDF as in ``ikf simulate``. NumPy only.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from ikf.core.noise import bin_distance_edges
from ikf.estimation.study import FilterSummary, StudyResult
from ikf.text import cm, with_interval
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve

#: Display names of the filters, in table order.
FILTER_LABELS = {"conventional": "conventional", "proposed": "proposed", "oracle": "oracle",
                 "proposed_by_reading": "proposed (reading's bin)", "best_constant": "best constant",
                 "dead_reckoning": "dead reckoning", "conventional_no_gate": "conventional, no gate",
                 "proposed_no_gate": "proposed, no gate", "oracle_no_gate": "oracle, no gate"}
ERROR_HEADERS = ["filter", "mean error", "mean |error|", "RMSE", "max |error|", "missed", "paper"]


class TableRows(NamedTuple):
    """Headers and rows of one table, all strings."""

    headers: list[str]
    rows: list[list[str]]


def paper_value(value_cm: float | None) -> str:
    """A figure of the paper's tables as printed there (cm)."""
    return "" if value_cm is None else f"{value_cm:+.5g}"


def error_rows(summaries: dict[str, FilterSummary], paper_cm: dict[str, float] | None) -> TableRows:
    """The Table 1 / Table 2 analog: error = estimate - reference, cm, mean [95 % CI] over runs.

    ``paper_cm`` None: no paper column (a scenario the paper does not have).
    """
    rows = []
    for name, s in summaries.items():
        rows.append([FILTER_LABELS.get(name, name),
                     with_interval(s.interval("mean_error_m"), sign=True),
                     with_interval(s.interval("mean_abs_error_m")),
                     with_interval(s.interval("rmse_m")),
                     with_interval(s.interval("max_abs_error_m")),
                     # Dead reckoning reads no sensor: "missed" says nothing of it.
                     "-" if name == "dead_reckoning" else f"{100 * s.interval('missed_fraction').mean:.1f} %"]
                    + ([] if paper_cm is None else [paper_value(paper_cm.get(name))]))
    return TableRows(list(ERROR_HEADERS) if paper_cm is not None else ERROR_HEADERS[:-1], rows)


def study_summaries(result: StudyResult) -> dict[str, FilterSummary]:
    """The study's filters and the best constant R, in table order."""
    return dict(result.filters, best_constant=result.best_constant)


def verdict(interval) -> str:
    """What a paired difference's 95 % interval says."""
    if interval.high < 0:
        return "lower (significant)"
    if interval.low > 0:
        return "higher (significant)"
    return "not significantly different"


def paired_rows(result: StudyResult) -> TableRows:
    """Proposed minus each other filter, paired over the same runs, cm."""
    rows = []
    for other in ("conventional", "best_constant", "oracle"):
        d_abs = result.paired_difference("mean_abs_error_m", "proposed", other)
        d_rms = result.paired_difference("rmse_m", "proposed", other)
        rows.append([f"proposed - {FILTER_LABELS[other]}", with_interval(d_abs, sign=True),
                     with_interval(d_rms, sign=True), verdict(d_rms)])
    return TableRows(["comparison", "mean |error| difference", "RMSE difference", "RMSE of proposed"], rows)


#: What the robot scenario's proposed filter (with its gate) is measured against, in order.
ROBOT_COMPARISONS = ("dead_reckoning", "conventional", "best_constant", "oracle", "proposed_no_gate")


def robot_paired_rows(result: StudyResult, others: Sequence[str] = ROBOT_COMPARISONS) -> TableRows:
    """The proposed filter with its gate minus each other filter, paired over the same runs, cm.

    ``ratio``: the proposed filter's mean RMSE over the other's.
    """
    summaries = study_summaries(result)
    proposed = summaries["proposed"].interval("rmse_m").mean
    rows = []
    for other in others:
        d_rms = result.paired_difference("rmse_m", "proposed", other)
        rows.append([f"proposed - {FILTER_LABELS[other]}", with_interval(d_rms, sign=True),
                     f"{proposed / summaries[other].interval('rmse_m').mean:.3f}", verdict(d_rms)])
    return TableRows(["comparison", "RMSE difference", "RMSE ratio", "RMSE of proposed"], rows)


#: Screening counts of :meth:`ikf.estimation.study.Estimate.counts`, with their column names.
SCREENING_COUNTS = (("readings_used", "used"), ("rejected_by_gate", "gated"),
                    ("not_observable_by_prediction", "not observable"), ("foldback_resolved", "fold-back resolved"),
                    ("off_branch_outliers", "off branch"))


def screening_rows(summaries: dict[str, FilterSummary], runs: int) -> TableRows:
    """How each filter screened the readings: mean count per run of each outcome, and the mean NIS."""
    rows = []
    for name, s in summaries.items():
        c = s.counts
        rows.append([FILTER_LABELS.get(name, name)] + [f"{c[key] / runs:,.1f}" for key, _ in SCREENING_COUNTS]
                    + ["-" if c["mean_nis"] is None else f"{c['mean_nis']:.3f}"])
    return TableRows(["filter"] + [label for _, label in SCREENING_COUNTS] + ["mean NIS"], rows)


def error_ratio(a, b) -> str:
    """``a / b`` of two mean errors (Intervals, or printed values), or "-" unless both are
    significantly different from zero with the same sign (a ratio of noise means nothing)."""
    a, b = (x if isinstance(x, tuple) else (x, x, x) for x in (a, b))
    same_side = (a[2] < 0 and b[2] < 0) or (a[1] > 0 and b[1] > 0)
    return f"{a[0] / b[0]:.2f}" if same_side else "-"


def noise_level_rows(levels, paper_cm: dict[str, float]) -> TableRows:
    """The Table 1 analog against the noise scale: mean signed error and RMSE, cm, and the paper's figures.

    ``levels``: :class:`~ikf.reports.content.NoiseLevel` objects.
    """
    rows = []
    for level in levels:
        conv, prop = level.filters["conventional"], level.filters["proposed"]
        rows.append([f"x{level.scale:g}", f"{1000 * level.std_v[0]:.0f}-{1000 * level.std_v[1]:.0f}",
                     with_interval(conv.interval("mean_error_m"), sign=True),
                     with_interval(prop.interval("mean_error_m"), sign=True),
                     error_ratio(conv.interval("mean_error_m"), prop.interval("mean_error_m")),
                     with_interval(conv.interval("rmse_m")), with_interval(prop.interval("rmse_m"))])
    rows.append(["paper", "-", paper_value(paper_cm["conventional"]), paper_value(paper_cm["proposed"]),
                 error_ratio(paper_cm["conventional"], paper_cm["proposed"]), "-", "-"])
    return TableRows(["noise", "sigma_V mV", "conventional mean error", "proposed mean error", "ratio",
                      "conventional RMSE", "proposed RMSE"], rows)


def noise_gate_rows(levels) -> TableRows:
    """The same runs without the gate: mean signed error, cm, and the share of readings each gate rejected."""
    rows = []
    for level in levels:
        f = level.filters
        shares = [f[name].counts["rejected_by_gate"] / (f[name].counts["readings_used"]
                                                        + f[name].counts["rejected_by_gate"])
                  for name in ("conventional", "proposed")]
        rows.append([f"x{level.scale:g}", with_interval(f["conventional_no_gate"].interval("mean_error_m"), sign=True),
                     with_interval(f["proposed_no_gate"].interval("mean_error_m"), sign=True)]
                    + [f"{100 * x:.1f} %" for x in shares])
    return TableRows(["noise", "conventional, no gate", "proposed, no gate", "gated: conventional",
                      "gated: proposed"], rows)


def bin_distances_cm(sensor: SensorCurve, table: NoiseTable) -> list[str]:
    """Each bin's distance range on the sensor's branch, cm (far edge first: low voltage)."""
    d = bin_distance_edges(sensor, table)
    return [f"{100 * d[b]:.1f}-{100 * d[b + 1]:.1f}" for b in range(table.n_bins)]


def volts(table: NoiseTable, b: int) -> str:
    """Bin ``b``'s voltage range."""
    return f"{table.edges_v[b]:.3f}-{table.edges_v[b + 1]:.3f}"


def per_bin_rmse_rows(result: StudyResult, sensor: SensorCurve, table: NoiseTable,
                      names: Sequence[str] | None = None) -> TableRows:
    """RMSE per voltage bin of the reading (bins the path visits), cm, pooled over runs.

    ``names``: the filters to show, in order (default: all of the study's and the best constant R).
    """
    summaries = study_summaries(result)
    if names is not None:
        summaries = {name: summaries[name] for name in names if name in summaries}
    counts = result.filters["proposed"].metrics.bin_count
    counts = counts.sum(axis=1) if counts.ndim == 2 else counts
    share = counts / max(int(counts.sum()), 1)
    distances = bin_distances_cm(sensor, table)
    rows = []
    for b in range(table.n_bins):
        values = [s.metrics.per_bin_rmse_m[b] for s in summaries.values()]
        if not any(math.isfinite(v) for v in values):
            continue
        rows.append([str(b), volts(table, b), distances[b], cm(math.sqrt(result.r_bins_m2[b])),
                     f"{100 * share[b]:.1f} %"] + [cm(v) for v in values])
    headers = ["bin", "volts", "distance cm", "sigma_L cm", "steps"] + [FILTER_LABELS.get(n, n) for n in summaries]
    return TableRows(headers, rows)


def calibration_rows(sensor: SensorCurve, table: NoiseTable, calibrated: NoiseTable) -> TableRows:
    """Assumed (true) against calibrated per-bin noise, in mV and in cm.

    The cm figures carry each std through the *given* sensor curve's slope, averaged over
    the bin (:func:`ikf.core.noise.bin_r`), so both columns share one conversion.
    """
    from ikf.core.noise import bin_r

    scale = np.sqrt(bin_r(sensor, table)) / table.std_v  # m per V, the bin's rms over its span
    distances = bin_distances_cm(sensor, table)
    rows = []
    for b in range(table.n_bins):
        low, high = calibrated.std_ci_v[b]
        rows.append([str(b), volts(table, b), distances[b], f"{1000 * table.std_v[b]:.2f}",
                     f"{1000 * calibrated.std_v[b]:.2f} [{1000 * low:.2f}, {1000 * high:.2f}]",
                     str(int(calibrated.count[b])), cm(table.std_v[b] * scale[b]),
                     f"{cm(calibrated.std_v[b] * scale[b])} [{cm(low * scale[b])}, {cm(high * scale[b])}]"])
    level = f"{100 * calibrated.confidence:.0f} %"
    return TableRows(["bin", "volts", "distance cm", "sigma_V true mV", f"sigma_V calibrated mV [{level} CI]",
                      "samples", "sigma_L true cm", f"sigma_L calibrated cm [{level} CI]"], rows)


def key_value_rows(items: Sequence[tuple[str, str, str]]) -> TableRows:
    """A quantity / value / source table."""
    return TableRows(["quantity", "value", "source"], [list(item) for item in items])
