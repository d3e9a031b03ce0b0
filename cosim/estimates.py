"""The project's own figures of a co-simulation: every estimate against the truth.

An *estimate* is an FMU with an ``x_hat`` output (the ikf estimator, or any FMU that
offers one); its metrics are those of ``ikf run`` (:mod:`ikf.estimation.metrics`).
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Mapping

import numpy as np

from ikf.core.errors import CosimError
from ikf.cosim.master import CosimResult, run_system
from ikf.cosim.system import Signal, System


def estimate_names(system: System, variables: Mapping[str, Mapping]) -> tuple[str, ...]:
    """The FMUs whose ``x_hat`` is an estimate: ``system.estimates``, else every FMU with that output."""
    if system.estimates is not None:
        return tuple(system.estimates)
    return tuple(n for n, v in variables.items() if "x_hat" in v and v["x_hat"].causality == "output")


def estimate_problems(system: System, variables: Mapping[str, Mapping]) -> list[str]:
    """An estimate without ``x_hat``, or with an input left unconnected (it would run on its start value)."""
    problems = []
    if system.estimates is not None:
        for name in system.estimates:
            if "x_hat" not in variables[name]:
                problems.append(f"estimates: {name} has no output 'x_hat'")
    connected = {(c.dst_fmu, c.dst_var) for c in system.connections}
    for name in estimate_names(system, variables):
        missing = [v.name for v in variables[name].values()
                   if v.causality == "input" and (name, v.name) not in connected]
        if missing:
            problems.append(f"estimate {name}: input{'s' if len(missing) > 1 else ''} "
                            f"{', '.join(missing)} {'are' if len(missing) > 1 else 'is'} not connected "
                            f"(add e.g. [[connections]] from = \"FMU.OUTPUT\", to = \"{name}.{missing[0]}\")")
    return problems


def estimate_metrics(system: System, variables: Mapping[str, Mapping], values: Mapping[str, np.ndarray]):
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
    for name in estimate_names(system, variables):
        steps = truth.size
        # Per-bin figures by the bin of the *reading*, as ikf.estimation.study's metrics: ``bin``
        # is the bin whose R was used, which for noise_mode 1 is the predicted position's.
        bins = values.get(f"{name}.reading_bin", values.get(f"{name}.bin", np.full(steps, -1.0))).astype(np.intp)
        observed = values.get(f"{name}.observed", np.ones(steps)).astype(bool)
        n_bins = sum(1 for v in variables[name] if v.startswith("std_v["))
        metrics[name] = compute_metrics(values[f"{name}.x_hat"], truth, bins, n_bins, observed)
        if "dead_reckoning" not in metrics and f"{name}.x_dr" in values:
            metrics["dead_reckoning"] = compute_metrics(values[f"{name}.x_dr"], truth, bins, n_bins,
                                                        np.zeros(steps, dtype=bool))
    return truth, MappingProxyType(metrics)


class _Estimates:
    """The :class:`~ikf.cosim.master.Evaluation` of ikf's own figures."""

    problems = staticmethod(estimate_problems)
    evaluate = staticmethod(estimate_metrics)


ESTIMATES = _Estimates()


def run_with_metrics(system: System) -> CosimResult:
    """:func:`~ikf.cosim.master.run_system` with every estimate measured against the truth."""
    return run_system(system, ESTIMATES)
