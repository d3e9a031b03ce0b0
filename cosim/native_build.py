"""Building the native estimator FMUs: generated C, the hand-written shell, compiled here.

:func:`build_native_estimator` (one sensor) and :func:`build_native_fused` (several)
write an FMI 2.0 or FMI 3.0 co-simulation FMU with no Python inside: ``sources/`` holds
the FMU shell (``native/estimator.c`` or ``native/fused_estimator.c`` over the shared
``native/estimator_shell.h/.inc``, plus ``native/estimator_fmi3.inc`` for FMI 3.0), the
filter cycle CasADi generated from
:mod:`ikf.core.kalman` and the sensor model (:func:`ikf.estimation.codegen.generate_estimator_c`)
and ``ikf_model.h`` with the value references, start values and constants of this build
(both written here, from :data:`variables` so the model description and the C agree);
the linux64 binary is compiled with the system C compiler (``cc``), without
floating-point contraction, so that it computes what the NumPy statement computes. FMI
3.0's ``buildDescription.xml`` says how to compile the sources elsewhere.

:func:`build_native_unit` writes the native sensor and odometry FMUs the same way (FMI 2.0
or 3.0): ``native/noise_unit.c`` on the FMI shell ``native/fmi_shell.h`` (shared with the
native cart), with CasADi's code of the sensor model and the odometry.

The variables, units, parameters, noise modes and outputs are those of the Python
estimator FMUs (:mod:`ikf.cosim.estimator_slave`, :mod:`ikf.cosim.fused_estimator_slave`);
a bad parameter makes
``ExitInitializationMode`` (or, for a tunable one set later, ``DoStep``) return Error with
a log message naming it.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import os
import subprocess
import tempfile
import uuid
import zipfile
from pathlib import Path
from typing import NamedTuple
from xml.sax.saxutils import quoteattr

from ikf.core.errors import CosimError
from ikf.core.noise import CONTINUOUS_BINS
from ikf.core.kalman import DEFAULT_GATE, DEFAULT_UPDATE, UPDATES
from ikf.cosim.fmu_support import (DRIFT_OUTPUT_TEXT, DRIFT_PRIORS, DRIFT_Q_TEXT, DRIVE_LAG_TEXT, ERROR_MODEL_TEXT,
                                   ERROR_MODELS, NOISE_MODE_TEXT, P_DRIFT0_TEXT, Q1_TEXT, UNITS, UPDATE_TEXT,
                                   drift_q_start, fit_parameters)

HERE = Path(__file__).resolve().parent
MODEL_IDENTIFIER = "IkfEstimator"
#: Compiler flags: C99, optimised, no fused multiply-add (the generated arithmetic must
#: round as NumPy's does).
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-ffp-contract=off")
#: Binary folder of this platform per FMI version.
PLATFORM = {2: "linux64", 3: "x86_64-linux"}


class Variable(NamedTuple):
    """One variable of the estimator FMU (value references are unique across types)."""

    name: str
    kind: str  # "Real", "Integer", "Boolean"
    causality: str
    variability: str
    unit: str | None
    start: float | int | None
    description: str
    vr: int


def variables(n_bins: int, config: dict) -> list[Variable]:
    """The estimator's variables in value-reference order (the C shell's layout).

    Reals first (inputs, parameters, the table's bins, outputs), then the integers, then
    the Boolean ``observed``: ``ikf_model.h`` numbers them the same way.
    """
    table = config["noise_table"]
    real = [("v_odo", "input", "continuous", "m/s", 0.0, "odometry velocity"),
            ("ir_voltage", "input", "continuous", "V", 0.0, "IR sensor output voltage"),
            ("Q", "parameter", "tunable", "m2", float(config["q_m2"]), "process noise variance per step (> 0)"),
            ("q1", "parameter", "tunable", None, float(config.get("q1", 0.0)), Q1_TEXT),
            ("R_const", "parameter", "tunable", "m2", float(config["r_m2"]),
             "constant measurement noise variance (> 0)"),
            ("gate", "parameter", "tunable", None, DEFAULT_GATE,
             "innovation gate: chi-square threshold on the normalised innovation squared (0 = off)"),
            ("x0", "parameter", "fixed", "m", float(config["x0_m"]),
             "start of dead reckoning (distance from the sensor)"),
            ("P0", "parameter", "fixed", "m2", float(config["p0_m2"]),
             "prior variance of the error at the start (> 0)"),
            ("err0", "parameter", "fixed", "m", 0.0, "prior error estimate at the start"),
            ("drive_lag", "parameter", "fixed", "s", float(config.get("drive_lag_s", 0.0)), DRIVE_LAG_TEXT),
            ("drift_q", "parameter", "tunable", None, drift_q_start(config), DRIFT_Q_TEXT),
            ("P_drift0", "parameter", "fixed", None, 0.0, P_DRIFT0_TEXT)]
    for name, values, what in (("edges_v", table["edges_v"], "bin edge (strictly increasing)"),
                               ("mean_v", table["mean_v"], "bin mean voltage"),
                               ("std_v", table["std_v"], "bin voltage noise std (> 0)")):
        real += [(f"{name}[{i}]", "parameter", "tunable", "V", float(v), f"{what} {i}") for i, v in enumerate(values)]
    real += [(name, "parameter", "tunable", unit, start, text) for name, unit, start, text in fit_parameters(table)]
    real += [("x_hat", "output", "discrete", "m", None, "corrected position x_dr - err_hat"),
             ("err_hat", "output", "discrete", "m", None, "error estimate after the update"),
             ("P", "output", "discrete", "m2", None, "error variance after the update"),
             ("K", "output", "discrete", None, None, "Kalman gain (0 on a missed observation)"),
             ("innovation", "output", "discrete", "m", None, "z - prior error (NaN if missed)"),
             ("x_dr", "output", "discrete", "m", None, "dead-reckoned position"),
             ("ir_distance", "output", "discrete", "m", None, "IR distance from the inverse curve (NaN if missed)"),
             ("R", "output", "discrete", "m2", None, "measurement noise variance used (NaN if missed)"),
             ("drift", "output", "discrete", None, None, DRIFT_OUTPUT_TEXT),
             ("P_drift", "output", "discrete", None, None, "the drift's variance after the update (NaN: error_model 0)")]
    integer = [("noise_mode", "parameter", "tunable", None, 1, NOISE_MODE_TEXT),
               ("accept", "parameter", "tunable", None, 1,
                "0: use a reading that lies in the table's span (the paper's rule); 1: use the sensor when the "
                "predicted position lies in the span, fold-back resolved by the prediction"),
               ("update", "parameter", "tunable", None, UPDATES.index(config.get("update", DEFAULT_UPDATE)),
                UPDATE_TEXT),
               ("error_model", "parameter", "fixed", None, ERROR_MODELS.index(config.get("error_model", "random-walk")),
                ERROR_MODEL_TEXT),
               ("bin", "output", "discrete", None, None, "active voltage bin (whose R was used), -1 if missed"),
               ("reading_bin", "output", "discrete", None, None, "voltage bin of the reading, -1 if missed"),
               ("status", "output", "discrete", None, None,
                "0 used, 1 missed, 2 not observable by prediction, 3 off the branch while predicted inside, "
                "4 fold-back resolved, 5 rejected by the gate")]
    boolean = [("observed", "output", "discrete", None, None, "whether the reading was used")]
    return _numbered((("Real", real), ("Integer", integer), ("Boolean", boolean)))


def _numbered(groups) -> list[Variable]:
    """The variables of ``(kind, rows)`` groups numbered in order (value references unique across types)."""
    rows = [(kind, row) for kind, group in groups for row in group]
    return [Variable(row[0], kind, *row[1:], vr=vr) for vr, (kind, row) in enumerate(rows)]


def _c_name(name: str) -> str:
    return name.split("[")[0].upper()


def model_header(n_bins: int, config: dict, guid: str, functions: dict, sensor) -> str:
    """``ikf_model.h``: the value references, start values and sizes the shell uses."""
    var = variables(n_bins, config)
    real = [v for v in var if v.kind == "Real"]
    inputs = [v for v in real if v.causality != "output"]
    ints = [v for v in var if v.kind == "Integer"]
    lines = ["/* Written by ikf.cosim.native_build for one build of the estimator FMU. */",
             "#ifndef IKF_MODEL_H", "#define IKF_MODEL_H", f"#define IKF_GUID \"{guid}\"",
             f"#define IKF_N_BINS {n_bins}", f"#define IKF_N_REAL_IN {len(inputs)}", f"#define IKF_N_REAL {len(real)}",
             f"#define IKF_N_INT_IN {sum(v.causality != 'output' for v in ints)}"]
    seen = set()
    for v in var:
        c = _c_name(v.name)
        if c not in seen:  # arrays: the first element's reference
            seen.add(c)
            lines.append(f"#define IKF_VR_{c} {v.vr}")
    lines.append(f"#define IKF_VR_TIME {len(var)}")
    lines += ["#define IKF_INT_NOISE_MODE 0", "#define IKF_INT_ACCEPT 1", "#define IKF_INT_UPDATE 2",
              "#define IKF_INT_ERROR_MODEL 3",
              f"#define IKF_DRIFT_P0_SCALE {DRIFT_PRIORS['scale'][1] ** 2!r}",
              f"#define IKF_DRIFT_P0_BIAS {DRIFT_PRIORS['bias'][1] ** 2!r}",
              "#define IKF_REAL_START {" + ", ".join(repr(float(v.start)) for v in inputs) + "}",
              "#define IKF_INT_START {" + ", ".join(str(int(v.start)) for v in ints if v.causality != "output") + "}"]
    v_lo, v_hi = sensor.voltage_span_v
    lines += [f"#define IKF_V_BRANCH_LO {v_lo!r}", f"#define IKF_V_BRANCH_HI {v_hi!r}"]
    # The continuous R rule (noise mode 3): the fit's coefficients, its fine bins (0: no fit, no mode 3).
    n_fit = sum(name.startswith("fit_coefficients[") for name, *_ in fit_parameters(config["noise_table"]))
    lines += [f"#define IKF_N_FIT {n_fit}", f"#define IKF_N_FIT_BINS {CONTINUOUS_BINS if n_fit else 0}"]
    lines += [f"#define IKF_{k} {v}" for k, v in _work_sizes(functions.values()).items()] + ["#endif", ""]
    return "\n".join(lines)


def _attributes(**items) -> str:
    return " ".join(f"{k}={quoteattr(str(v))}" for k, v in items.items() if v is not None)


def _start(v: Variable) -> str | None:
    if v.start is None:
        return None
    if v.kind == "Boolean":
        return "true" if v.start else "false"
    return repr(float(v.start)) if v.kind == "Real" else str(int(v.start))


_DESCRIPTION = ("Indirect (error-state) Kalman filter for an IR range sensor plus odometry, with constant or "
                "voltage-binned measurement noise (native C, generated by CasADi from ikf's filter)")


def _common(identifier: str, description: str) -> dict:
    return dict(modelName=identifier, description=description, author="ikf developers",
                generationTool="ikf cosim.native_build (CasADi-generated C, compiled with the system compiler)",
                variableNamingConvention="structured")


def _unit_lines(units, status: str) -> list[str]:
    lines = ["  <UnitDefinitions>"]
    for u in units:
        if u not in UNITS:  # a ranger's own unit (cm, us, ...): declared, without SI base units
            lines.append(f"    <Unit name={quoteattr(u)}/>")
            continue
        base = " ".join(f'{k}="{e}"' for k, e in UNITS[u].items())
        lines.append(f"    <Unit name={quoteattr(u)}><BaseUnit {base}/></Unit>")
    return lines + ["  </UnitDefinitions>", "  <LogCategories>",
                    f'    <Category name="logStatusError" description="Log messages with {status} status."/>',
                    '    <Category name="logAll" description="Every other log message."/>', "  </LogCategories>",
                    '  <DefaultExperiment startTime="0" stepSize="0.01"/>']


def fmi2_description(identifier: str, description: str, guid: str, var: list[Variable], sources: list[str],
                     feedthrough: dict[str, str]) -> str:
    """An FMI 2.0 co-simulation modelDescription.xml of a native FMU.

    ``feedthrough`` maps each output with direct feedthrough to the input it depends on
    (or a list of them).
    """
    index = {v.name: i for i, v in enumerate(var, start=1)}
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f"<fmiModelDescription {_attributes(fmiVersion='2.0', guid=guid, **_common(identifier, description))} "
             "numberOfEventIndicators=\"0\">",
             f"  <CoSimulation {_attributes(modelIdentifier=identifier)} needsExecutionTool=\"false\" "
             "canHandleVariableCommunicationStepSize=\"true\" canInterpolateInputs=\"false\" "
             "maxOutputDerivativeOrder=\"0\" canRunAsynchronuously=\"false\" "
             "canBeInstantiatedOnlyOncePerProcess=\"false\" canNotUseMemoryManagementFunctions=\"true\" "
             "canGetAndSetFMUstate=\"true\" canSerializeFMUstate=\"true\" providesDirectionalDerivative=\"false\">",
             "    <SourceFiles>"]
    lines += [f"      <File name={quoteattr(s)}/>" for s in sources if s.endswith(".c")]
    lines += ["    </SourceFiles>", "  </CoSimulation>"]
    lines += _unit_lines(sorted({v.unit for v in var if v.unit}), "fmi2Error") + ["  <ModelVariables>"]
    for v in var:
        initial = "calculated" if v.causality == "output" else "exact" if v.causality == "parameter" else None
        head = _attributes(name=v.name, valueReference=v.vr, description=v.description, causality=v.causality,
                           variability=v.variability, initial=initial)
        lines.append(f"    <ScalarVariable {head}><{v.kind} {_attributes(unit=v.unit, start=_start(v))}/>"
                     "</ScalarVariable>")
    lines += ["  </ModelVariables>", "  <ModelStructure>", "    <Outputs>"]
    outputs = [v for v in var if v.causality == "output"]
    for v in outputs:
        deps = " ".join(str(index[name]) for name in _inputs_of(feedthrough, v.name))
        lines.append(f'      <Unknown index="{index[v.name]}" dependencies="{deps}"/>')
    lines += ["    </Outputs>", "    <InitialUnknowns>"]
    lines += [f'      <Unknown index="{index[v.name]}"/>' for v in outputs]
    lines += ["    </InitialUnknowns>", "  </ModelStructure>", "</fmiModelDescription>", ""]
    return "\n".join(lines)


def _inputs_of(feedthrough: dict, output: str) -> list[str]:
    deps = feedthrough.get(output, [])
    return [deps] if isinstance(deps, str) else list(deps)


def fmi3_description(identifier: str, description: str, guid: str, var: list[Variable],
                     feedthrough: dict) -> str:
    """An FMI 3.0 co-simulation modelDescription.xml of a native estimator (``time`` after ``var``).

    ``feedthrough`` as :func:`fmi2_description`'s.
    """
    vr = {v.name: v.vr for v in var}
    common = _common(identifier, description)
    units = sorted({v.unit for v in var if v.unit} | {"s"})
    lines = ['<?xml version="1.0" encoding="UTF-8"?>']
    token = "{" + guid.strip("{}") + "}"
    lines.append(f"<fmiModelDescription {_attributes(fmiVersion='3.0', instantiationToken=token, **common)}>")
    lines.append(f"  <CoSimulation {_attributes(modelIdentifier=identifier)} "
                 "canHandleVariableCommunicationStepSize=\"true\" canGetAndSetFMUState=\"true\" "
                 "canSerializeFMUState=\"true\" providesIntermediateUpdate=\"false\" "
                 "hasEventMode=\"false\" canReturnEarlyAfterIntermediateUpdate=\"false\"/>")
    lines += _unit_lines(units, "fmi3Error") + ["  <ModelVariables>"]
    tag = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}
    lines.append(f'    <Float64 name="time" valueReference="{len(var)}" causality="independent" '
                 'variability="continuous" unit="s" description="simulation time"/>')
    for v in var:
        initial = "calculated" if v.causality == "output" else "exact" if v.causality == "parameter" else None
        lines.append(f"    <{tag[v.kind]} " + _attributes(
            name=v.name, valueReference=v.vr, description=v.description, causality=v.causality,
            variability=v.variability, initial=initial, unit=v.unit, start=_start(v)) + "/>")
    lines += ["  </ModelVariables>", "  <ModelStructure>"]
    outputs = [v for v in var if v.causality == "output"]
    for v in outputs:
        deps = " ".join(str(vr[name]) for name in _inputs_of(feedthrough, v.name))
        lines.append(f'    <Output valueReference="{v.vr}" dependencies="{deps}"/>')
    for v in outputs:
        lines.append(f'    <InitialUnknown valueReference="{v.vr}"/>')
    lines += ["  </ModelStructure>", "</fmiModelDescription>", ""]
    return "\n".join(lines)


def model_description(n_bins: int, config: dict, guid: str, fmi: int, sources: list[str]) -> str:
    """The modelDescription.xml of the estimator FMU for FMI ``fmi`` (2 or 3)."""
    var = variables(n_bins, config)
    feed = {v.name: "ir_voltage" for v in var if v.causality == "output" and v.name != "x_dr"}
    if fmi == 2:
        return fmi2_description(MODEL_IDENTIFIER, _DESCRIPTION, guid, var, sources, feed)
    return fmi3_description(MODEL_IDENTIFIER, _DESCRIPTION, guid, var, feed)


def build_description(sources: list[str], identifier: str = MODEL_IDENTIFIER, defines=("IKF_FMI3",)) -> str:
    """FMI 3.0's ``sources/buildDescription.xml``: compile every .c file with these defines."""
    files = "\n".join(f"      <SourceFile name={quoteattr(s)}/>" for s in sources if s.endswith(".c"))
    definitions = "".join(f"      <PreprocessorDefinition name={quoteattr(d)}/>\n" for d in defines)
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<fmiBuildDescription fmiVersion="3.0">\n'
            f'  <BuildConfiguration modelIdentifier="{identifier}" '
            'description="C99; link with the math library (-lm); no floating-point contraction (-ffp-contract=off)">\n'
            f'    <SourceFileSet language="C99" compiler="cc" compilerOptions="-O2 -ffp-contract=off">\n{files}\n'
            f'{definitions}'
            '    </SourceFileSet>\n    <Library name="m"/>\n  </BuildConfiguration>\n</fmiBuildDescription>\n')


def _headers() -> Path:
    import fmpy

    return Path(fmpy.__file__).resolve().parent / "c-code"


def build_native_estimator(output: Path, config: dict, sensor, table, fmi: int = 2) -> Path:
    """Write the native estimator FMU (FMI ``fmi``: 2 or 3) to ``output``.

    Parameters
    ----------
    output : Path
    config : dict
        What the build fixed (``ikf.cosim.build``'s configuration: ``q_m2``, ``r_m2``,
        ``x0_m``, ``p0_m2``, ``noise_table``).
    sensor : SensorCurve
    table : NoiseTable
    fmi : {2, 3}

    Raises
    ------
    CosimError
        If there is no C compiler or the compilation fails (with the compiler's message).
    """
    from ikf.estimation.codegen import generate_estimator_c

    var = variables(table.n_bins, config)
    feed = {v.name: "ir_voltage" for v in var if v.causality == "output" and v.name != "x_dr"}
    return _build_estimator(output, config, fmi, MODEL_IDENTIFIER, _DESCRIPTION, "estimator.c", var, feed,
                            lambda src: generate_estimator_c(src, sensor, table.n_bins, fit=table.continuous),
                            lambda guid, functions: model_header(table.n_bins, config, guid, functions, sensor))


def _build_estimator(output: Path, config: dict, fmi: int, identifier: str, description: str, model_source: str,
                     var: list[Variable], feedthrough: dict, generate, header) -> Path:
    """Generate, describe, compile and pack a native estimator FMU (the one-sensor or the fused one).

    ``generate(folder)`` writes the generated C there (a :class:`~ikf.estimation.codegen.GeneratedEstimator`);
    ``header(guid, functions)`` is the text of ``ikf_model.h``.
    """
    if fmi not in (2, 3):
        raise CosimError(f"the native estimator FMU is built for FMI 2 or 3, not {fmi!r}")
    with tempfile.TemporaryDirectory(prefix=".ikf_native_", dir=output.parent) as tmp:
        root = Path(tmp) / "fmu"
        src = root / "sources"
        src.mkdir(parents=True)
        generated = generate(src)
        _copy_shell(src, model_source, fmi)
        digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode())
        for path in sorted(src.iterdir()):
            digest.update(path.name.encode() + path.read_bytes())
        digest.update(str(fmi).encode())
        guid = "{" + str(uuid.UUID(bytes=digest.digest()[:16], version=5)) + "}"
        (src / "ikf_model.h").write_text(header(guid, generated.functions), encoding="utf-8")
        sources = sorted(p.name for p in src.iterdir())
        text = (fmi2_description(identifier, description, guid, var, sources, feedthrough) if fmi == 2 else
                fmi3_description(identifier, description, guid, var, feedthrough))
        (root / "modelDescription.xml").write_text(text, encoding="utf-8")
        if fmi == 3:
            (src / "buildDescription.xml").write_text(build_description(sources, identifier), encoding="utf-8")
        _compile_and_pack(root, identifier, fmi, [model_source, generated.source.name],
                          ["-DIKF_FMI3"] if fmi == 3 else [], output)
    return output


def _work_sizes(functions) -> dict:
    """The generated functions' largest work memory (the shell's arrays)."""
    functions = list(functions)
    return {"ARG": max(f.sz_arg() for f in functions), "RES": max(f.sz_res() for f in functions),
            "IW": max(1, max(f.sz_iw() for f in functions)), "WORK": max(1, max(f.sz_w() for f in functions))}


# -- the fused estimator: several sensors -------------------------------------------------------
FUSED_IDENTIFIER = "IkfFusedEstimator"
_FUSED_DESCRIPTION = ("Indirect (error-state) Kalman filter fusing several range sensors with odometry, each sensor "
                      "with its own calibrated noise, gate and lag (native C, generated by CasADi from ikf's filter)")
#: Samples of the dead-reckoned position the fused FMU keeps for the sensors' lags.
HISTORY = 4096


def fused_variables(config: dict) -> list[Variable]:
    """The fused estimator's variables in value-reference order (the C shell's layout).

    The names, units, starts and descriptions of the Python fused FMU
    (:mod:`ikf.cosim.fused_estimator_slave`); Reals first (inputs and parameters, then the
    outputs, each per-sensor quantity for every sensor in turn), then the integers.
    """
    from ikf.core.sensor import SensorCurve
    from ikf.cosim.fmu_support import FUSED_NOISE_MODE_TEXT, FUSED_SENSOR_OUTPUTS, Q1_TEXT, fused_input_text

    sensors = config["sensors"]
    curves = [SensorCurve.from_dict(spec["sensor"]) for spec in sensors]
    real = [("v_odo", "input", "continuous", "m/s", 0.0, "odometry velocity")]
    real += [(f"{spec['name']}_voltage", "input", "continuous", curve.unit, 0.0, fused_input_text(spec["name"], curve))
             for spec, curve in zip(sensors, curves)]
    real += [("Q", "parameter", "tunable", "m2", float(config["q_m2"]), "process noise variance per step (> 0)"),
             ("q1", "parameter", "tunable", None, float(config.get("q1", 0.0)), Q1_TEXT),
             ("gate", "parameter", "tunable", None, DEFAULT_GATE,
              "innovation gate of every sensor: chi-square threshold on the normalised innovation squared (0 = off)"),
             ("x0", "parameter", "fixed", "m", float(config["x0_m"]), "start of dead reckoning (distance from the sensors)"),
             ("P0", "parameter", "fixed", "m2", float(config["p0_m2"]), "prior variance of the error at the start (> 0)"),
             ("err0", "parameter", "fixed", "m", 0.0, "prior error estimate at the start")]
    real += [(f"{spec['name']}.lag", "parameter", "fixed", "s", float(spec["lag_s"]),
              f"sensor {spec['name']} reads the position this long ago, s (>= 0)") for spec in sensors]
    real += [("drive_lag", "parameter", "fixed", "s", float(config.get("drive_lag_s", 0.0)), DRIVE_LAG_TEXT)]
    real += [("x_hat", "output", "discrete", "m", None, "corrected position x_dr - err_hat"),
             ("err_hat", "output", "discrete", "m", None, "error estimate after the step's updates"),
             ("P", "output", "discrete", "m2", None, "error variance after the step's updates"),
             ("x_dr", "output", "discrete", "m", None, "dead-reckoned position")]
    outputs = {suffix: (unit, text) for suffix, _, unit, text in FUSED_SENSOR_OUTPUTS}
    for suffix in ("R", "K", "innovation"):
        unit, text = outputs[suffix]
        real += [(f"{spec['name']}_{suffix}", "output", "discrete", unit, None, f"sensor {spec['name']}: {text}")
                 for spec in sensors]
    integer = [("noise_mode", "parameter", "tunable", None, 1, FUSED_NOISE_MODE_TEXT),
               ("accept", "parameter", "tunable", None, 1,
                "0: use a reading that lies in its table's span (the paper's rule); 1: use a sensor when the predicted "
                "position lies in its span, fold-back resolved by the prediction")]
    integer += [(f"{spec['name']}_status", "output", "discrete", None, None, f"sensor {spec['name']}: "
                 f"{outputs['status'][1]}") for spec in sensors]
    return _numbered((("Real", real), ("Integer", integer)))


def _fused_feedthrough(config: dict) -> dict:
    """Each output's inputs: the state's all the sensors', a sensor's those before it and its own."""
    inputs = [f"{spec['name']}_voltage" for spec in config["sensors"]]
    feed = {name: inputs for name in ("x_hat", "err_hat", "P")}
    for s, spec in enumerate(config["sensors"]):
        for suffix in ("status", "R", "K", "innovation"):
            feed[f"{spec['name']}_{suffix}"] = inputs[:s + 1]
    return feed


def _c_string(text: str | None) -> str:
    return "NULL" if text is None else json.dumps(text)


def fused_header(config: dict, guid: str, functions: dict, modes, problems) -> str:
    """``ikf_model.h`` of a fused build: value references, starts, sensor names, the generated cycles."""
    var = fused_variables(config)
    names = [spec["name"] for spec in config["sensors"]]
    n = len(names)
    real = [v for v in var if v.kind == "Real"]
    inputs = [v for v in real if v.causality != "output"]
    first = {name: next(v.vr for v in var if v.name == name) for name in
             ("v_odo", "Q", "q1", "gate", "x0", "P0", "err0", "drive_lag", "x_hat", "err_hat", "P", "x_dr", "noise_mode", "accept")}
    first.update({"voltage": first["v_odo"] + 1, "lag": first["err0"] + 1, "R": first["x_dr"] + 1,
                  "K": first["x_dr"] + 1 + n, "innovation": first["x_dr"] + 1 + 2 * n, "status": first["accept"] + 1})
    lines = ["/* Written by ikf.cosim.native_build for one build of the fused estimator FMU. */",
             "#ifndef IKF_MODEL_H", "#define IKF_MODEL_H", f"#define IKF_GUID \"{guid}\"",
             f"#define IKF_N_SENSORS {n}", f"#define IKF_N_REAL_IN {len(inputs)}", f"#define IKF_N_REAL {len(real)}",
             "#define IKF_N_INT_IN 2", "#define IKF_INT_NOISE_MODE 0", "#define IKF_INT_ACCEPT 1",
             f"#define IKF_HISTORY {HISTORY}"]
    lines += [f"#define IKF_VR_{name.upper()} {vr}" for name, vr in first.items()]
    lines += [f"#define IKF_VR_TIME {len(var)}",
              "#define IKF_REAL_START {" + ", ".join(repr(float(v.start)) for v in inputs) + "}",
              "#define IKF_INT_START {1, 1}",
              "#define IKF_SENSOR_NAMES {" + ", ".join(json.dumps(name) for name in names) + "}",
              "#define IKF_LAG_NAMES {" + ", ".join(json.dumps(f"{name}.lag") for name in names) + "}",
              "#define IKF_CYCLES {" + ", ".join(f"ikf_cycle_m{m}" if m in modes else "NULL" for m in range(3)) + "}",
              "#define IKF_CYCLE_WORK {" + ", ".join(f"ikf_cycle_m{m}_work" if m in modes else "NULL"
                                                    for m in range(3)) + "}",
              "#define IKF_MODE_PROBLEMS {" + ", ".join(
                  "{" + ", ".join(_c_string(p.get(m)) for m in range(3)) + "}" for p in problems) + "}"]
    lines += [f"#define IKF_{k} {v}" for k, v in _work_sizes(functions.values()).items()] + ["#endif", ""]
    return "\n".join(lines)


def build_native_fused(output: Path, config: dict, fmi: int = 2) -> Path:
    """Write the native fused estimator FMU (several sensors; FMI ``fmi``: 2 or 3) to ``output``.

    Parameters
    ----------
    output : Path
    config : dict
        :func:`ikf.cosim.fused_estimator.fused_config`'s: each sensor's name, curve, noise
        table and lag, and the filter's ``q_m2``, ``x0_m``, ``p0_m2``.
    fmi : {2, 3}

    Raises
    ------
    CosimError
        If there is no C compiler or the compilation fails (with the compiler's message).
    """
    import numpy as np

    from ikf.core.noise import branch_readings
    from ikf.core.noise_table import NoiseTable
    from ikf.core.sensor import SensorCurve
    from ikf.cosim.fmu_support import fused_noise_models
    from ikf.estimation.codegen import FusedSensor, generate_fused_c

    sensors, problems = [], []
    for spec in config["sensors"]:
        curve, table = SensorCurve.from_dict(spec["sensor"]), NoiseTable.from_dict(spec["noise_table"])
        models, why = fused_noise_models(curve, table)
        span = branch_readings(np.array([np.nan]), curve, table).span_m
        sensors.append(FusedSensor(curve, table, models, span))
        problems.append(why)
    modes = [m for m in range(3) if all(m in f.models for f in sensors)]
    return _build_estimator(output, config, fmi, FUSED_IDENTIFIER, _FUSED_DESCRIPTION, "fused_estimator.c",
                            fused_variables(config), _fused_feedthrough(config),
                            lambda src: generate_fused_c(src, sensors, modes),
                            lambda guid, functions: fused_header(config, guid, functions, modes, problems))


#: The hand-written shell of the native estimators (``estimator_fmi3.inc``: FMI 3.0 only).
SHELL_SOURCES = ("estimator_shell.h", "estimator_shell.inc")


def _copy_shell(src: Path, model: str, fmi: int) -> None:
    """Copy the estimator's model source ``model`` and the shared FMI shell into ``src``."""
    for name in (model, *SHELL_SOURCES, *(("estimator_fmi3.inc",) if fmi == 3 else ())):
        shutil.copy2(HERE / "native" / name, src / name)


#: Objects compiled in this process, by :func:`_object_key`: a second FMU of the same model
#: (FMI 2 and 3 of the same defines, or other start values) does not compile its generated
#: code (about 1 MB of C, most of a build's time) again.
_OBJECTS: dict[str, bytes] = {}


def _object_key(flags: list[str], defines: list[str], src: Path, name: str) -> str:
    """A digest of what an object depends on: the compiler and its flags, the source and every
    file it includes with ``#include "..."`` (followed through the sources folder and the FMI
    headers; system headers, ``<...>``, are the compiler's), and the defines whose names those
    files mention. Not the include folders (each build's own): what they hold counts."""
    texts, seen, pending = [], set(), [src / name]
    while pending:
        path = pending.pop()
        if path in seen:
            continue
        seen.add(path)
        text = path.read_bytes()
        texts.append(path.name.encode() + b"\0" + text)
        for included in re.findall(rb'^\s*#\s*include\s+"([^"]+)"', text, flags=re.MULTILINE):
            for folder in (path.parent, src, _headers()):
                candidate = folder / included.decode()
                if candidate.is_file():
                    pending.append(candidate)
                    break
    used = [d for d in defines if any(d[2:].split("=")[0].encode() in text for text in texts)]
    digest = hashlib.sha256("\0".join([*flags, *used]).encode())
    for text in texts:
        digest.update(text)
    return digest.hexdigest()


def c_compiler() -> str:
    """The C compiler the native FMUs are built with (cc, else gcc on the PATH), or a CosimError."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise CosimError("building a native FMU needs a C compiler (cc or gcc) on the PATH "
                         "(Debian/Ubuntu: apt install gcc; macOS: xcode-select --install)")
    return cc


def _compile_and_pack(root: Path, identifier: str, fmi: int, sources: list[str], defines: list[str],
                      output: Path) -> None:
    """Compile ``root/sources`` into the platform binary and zip ``root`` into ``output``."""
    cc = c_compiler()
    src = root / "sources"
    binary = root / "binaries" / PLATFORM[fmi] / f"{identifier}.so"
    binary.parent.mkdir(parents=True)
    include = [f"-I{_headers()}", f"-I{src}"]
    # The compiler's own temporary files go beside the build, never to the system's TMPDIR.
    environment = {**os.environ, "TMPDIR": str(root)}

    def run(command):
        try:
            subprocess.run(command, check=True, capture_output=True, text=True, env=environment)
        except subprocess.CalledProcessError as exc:
            tail = " | ".join(line for line in exc.stderr.strip().splitlines()[-5:])
            raise CosimError(f"compiling the native {identifier} FMU failed: {tail}") from None

    objects = []
    for name in sources:
        obj = root / f"{Path(name).stem}.o"
        flags = [cc, *CFLAGS, "-pipe", *defines, *include]
        key = _object_key([cc, *CFLAGS], defines, src, name)
        if key in _OBJECTS:  # the same source, headers, compiler and flags: the same object
            obj.write_bytes(_OBJECTS[key])
        else:
            run([*flags, "-c", str(src / name), "-o", str(obj)])
            _OBJECTS[key] = obj.read_bytes()
        objects.append(obj)
    run([cc, *CFLAGS, "-shared", *(str(o) for o in objects), "-o", str(binary), "-lm"])
    for obj in objects:
        obj.unlink()
    with zipfile.ZipFile(output, "w", zipfile.ZIP_DEFLATED) as archive:
        for path in sorted(root.rglob("*")):
            if path.is_file():
                archive.write(path, path.relative_to(root).as_posix())


#: The native sensor and odometry FMUs: model identifier, description, compile-time define.
UNITS_BUILT = {"sensor_c": ("IkfSensor", "IR range sensor (voltage-distance curve) with voltage-binned noise, "
                            "counter-based seeded noise (native C)", "-DIKF_UNIT_SENSOR"),
               "odometry_c": ("IkfOdometry", "Low-cost odometry: (1 + scale_error) v + bias + white noise, "
                              "counter-based seeded noise (native C)", "-DIKF_UNIT_ODOMETRY")}


def unit_variables(kind: str, config: dict) -> list[Variable]:
    """The variables of the native sensor or odometry FMU, in the C shell's value-reference order."""
    seeds = [("seed", "Integer", "parameter", "fixed", None, 0, "root seed of the noise (>= 0)"),
             ("run", "Integer", "parameter", "fixed", None, 0, "run number within the seed (>= 0)")]
    if kind == "sensor_c":
        rows = [("distance", "Real", "input", "continuous", "m", 1.0, "distance of the reflector from the sensor"),
                ("voltage", "Real", "output", "discrete", "V", None, "sensor output voltage (sampled)")]
    else:
        from ikf.core.odometry import OdometryParams

        odometry = OdometryParams(**config.get("odometry", {}))
        rows = [("v_true", "Real", "input", "continuous", "m/s", 0.0, "true velocity"),
                ("v_odo", "Real", "output", "discrete", "m/s", None, "odometry velocity (sampled)"),
                ("noise_std_mps", "Real", "parameter", "tunable", "m/s", float(odometry.noise_std_mps),
                 "white velocity noise std (>= 0)"),
                ("bias_mps", "Real", "parameter", "tunable", "m/s", float(odometry.bias_mps), "constant velocity bias"),
                ("scale_error", "Real", "parameter", "tunable", None, float(odometry.scale_error),
                 "relative scale-factor error")]
    return [Variable(*row, vr=i) for i, row in enumerate(rows + seeds)]


def build_native_unit(kind: str, output: Path, config: dict, sensor, table, fmi: int = 2) -> Path:
    """Write the native sensor (``sensor_c``) or odometry (``odometry_c``) FMU to ``output``
    (FMI ``fmi``: 2 or 3, from the same source: ``native/noise_unit.c`` on ``native/fmi_shell.h``)."""
    from ikf.estimation.codegen import generate_sensor_c

    if fmi not in (2, 3):
        raise CosimError(f"the native {kind} FMU is built for FMI 2 or 3, not {fmi!r}")
    identifier, description, define = UNITS_BUILT[kind]
    with tempfile.TemporaryDirectory(prefix=".ikf_native_", dir=output.parent) as tmp:
        root = Path(tmp) / "fmu"
        src = root / "sources"
        src.mkdir(parents=True)
        generated = generate_sensor_c(src, sensor, table)
        for name in ("noise_unit.c", "ikf_noise.h", "fmi_shell.h"):
            shutil.copy2(HERE / "native" / name, src / name)
        digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode() + kind.encode() + str(fmi).encode())
        for path in sorted(src.iterdir()):
            digest.update(path.name.encode() + path.read_bytes())
        guid = "{" + str(uuid.UUID(bytes=digest.digest()[:16], version=5)) + "}"
        var = unit_variables(kind, config)
        functions = generated.functions.values()
        starts = ", ".join(repr(float(v.start)) if v.start is not None else "0.0" for v in var if v.kind == "Real")
        (src / "ikf_unit_model.h").write_text("\n".join([
            "/* Written by ikf.cosim.native_build for one build of a native sensor or odometry FMU. */",
            "#ifndef IKF_UNIT_MODEL_H", "#define IKF_UNIT_MODEL_H", f"#define IKF_UNIT_GUID \"{guid}\"",
            f"#define IKF_UNIT_REAL_START {{{starts}}}",
            f"#define IKF_UNIT_ARG {max(f.sz_arg() for f in functions)}",
            f"#define IKF_UNIT_RES {max(f.sz_res() for f in functions)}",
            f"#define IKF_UNIT_IW {max(1, max(f.sz_iw() for f in functions))}",
            f"#define IKF_UNIT_WORK {max(1, max(f.sz_w() for f in functions))}", "#endif", ""]), encoding="utf-8")
        defines = [define] + (["-DIKF_FMI3"] if fmi == 3 else [])
        feedthrough = {var[1].name: var[0].name}
        if fmi == 3:
            (src / "buildDescription.xml").write_text(
                build_description(sorted(p.name for p in src.iterdir()), identifier, [d[2:] for d in defines]),
                encoding="utf-8")
            text = fmi3_description(identifier, description, guid, var, feedthrough)
        else:
            (src / "README.txt").write_text(f"Compile noise_unit.c and ikf_units.c with {define} (C99, -lm, "
                                            "-ffp-contract=off) against the FMI 2.0 headers.\n", encoding="utf-8")
            text = fmi2_description(identifier, description, guid, var, sorted(p.name for p in src.iterdir()),
                                    feedthrough)
        (root / "modelDescription.xml").write_text(text, encoding="utf-8")
        _compile_and_pack(root, identifier, fmi, ["noise_unit.c", "ikf_units.c"], defines, output)
    return output
