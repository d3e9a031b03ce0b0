"""The project's own figures of a co-simulation: every estimate against the truth.

An *estimate* is an FMU with an ``x_hat`` output (the ikf estimator, or any FMU that
offers one); its metrics are those of ``ikf run`` (:mod:`ikf.estimation.metrics`).
"""

from __future__ import annotations

from types import MappingProxyType

import numpy as np

from ikf.core.errors import CosimError
from ikf.cosim.system import Signal, System


def estimate_names(system: System, units: dict) -> tuple[str, ...]:
    """The FMUs whose ``x_hat`` is an estimate: ``system.estimates``, else every FMU with that output."""
    if system.estimates is not None:
        return tuple(system.estimates)
    return tuple(n for n, u in units.items() if "x_hat" in u.variables and u.variables["x_hat"].causality == "output")


def estimate_metrics(system: System, units: dict, values: dict):
    """Metrics of every estimate against the truth, as ``ikf run`` computes them."""
    if system.truth is None:
        return None, None
    from ikf.estimation.metrics import compute_metrics

    signal: Signal = system.truth
    key = f"{signal.fmu}.{signal.var}"
    if key not in values:
        raise CosimError(f"truth {signal}: is not an output of {signal.fmu}")
    truth = signal.offset + signal.scale * values[key]
    metrics = {}
    for name in estimate_names(system, units):
        unit = units[name]
        steps = truth.size
        # Per-bin figures by the bin of the *reading*, as ikf.estimation.study's metrics: ``bin``
        # is the bin whose R was used, which for noise_mode 1 is the predicted position's.
        bins = values.get(f"{name}.reading_bin", values.get(f"{name}.bin", np.full(steps, -1.0))).astype(np.intp)
        observed = values.get(f"{name}.observed", np.ones(steps)).astype(bool)
        n_bins = sum(1 for v in unit.variables if v.startswith("std_v["))
        metrics[name] = compute_metrics(values[f"{name}.x_hat"], truth, bins, n_bins, observed)
        if "dead_reckoning" not in metrics and f"{name}.x_dr" in values:
            metrics["dead_reckoning"] = compute_metrics(values[f"{name}.x_dr"], truth, bins, n_bins,
                                                        np.zeros(steps, dtype=bool))
    return truth, MappingProxyType(metrics)
