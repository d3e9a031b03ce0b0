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


class EstimateTracker:
    """Every estimate's running :class:`~ikf.estimation.metrics.MetricSums` against the truth,
    fed chunk by chunk (the :class:`~ikf.cosim.master.Tracker` of ikf's own figures)."""

    def __init__(self, system: System, variables: Mapping[str, Mapping]):
        self.system = system
        self.names = estimate_names(system, variables)
        self.n_bins = {name: sum(1 for v in variables[name] if v.startswith("std_v[")) for name in self.names}
        # Dead reckoning as the first estimate with an x_dr output computes it.
        self.dead_reckoning = next((name for name in self.names if "x_dr" in variables[name]
                                    and variables[name]["x_dr"].causality == "output"), None)
        self.sums: dict = {}

    def add(self, values: Mapping[str, np.ndarray]) -> np.ndarray | None:
        """Take the next rows; return their truth, m (None without a truth)."""
        from ikf.estimation.metrics import add_sums, metric_sums

        signal: Signal | None = self.system.truth
        if signal is None:
            return None
        key = f"{signal.fmu}.{signal.var}"
        if key not in values:
            raise CosimError(f"truth {signal}: is not an output of {signal.fmu}")
        truth = signal.offset + signal.scale * values[key]
        steps = truth.size
        for name in self.names:
            # Per-bin figures by the bin of the *reading*, as ikf.estimation.study's metrics: ``bin``
            # is the bin whose R was used, which for noise_mode 1 is the predicted position's.
            bins = values.get(f"{name}.reading_bin", values.get(f"{name}.bin", np.full(steps, -1.0))).astype(np.intp)
            observed = values.get(f"{name}.observed", np.ones(steps)).astype(bool)
            n_bins = self.n_bins[name]
            parts = {name: metric_sums(values[f"{name}.x_hat"], truth, bins, n_bins, observed)}
            if name == self.dead_reckoning:
                parts["dead_reckoning"] = metric_sums(values[f"{name}.x_dr"], truth, bins, n_bins,
                                                      np.zeros(steps, dtype=bool))
            for label, part in parts.items():
                self.sums[label] = add_sums(self.sums.get(label), part)
        return truth

    def result(self) -> Mapping | None:
        """Metrics of every estimate (and ``dead_reckoning``) over the rows given, or None without a truth."""
        from ikf.estimation.metrics import metrics_from_sums

        if self.system.truth is None:
            return None
        return MappingProxyType({label: metrics_from_sums(sums) for label, sums in self.sums.items()})


class _Estimates:
    """The :class:`~ikf.cosim.master.Evaluation` of ikf's own figures."""

    problems = staticmethod(estimate_problems)
    tracker = EstimateTracker


ESTIMATES = _Estimates()


def run_with_metrics(system: System, **options) -> CosimResult:
    """:func:`~ikf.cosim.master.run_system` with every estimate measured against the truth
    (``options``: those of ``run_system``: ``output``, ``record``, ``workdir``, ...)."""
    return run_system(system, ESTIMATES, **options)
