"""Building the FMUs: the Python ones with pythonfmu, the native cart from C source.

:func:`build_fmu` is the one entry point. A Python FMU carries, as resources, its slave
script and a private copy of the modules that script imports (:mod:`ikf.core`, NumPy
only, and :mod:`ikf.cosim.fmu_support`), under a name that no host package can have
(:mod:`ikf.cosim.bundle`), plus ``ikf_fmu.json`` with what the build fixed (the sensor
curve, the noise table, default Q, R and start). The native cart (``cart_c``) is a source FMU
(``sources/cart.c`` on ``sources/fmi_shell.h``) whose binary is compiled here by FMPy's CMake project with the
system compiler; the sources stay in the FMU so that another platform can rebuild it.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
import shutil
import sys
import tempfile
import uuid
import zipfile
from pathlib import Path

from ikf.core.errors import CosimError
from ikf.cosim.bundle import stage_bundle
from ikf.cosim.fmu_support import CONFIG_FILE

HERE = Path(__file__).resolve().parent

#: FMU kinds and their slave script (None: the native C cart).
KINDS = {"estimator": None, "estimator_py": "estimator_slave.py", "sensor": "sensor_slave.py",
         "odometry": "odometry_slave.py", "rig": "rig_slave.py", "cart_c": None, "sensor_c": None,
         "odometry_c": None}
#: FMI versions each kind can be built for.
FMI_VERSIONS = {kind: (2, 3) if kind in ("estimator", "sensor_c", "odometry_c") else (2,) for kind in KINDS}
#: The estimator with several sensors (``sensors=``): the Python FMU's slave script, the build parameters.
FUSED_SCRIPT = "fused_estimator_slave.py"
FUSED_PARAMS = {"q_m2", "x0_m", "p0_m2", "q1", "drive_lag_s"}

#: Build-time parameters each kind accepts through ``**params``.
BUILD_PARAMS = {
    "estimator": {"q_m2", "r_m2", "x0_m", "p0_m2", "update", "q1", "drive_lag_s", "error_model", "drift_q_per_s"},
    "estimator_py": {"q_m2", "r_m2", "x0_m", "p0_m2", "update", "q1", "drive_lag_s", "error_model",
                     "drift_q_per_s"},
    "sensor": set(),
    "odometry": {"noise_std_mps", "bias_mps", "scale_error"},
    "rig": set(),
    "cart_c": set(),
    "sensor_c": set(),
    "odometry_c": {"noise_std_mps", "bias_mps", "scale_error"},
}
_CAPABILITIES = dict(canGetAndSetFMUstate=True, canSerializeFMUstate=True,
                     canHandleVariableCommunicationStepSize=True)


def build_fmu(kind: str, output_path, *, sensor=None, table=None, fmi: int = 2, sensors=None, **params) -> Path:
    """Build one FMU.

    Parameters
    ----------
    kind : {"estimator", "estimator_py", "sensor", "odometry", "rig", "cart_c", "sensor_c", "odometry_c"}
        ``sensor_c`` and ``odometry_c`` are the native sensor and odometry FMUs (their noise
        from :mod:`ikf.core.counter_noise`, not NumPy's streams). ``estimator`` is the native C estimator (:mod:`ikf.cosim.native_build`: no Python
        inside); ``estimator_py`` the same estimator as a Python FMU (the reference shell
        around :mod:`ikf.core`, for hosts without a C compiler).
    output_path : path-like
        The ``.fmu`` file to write (its folder must exist).
    sensor : SensorCurve, optional
    table : NoiseTable, optional
        The sensor model built into the estimator and sensor FMUs; default: the built-in
        SHARP GP2Y0A02YK0F and its default noise table.
    fmi : {2, 3}
        FMI version (3 for the native estimator, sensor and odometry only).
    sensors : sequence of SensorChannel, optional
        The estimator with several sensors: each ``(name, sensor, table, lag_s)``, its input
        named ``NAME_voltage``; replaces ``sensor`` and ``table``. ``estimator``: native C
        (:func:`ikf.cosim.native_build.build_native_fused`, FMI 2.0 or 3.0);
        ``estimator_py``: the Python FMU (:mod:`ikf.cosim.fused_estimator_slave`, FMI 2.0).
        Build parameters ``q_m2``, ``x0_m``, ``p0_m2``, ``q1`` and ``drive_lag_s`` (as the
        one-sensor estimator's).
    **params
        Build-time defaults: estimator ``q_m2`` (default: the odometry model's error
        growth on the paper's scenario), ``r_m2`` (default: the pooled R of the table),
        ``x0_m`` (default: the scenario's start), ``p0_m2`` (default (0.01 m)^2) and ``update``
        (the start of its ``update`` parameter, :data:`ikf.core.kalman.UPDATES`; default
        ``ikf run``'s, :data:`ikf.core.kalman.DEFAULT_UPDATE`), ``q1`` (the start of its ``q1``,
        default 0), ``drive_lag_s`` (the start of its ``drive_lag``, s, default 0), ``error_model``
        (the start of its ``error_model``, :data:`ikf.core.kalman.ERROR_MODELS`, default
        ``"random-walk"``) and ``drift_q_per_s`` (the start of its ``drift_q``, > 0; default the error
        model's :data:`~ikf.core.kalman.DRIFT_PRIORS`);
        odometry ``noise_std_mps``, ``bias_mps``, ``scale_error``.

    Returns
    -------
    Path
        ``output_path``.

    Raises
    ------
    CosimError
        For an unknown kind or build parameter, an unwritable output, or a failed build.
    """
    if kind not in KINDS:
        raise CosimError(f"unknown FMU kind {kind!r}; choose one of {', '.join(KINDS)}")
    if sensors is not None:
        if kind not in ("estimator", "estimator_py") or sensor is not None or table is not None:
            raise CosimError("several sensors (sensors=) go with the estimator FMU alone, without sensor= and table=")
        if kind == "estimator_py" and fmi != 2:
            raise CosimError(f"the Python estimator FMU with several sensors is built for FMI 2, not {fmi!r}")
        accepted = FUSED_PARAMS
    else:
        accepted = BUILD_PARAMS[kind]
    unknown = sorted(set(params) - accepted)
    if unknown:
        raise CosimError(f"the {kind} FMU has no build parameter {', '.join(map(repr, unknown))}; "
                         f"it accepts {', '.join(sorted(accepted)) or 'none'}")
    output = Path(output_path)
    if output.suffix != ".fmu":
        raise CosimError(f"{output}: an FMU file name must end in .fmu")
    if not output.parent.resolve().is_dir():
        raise CosimError(f"{output}: cannot write, folder {str(output.parent)!r} does not exist")
    if fmi not in FMI_VERSIONS[kind]:
        raise CosimError(f"the {kind} FMU is built for FMI {' or '.join(map(str, FMI_VERSIONS[kind]))}, not {fmi!r}")
    if kind == "cart_c":
        return _build_native_cart(output)
    if sensors is not None:
        from ikf.cosim.fused_estimator import fused_config

        config = {**fused_config(sensors, params), **_speed_starts(params)}
        if kind == "estimator":
            from ikf.cosim.native_build import build_native_fused

            return build_native_fused(output, config, fmi)
        return _build_python(kind, output, config, FUSED_SCRIPT)
    config = _config(kind, sensor, table, params)
    if kind == "estimator":
        from ikf.core.noise_table import NoiseTable
        from ikf.core.sensor import SensorCurve
        from ikf.cosim.native_build import build_native_estimator

        return build_native_estimator(output, config, SensorCurve.from_dict(config["sensor"]),
                                      NoiseTable.from_dict(config["noise_table"]), fmi)
    if kind in ("sensor_c", "odometry_c"):
        from ikf.core.noise_table import NoiseTable
        from ikf.core.sensor import SensorCurve
        from ikf.cosim.native_build import build_native_unit

        return build_native_unit(kind, output, config, SensorCurve.from_dict(config["sensor"]),
                                 NoiseTable.from_dict(config["noise_table"]), fmi)
    return _build_python(kind, output, config)


def _speed_starts(params: dict) -> dict:
    """The estimator FMUs' (one sensor or several) start values of ``q1`` and ``drive_lag``
    (``q1``, ``drive_lag_s``: default 0), checked."""
    starts = {}
    for name in ("q1", "drive_lag_s"):
        value = params.get(name, 0.0)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise CosimError(f"the estimator FMU's {name} must be a finite number >= 0, got {value!r}")
        starts[name] = float(value)
    return starts


def _config(kind: str, sensor, table, params: dict) -> dict:
    """What the build fixes inside the FMU (``ikf_fmu.json``)."""
    from ikf.models.defaults import default_noise_table, default_sensor

    sensor = default_sensor() if sensor is None else sensor
    table = default_noise_table() if table is None else table
    config = {"kind": kind, "sensor": sensor.to_dict(), "noise_table": table.to_dict()}
    if kind in ("estimator", "estimator_py"):
        from ikf.core.noise import pooled_r
        from ikf.estimation.study import default_q
        from ikf.models.rig import RigParams
        from ikf.core.scenarios import PaperScenario

        scenario = PaperScenario()
        config.update(q_m2=params.get("q_m2", None), r_m2=params.get("r_m2", None),
                      x0_m=params.get("x0_m", scenario.start_m), p0_m2=params.get("p0_m2", 0.01 ** 2))
        if config["q_m2"] is None:
            config["q_m2"] = default_q(RigParams(sensor, table), scenario)
        if config["r_m2"] is None:
            config["r_m2"] = pooled_r(sensor, table)
        from ikf.core.kalman import DEFAULT_UPDATE, UPDATES

        config["update"] = params.get("update", DEFAULT_UPDATE)
        if config["update"] not in UPDATES:
            raise CosimError(f"the estimator FMU's update must be one of {', '.join(UPDATES)}, "
                             f"got {config['update']!r}")
        config.update(_speed_starts(params))
        from ikf.core.kalman import ERROR_MODELS

        config["error_model"] = params.get("error_model", "random-walk")
        if config["error_model"] not in ERROR_MODELS:
            raise CosimError(f"the estimator FMU's error_model must be one of {', '.join(ERROR_MODELS)}, "
                             f"got {config['error_model']!r}")
        drift_q = params.get("drift_q_per_s")
        if drift_q is not None:
            if not (isinstance(drift_q, (int, float)) and math.isfinite(drift_q) and drift_q > 0):
                raise CosimError(f"the estimator FMU's drift_q_per_s must be a finite number > 0, got {drift_q!r}")
            config["drift_q_per_s"] = float(drift_q)
    elif kind in ("odometry", "odometry_c"):
        config["odometry"] = {k: float(params[k]) for k in BUILD_PARAMS["odometry"] if k in params}
    return config


def _build_python(kind: str, output: Path, config: dict, script: str | None = None) -> Path:
    from pythonfmu import FmuBuilder

    with tempfile.TemporaryDirectory(prefix=".ikf_fmu_", dir=output.parent) as tmp:
        stage = Path(tmp)
        bundle = stage_bundle(HERE / (script or KINDS[kind]), stage)
        # A GUID that is a digest of what the FMU carries: the same build, the same GUID.
        digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode())
        digest.update(bundle.digest.encode())
        config = dict(config, guid=str(uuid.UUID(bytes=digest.digest()[:16], version=5)))
        (stage / CONFIG_FILE).write_text(json.dumps(config, indent=1), encoding="utf-8")
        built = stage / "built" / output.name  # renamed into place once whole: no half-written FMU
        try:
            with _temporary_files_in(stage):  # pythonfmu stages its files with tempfile's default folder
                FmuBuilder.build_FMU(bundle.script, dest=built, project_files=[bundle.package, stage / CONFIG_FILE],
                                     **_CAPABILITIES)
            os.replace(built, output)
        except (OSError, ValueError, TypeError, KeyError, ImportError) as exc:
            raise CosimError(f"building the {kind} FMU failed: {exc}") from exc
        finally:
            # pythonfmu imported the staged script (and so the private package) from the
            # stage's folder: forget them, the folder is about to go.
            if str(stage) in sys.path:
                sys.path.remove(str(stage))
            for name in [m for m in sys.modules if m == bundle.script.stem or m.split(".")[0] == bundle.name]:
                del sys.modules[name]
    return output


def _build_native_cart(output: Path) -> Path:
    from fmpy.build import build_platform_binary

    import subprocess

    # Absolute: CMake runs with its own working folder and reads the sources by this path.
    with tempfile.TemporaryDirectory(prefix=".ikf_cart_", dir=output.parent.resolve()) as tmp:
        unzipped = Path(tmp) / "fmu"
        (unzipped / "sources").mkdir(parents=True)
        shutil.copy2(HERE / "native" / "modelDescription.xml", unzipped / "modelDescription.xml")
        for name in ("cart.c", "fmi_shell.h"):
            shutil.copy2(HERE / "native" / name, unzipped / "sources" / name)
        build_dir = Path(tmp) / "build"
        build_dir.mkdir()
        transcript = Path(tmp) / "cmake.log"
        try:
            with _captured_output(transcript):  # -pipe: no compiler files in the system's temporary folder
                build_platform_binary(unzipped, build_dir=build_dir,
                                      cmake_options={"CMAKE_C_FLAGS:STRING": "-O2 -pipe"})
        except (OSError, subprocess.CalledProcessError) as exc:
            raise CosimError(f"compiling the native cart FMU failed (needs cmake and a C compiler): "
                             f"{str(exc).rstrip('.')}{_tail(transcript)}") from exc
        built = Path(tmp) / output.name  # renamed into place once whole: no half-written FMU
        with zipfile.ZipFile(built, "w", zipfile.ZIP_DEFLATED) as archive:
            for path in sorted(unzipped.rglob("*")):
                if path.is_file():
                    archive.write(path, path.relative_to(unzipped).as_posix())
        os.replace(built, output)
    return output


@contextlib.contextmanager
def _temporary_files_in(folder: Path):
    """Make :mod:`tempfile`'s default folder ``folder`` for the block (for pythonfmu's builder,
    which stages the FMU there), so that a build writes nothing outside its output's folder."""
    saved = tempfile.tempdir
    tempfile.tempdir = str(folder)
    try:
        yield
    finally:
        tempfile.tempdir = saved


@contextlib.contextmanager
def _captured_output(path: Path):
    """Send this process's stdout and stderr (file descriptors 1 and 2, which CMake inherits) to ``path``."""
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(path, "wb") as sink:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            try:
                with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                    yield
            finally:
                for stream in (sys.stdout, sys.stderr):
                    stream.flush()
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)


def _tail(path: Path, lines: int = 5) -> str:
    """The last non-blank lines of a build transcript, on one line (`` | `` between them)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""
    last = [line.strip() for line in text.splitlines() if line.strip()][-lines:]
    return ("; build output ends: " + " | ".join(last)) if last else ""


def fmu_identity(path) -> dict:
    """``{"model_name", "fmi_version", "guid", "native"}`` of an FMU, from its modelDescription;
    ``native``: the FMU carries no Python (a compiled binary, no ``.py`` resource).

    Raises
    ------
    CosimError
        If the file is missing or not an FMU.
    """
    from fmpy import read_model_description

    path = Path(path)
    if not path.is_file():
        raise CosimError(f"{path}: no such FMU file")
    try:
        description = read_model_description(str(path), validate=False)
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except Exception as exc:  # noqa: BLE001 - FMPy raises plain exceptions for any unreadable archive
        raise CosimError(f"{path}: not a readable FMU ({exc})") from None
    native = not any(name.endswith(".py") for name in names) and any(name.startswith("binaries/") for name in names)
    return {"model_name": description.modelName, "fmi_version": description.fmiVersion,
            "guid": description.guid, "native": native}
