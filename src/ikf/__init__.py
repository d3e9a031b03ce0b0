"""ikf: indirect Kalman filtering for a low-cost range sensor plus odometry.

One import root. The entry points an analysis script needs are here (from
:mod:`ikf.api`, imported on first use so that ``import ikf.core`` stays NumPy-only):
:func:`load_model`, :func:`calibrate`, :func:`save_model`, :func:`simulate`,
:func:`read_log`, :func:`replay`, :func:`tune`, :func:`gain_table`, :func:`build_fmu`,
:func:`run_system`, :func:`report`, and the error classes.

The subpackages follow the data flow: :mod:`ikf.core` (NumPy only: errors, checks,
sensor curve, noise table, noise models, the filter step; what runs inside an FMU),
:mod:`ikf.models` (calibration, built-in defaults, the rig as python-control blocks),
:mod:`ikf.estimation` (filter passes, the study, metrics, gain analysis),
:mod:`ikf.cosim` (FMUs and co-simulation), :mod:`ikf.reports` (figures and the PDF) and
:mod:`ikf.cli` (the command line, a thin layer over :mod:`ikf.api`).
"""

from ikf.version import __version__

_API = ("SensorModel", "load_model", "calibrate", "save_model", "simulate", "read_log", "replay",
        "FusedSensor", "replay_fused", "simulate_fused", "check_travel", "TuneResult", "tune", "tune_fused",
        "gain_table", "default_gain_q", "build_fmu", "run_system", "report")
_ERRORS = ("IkfError", "InputValueError", "InputTypeError", "NoiseTableError", "SensorModelError",
           "CalibrationError", "LogError", "ModelError", "CosimError", "ReportError")
__all__ = [*_API, *_ERRORS, "__version__"]


def __getattr__(name: str):
    if name in _API:
        from ikf import api

        return getattr(api, name)
    if name in _ERRORS:
        from ikf.core import errors

        return getattr(errors, name)
    raise AttributeError(f"module 'ikf' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
