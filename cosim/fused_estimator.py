"""What a build fixes inside the fused estimator FMU, native (:func:`ikf.cosim.native_build.build_native_fused`)
or Python (:mod:`ikf.cosim.fused_estimator_slave`).

Each sensor's name (its FMU variables are ``NAME_voltage``, ``NAME_status``, ...,
``NAME.lag``), curve, noise table and default lag, and the filter's default Q, start and
prior variance (the Python FMU carries it as ``ikf_fmu.json``).
"""

from __future__ import annotations

import math
import re

from ikf.core.errors import CosimError, IkfError
from ikf.core.noise_table import NoiseTable
from ikf.core.sensor import SensorCurve

#: A sensor name becomes part of FMU variable names: an identifier.
NAME_PATTERN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def fused_config(sensors, params: dict) -> dict:
    """``ikf_fmu.json`` of a fused estimator FMU.

    Parameters
    ----------
    sensors : sequence of SensorChannel
        ``(name, sensor, table, lag_s)`` each, in update order.
    params : dict
        ``q_m2`` (default: the odometry model's error growth on the paper's scenario, as the
        one-sensor estimator), ``x0_m`` (default: the scenario's start), ``p0_m2`` (default
        (0.01 m)^2).

    Raises
    ------
    CosimError
        For no sensor, a name that is not an identifier or repeats, a lag that is not
        finite and >= 0, or a model whose noise table does not fit its curve.
    """
    from ikf.core.noise import pooled_r
    from ikf.core.scenarios import PaperScenario
    from ikf.estimation.study import default_q
    from ikf.models.rig import RigParams

    sensors = tuple(sensors)
    if not sensors:
        raise CosimError("a fused estimator FMU needs at least one sensor")
    specs, seen = [], set()
    for name, sensor, table, lag_s in sensors:
        if not isinstance(name, str) or not NAME_PATTERN.match(name):
            raise CosimError(f"sensor name {name!r} cannot name FMU variables: use letters, digits and _ "
                             "(not starting with a digit)")
        if name in seen:
            raise CosimError(f"sensor names must be unique, {name!r} repeats")
        seen.add(name)
        if not isinstance(sensor, SensorCurve) or not isinstance(table, NoiseTable):
            raise CosimError(f"sensor {name!r}: needs a SensorCurve and a NoiseTable, got "
                             f"{type(sensor).__name__} and {type(table).__name__}")
        try:
            lag = float(lag_s)
        except (TypeError, ValueError):
            lag = math.nan
        if not (math.isfinite(lag) and lag >= 0):
            raise CosimError(f"sensor {name!r}: the lag must be finite and >= 0 s, got {lag_s!r}")
        try:
            pooled_r(sensor, table)
        except IkfError as exc:
            raise CosimError(f"sensor {name!r}: {exc}") from None
        specs.append({"name": name, "sensor": sensor.to_dict(), "noise_table": table.to_dict(), "lag_s": lag})
    scenario = PaperScenario()
    q = params.get("q_m2")
    if q is None:
        q = default_q(RigParams(sensors[0][1], sensors[0][2]), scenario)
    return {"kind": "estimator", "sensors": specs, "q_m2": float(q), "x0_m": float(params.get("x0_m", scenario.start_m)),
            "p0_m2": float(params.get("p0_m2", 0.01 ** 2))}
