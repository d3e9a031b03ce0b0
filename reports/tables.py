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


def error_rows(summaries: dict[str, FilterSummary], paper_cm: dict[str, float]) -> TableRows:
    """The Table 1 / Table 2 analog: error = estimate - reference, cm, mean [95 % CI] over runs."""
    rows = []
    for name, s in summaries.items():
        rows.append([FILTER_LABELS.get(name, name),
                     with_interval(s.interval("mean_error_m"), sign=True),
                     with_interval(s.interval("mean_abs_error_m")),
                     with_interval(s.interval("rmse_m")),
                     with_interval(s.interval("max_abs_error_m")),
                     f"{100 * s.interval('missed_fraction').mean:.1f} %",
                     paper_value(paper_cm.get(name))])
    return TableRows(list(ERROR_HEADERS), rows)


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


def bin_distances_cm(sensor: SensorCurve, table: NoiseTable) -> list[str]:
    """Each bin's distance range on the sensor's branch, cm (far edge first: low voltage)."""
    d = bin_distance_edges(sensor, table)
    return [f"{100 * d[b]:.1f}-{100 * d[b + 1]:.1f}" for b in range(table.n_bins)]


def volts(table: NoiseTable, b: int) -> str:
    """Bin ``b``'s voltage range."""
    return f"{table.edges_v[b]:.3f}-{table.edges_v[b + 1]:.3f}"


def per_bin_rmse_rows(result: StudyResult, sensor: SensorCurve, table: NoiseTable) -> TableRows:
    """RMSE per voltage bin of the reading (bins the path visits), cm, pooled over runs."""
    summaries = study_summaries(result)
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

    The cm figures carry each std through the *given* sensor curve's slope at the bin's
    mean voltage (:func:`ikf.core.noise.bin_r`), so both columns share one conversion.
    """
    from ikf.core.noise import bin_r

    scale = np.sqrt(bin_r(sensor, table)) / table.std_v  # m per V at each bin's mean voltage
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
