"""Section 7 of the report: the co-simulation against the in-process run, and its FMUs.

Lays out :class:`~ikf.reports.content.Cosimulation` (from :mod:`ikf.cosim.setups`); imported only
when that is installed. The in-process reference is run 0 of the section 4 study, with the
estimator FMU's default update (``ikf run``'s, in volts; ``cosim.reference``): the
co-simulation's units draw the same noise streams (``noise_generators(seed, 0)``).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

from ikf.text import cm
from ikf.reports.figures import COLORS, PAD, first_run, legend
from ikf.reports.layout import PageWriter, Rect
from ikf.reports.tables import FILTER_LABELS, TableRows

#: Co-simulation variable -> (in-process quantity, unit) compared per estimator.
COMPARED = {"x_hat": "position estimate, m", "P": "posterior variance, m^2", "K": "gain"}


def _in_process(study, name: str) -> dict[str, np.ndarray]:
    """Run 0 of the study's ``name`` filter, in the co-simulation's variable names."""
    est = study.estimates[name]
    return {"x_hat": first_run(est.x_hat_m), "P": first_run(est.result.p_post), "K": first_run(est.result.gain)}


def estimator_names(result) -> tuple[str, ...]:
    """The co-simulated estimators that the study also ran."""
    return tuple(name for name in (result.system.estimates or ()) if name in FILTER_LABELS)


def comparison_rows(result, study) -> TableRows:
    """Largest differences co-simulation - in-process, and both runs' figures, per estimator."""
    rows = []
    for name in estimator_names(result):
        ref = _in_process(study, name)
        diffs = [float(np.nanmax(np.abs(result.values[f"{name}.{var}"] - ref[var]))) for var in COMPARED]
        cosim_metrics, study_metrics = result.metrics[name], study.filters[name].metrics
        rows.append([FILTER_LABELS[name]] + [f"{d:.2e}" for d in diffs]
                    + [cm(float(cosim_metrics.rmse_m)), cm(float(study_metrics.rmse_m[0])),
                       cm(float(cosim_metrics.mean_error_m), sign=True),
                       cm(float(study_metrics.mean_error_m[0]), sign=True)])
    return TableRows(["estimator", "max |dx_hat|\nm", "max |dP|\nm^2", "max |dK|\n", "RMSE cm\nco-sim",
                      "RMSE cm\nin-process", "mean error cm\nco-sim", "mean error cm\nin-process"], rows)


def identity_rows(identities) -> TableRows:
    """FMU instance, file, model name, FMI version and GUID."""
    return TableRows(["instance", "file", "model name", "FMI", "GUID"], [list(item) for item in identities])


def _depths(system) -> dict[str, int]:
    """Column of each FMU in the diagram: the longest chain of connections feeding it."""
    depth = {spec.name: 0 for spec in system.fmus}
    for _ in system.fmus:
        for c in system.connections:
            if c.src_fmu != c.dst_fmu:
                depth[c.dst_fmu] = max(depth[c.dst_fmu], depth[c.src_fmu] + 1)
    return depth


def system_diagram(system, identities) -> callable:
    """Figure: the FMUs as boxes in dependency columns, the connections as labelled arrows."""
    model = {item[0]: item[2] for item in identities}
    depth = _depths(system)
    columns: dict[int, list[str]] = {}
    for spec in system.fmus:
        columns.setdefault(depth[spec.name], []).append(spec.name)
    box_w, box_h = 1.7, 0.74

    def centre(name):
        col = depth[name]
        names = columns[col]
        return 3.3 * col, -1.1 * (names.index(name) - (len(names) - 1) / 2)

    def draw(fig: Figure, rect: Rect) -> None:
        ax = fig.add_axes(rect.inset(left_in=0.1, right_in=0.1, top_in=0.05, bottom_in=0.05))
        ax.set_axis_off()
        for spec in system.fmus:
            x, y = centre(spec.name)
            ax.add_patch(FancyBboxPatch((x - box_w / 2, y - box_h / 2), box_w, box_h,
                                        boxstyle="round,pad=0.02,rounding_size=0.08", fc="#eef3fa", ec="0.2", lw=0.8))
            ax.text(x, y + 0.17, spec.name, ha="center", va="center", fontsize=8, weight="bold", parse_math=False)
            # Model and file on lines of their own: "IkfEstimator (native C)" alone nearly fills a box.
            ax.text(x, y - 0.06, model.get(spec.name, ""), ha="center", va="center", fontsize=5.5, color="0.3",
                    parse_math=False)
            ax.text(x, y - 0.22, spec.path.name, ha="center", va="center", fontsize=5.5, color="0.3",
                    parse_math=False)
        incoming: dict[str, list] = {}
        outgoing: dict[str, list] = {}
        for c in system.connections:
            incoming.setdefault(c.dst_fmu, []).append(c)
            outgoing.setdefault(c.src_fmu, []).append(c)

        def anchor(name, items, c, side):
            x, y = centre(name)
            k, n = items.index(c), len(items)
            return x + side * box_w / 2, y + 0.45 * box_h * (1 - 2 * (k + 0.5) / n)

        for c in system.connections:
            start = anchor(c.src_fmu, outgoing[c.src_fmu], c, +1)
            end = anchor(c.dst_fmu, incoming[c.dst_fmu], c, -1)
            ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=7, lw=0.7, color="0.25",
                                         shrinkA=1, shrinkB=1))
            # Just before the arrow's head: arrows into one box arrive at distinct heights,
            # so their labels never sit on each other where arrows cross.
            ax.text(end[0] - 0.06, end[1], f"{c.src_var} → {c.dst_var}", fontsize=5.5, ha="right", va="center",
                    color="0.15", parse_math=False,
                    bbox=dict(boxstyle="square,pad=0.05", fc="white", ec="none", alpha=0.85))
        xs = [centre(s.name)[0] for s in system.fmus]
        ys = [centre(s.name)[1] for s in system.fmus]
        ax.set_xlim(min(xs) - box_w / 2 - 0.1, max(xs) + box_w / 2 + 0.1)
        ax.set_ylim(min(ys) - box_h / 2 - 0.15, max(ys) + box_h / 2 + 0.15)
        ax.set_aspect("equal", adjustable="box")

    return draw


def cosim_against_in_process(result, study) -> callable:
    """Figure: the co-simulated estimates over the in-process ones, and their difference."""
    names = estimator_names(result)

    def draw(fig: Figure, rect: Rect) -> None:
        gs = rect.inset(**PAD).gridspec(fig, 2, 1, hspace=0.4, height_ratios=[1.3, 1])
        ax, diff = fig.add_subplot(gs[0]), fig.add_subplot(gs[1], sharex=None)
        if result.truth is not None:
            ax.plot(result.time_s, 100 * result.truth, color=COLORS["truth"], lw=1.2, label="truth (rig FMU)")
        for name in names:
            ref = _in_process(study, name)
            ax.plot(result.time_s, 100 * result.values[f"{name}.x_hat"], color=COLORS[name], lw=1.6, alpha=0.6,
                    label=f"{FILTER_LABELS[name]}, co-simulated")
            ax.plot(study.log.time_s, 100 * ref["x_hat"], color="black", lw=0.5, ls=(0, (3, 3)),
                    label=f"{FILTER_LABELS[name]}, in-process" if name == names[0] else None)
            diff.plot(result.time_s, result.values[f"{name}.x_hat"] - ref["x_hat"], color=COLORS[name], lw=0.8,
                      label=FILTER_LABELS[name])
        ax.set_ylabel("distance / cm")
        ax.set_title("position estimates (in-process runs dashed)")
        legend(ax, loc="upper right", ncol=2)
        diff.set_xlabel("time / s")
        diff.set_ylabel("co-simulated - in-process / m")
        diff.set_title("difference of the position estimates")
        diff.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
        legend(diff, loc="upper right")

    return draw


def _native_sentence(identities) -> str:
    """Which units are native C FMUs (no Python inside) and which are Python FMUs, and why."""
    native = [item[0] for item in identities if item[2].endswith("(native C)")]
    python = [item[0] for item in identities if not item[2].endswith("(native C)")]
    text = (f"Native C FMUs, no Python inside: {', '.join(native) or 'none'} (the estimator's filter cycle "
            "is C that CasADi generated from the toolkit's filter statement, bit-identical to it).")
    if python:
        text += (f" Python FMUs: {', '.join(python)}, whose noise is NumPy's stream of that run; the native "
                 "sensor and odometry FMUs draw a counter-based stream instead (ikf.core.counter_noise) and "
                 "run this scenario with no Python FMU at all, but not with this run's noise.")
    return text


def write(writer: PageWriter, content) -> None:
    """Lay out section 7 (the writer is already on the section's first page)."""
    cosim, study = content.cosim, content.cosim.reference
    result = cosim.result
    system = result.system
    writer.paragraph(
        f"The paper's set-up as FMI {cosim.identities[0][3]} co-simulation units, run by the fixed-step master of "
        f"ikf.cosim.master on FMPy: {len(system.fmus)} FMU instances, {len(system.connections)} connections, "
        f"step {1000 * system.step_s:g} ms to {system.stop_s:g} s ({result.time_s.size} communication points). "
        f"The sensor and odometry units draw the noise of Monte Carlo run 0 of section 4 (seed "
        f"{study.config.seed}), so the estimator FMUs must reproduce that run of the in-process filter with "
        f"their default update ({study.config.update}, as in run and simulate: the FMU's update parameter). "
        + _native_sentence(cosim.identities))
    writer.figure(2.5, system_diagram(system, cosim.identities),
                  "The co-simulated system: FMU instances (name, model, file) and their connections "
                  "(output → input); columns follow the direct-feedthrough order.")
    writer.figure(3.8, cosim_against_in_process(result, study),
                  "Co-simulated run against the in-process run 0 of section 4: the position estimates and their "
                  "difference, the dead reckoning's last bits (the FMUs integrate the master's step h, the "
                  "in-process run the log's time steps); variance and gain agree to the bit (Table 16).")
    rows = comparison_rows(result, study)
    writer.table(rows.headers, rows.rows,
                 "Co-simulation against the in-process filter (run 0): largest differences of the estimate, "
                 "its variance and gain, and both runs' RMSE and mean error.")
    rows = identity_rows(cosim.identities)
    writer.table(rows.headers, rows.rows, "The FMUs' identity, read from their modelDescription.xml.",
                 left_columns=5)
