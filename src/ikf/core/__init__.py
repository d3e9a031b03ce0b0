"""The NumPy-only core of ikf: everything that runs inside a Python FMU.

The filter step (:mod:`~ikf.core.kalman`), the noise models (:mod:`~ikf.core.noise`), the
sensor curve (:mod:`~ikf.core.sensor`), the noise table (:mod:`~ikf.core.noise_table`),
the simulated readings, odometry, cart and scenario, and what every layer shares: the
errors (:mod:`~ikf.core.errors`) and the one shape/value checker (:mod:`~ikf.core.checks`).

Nothing here imports another ikf package, SciPy, python-control, CasADi, Numba or
matplotlib (CI checks it with import-linter), so :mod:`ikf.cosim.bundle` can copy these
modules into an FMU under a private name. This ``__init__`` imports nothing, by design.
"""
