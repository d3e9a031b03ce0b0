"""Plant FMUs with the habits of other tools' exports (OpenModelica, Dymola, Simulink's FMI Kit,
20-sim, the FMI Reference FMUs), run through ``ikf cosim``'s quick form and system files.

The plant is one small C model (``tests/tool_exports.c``, compiled by the project's native
build), a cart with a closed-form motion (the oracle); each habit is a compile-time define
(its clock, fixed step, warnings, discards, logging) or a feature of the model description
written here (units through a declared type or a BaseUnit, aliases, calculated parameters,
fixed and tunable parameters, 5,000 locals with long names, a model identifier that is not the
file's name, needsExecutionTool). The ikf FMUs around it are the native ones (``sensor_c``,
``odometry_c``, the estimator): no Python FMU is loaded, so no test needs a fork.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import pytest

from ikf.cli.main import main
from ikf.core.errors import CosimError
from ikf.cosim.estimates import run_with_metrics
from ikf.cosim.fmi import MAX_MESSAGES, FmuUnit, declared_unit, log_text, read_description
from ikf.cosim.master import run_system
from ikf.cosim.setups import length_factor, quick_system
from ikf.cosim.system import FmuSpec, System, to_toml

from fmu_helpers import built_fmus, session_value

HERE = Path(__file__).resolve().parent
S0, AMPLITUDE, OMEGA = 0.6, 0.3, 0.8  # m, m, rad/s: the start values in tool_exports.c
GUID = "{5e1c7a20-7d3b-4c55-9f6e-tool-exports}"


def _truth(t):
    return S0 + AMPLITUDE * np.sin(OMEGA * t), AMPLITUDE * OMEGA * np.cos(OMEGA * t)


# -- the model description, as each tool writes it ---------------------------------------------
def description(*, me=False, units="own", length="m", factor=None, position="cart.s", velocity="cart.v",
                extra=0, identifier="CartExport", guid=GUID, can_vary=True, start=None, stop=8.0, step=0.01,
                needs_tool=False, tool="ikf tests", vr_base=0) -> str:
    """A modelDescription.xml of ``tool_exports.c``.

    ``units``: ``"own"`` (``unit=`` on each variable), ``"declared"`` (a ``declaredType`` on a
    SimpleType of the unit, as Dymola and OpenModelica write it) or ``"none"``; ``length`` the
    length unit's name, ``factor`` its BaseUnit factor (None: UnitDefinitions without BaseUnits).
    Variables: the position (``cart.s``) with an output alias ``y`` on its value reference; the
    velocity ``cart.v`` with the alias ``der(cart.s)``; parameters ``cart.s0`` (fixed), ``cart.A``
    (tunable), ``cart.w`` (fixed); the calculated parameter ``cart.s_max``; locals ``cart.s_neg``
    (= -s), ``cart.time`` and ``der(cart.v)``; ``extra`` more locals, and the Integer ``cart.steps``;
    and ``time``, the independent variable (as the Reference FMUs export it). The Reals' value
    references start at ``vr_base`` (Dymola's have a type code in their high bits).
    """
    speed = f"{length}/s"
    types = {length: "Modelica.Units.SI.Position", speed: "Modelica.Units.SI.Velocity",
             f"{length}/s2": "Modelica.Units.SI.Acceleration", "rad/s": "Modelica.Units.SI.AngularVelocity",
             "s": "Modelica.Units.SI.Time"}
    base = {length: {"m": 1}, speed: {"m": 1, "s": -1}, f"{length}/s2": {"m": 1, "s": -2},
            "rad/s": {"rad": 1, "s": -1}, "s": {"s": 1}}
    s_index = 1
    rows = [  # name, vr, type, causality, variability, initial, unit, start, derivative-of
        (position, 0, "Real", "local", "continuous", None, length, None, None),
        ("y", 0, "Real", "output", "continuous", "calculated", length, None, None),
        (velocity, 1, "Real", "local", "continuous", None, speed, None, None),
        (f"der({position})", 1, "Real", "local", "continuous", None, speed, None, s_index if me else None),
        ("cart.s0", 2, "Real", "parameter", "fixed", "exact", length, S0 / (factor or 1.0), None),
        ("cart.A", 3, "Real", "parameter", "tunable", "exact", length, AMPLITUDE / (factor or 1.0), None),
        ("cart.w", 4, "Real", "parameter", "fixed", "exact", "rad/s", OMEGA, None),
        ("cart.s_max", 5, "Real", "calculatedParameter", "fixed", "calculated", length, None, None),
        ("cart.s_neg", 6, "Real", "local", "continuous", None, length, None, None),
        ("cart.time", 7, "Real", "local", "continuous", None, "s", None, None),
        (f"der({velocity})", 8, "Real", "local", "continuous", None, f"{length}/s2", None, 3 if me else None),
    ]
    rows += [(f"cart.body.frame_a.r_0[{i + 1}]" if i % 2 else f"cart.body.R.T[{i // 3 + 1},{i % 3 + 1}]",
              9 + i, "Real", "local", "continuous", None, None, None, None) for i in range(extra)]
    rows.append(("time", 7, "Real", "independent", "continuous", None, "s", None, None))
    rows = [(n, vr + vr_base if kind == "Real" else vr, kind, *rest) for n, vr, kind, *rest in rows]
    rows.append(("cart.steps", 0, "Integer", "local", "discrete", None, None, None, None))
    interface = "ModelExchange" if me else "CoSimulation"
    flags = "" if me else (f' canHandleVariableCommunicationStepSize="{str(can_vary).lower()}"'
                           ' canGetAndSetFMUstate="false" canSerializeFMUstate="false"')
    experiment = " ".join(f'{k}="{v}"' for k, v in (("startTime", start), ("stopTime", stop), ("stepSize", step))
                          if v is not None)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f'<fmiModelDescription fmiVersion="2.0" modelName="Cart.Export" guid="{guid}" '
             f'generationTool={quoteattr(tool)} variableNamingConvention="structured" numberOfEventIndicators="0">',
             f'  <{interface} modelIdentifier="{identifier}" needsExecutionTool="{str(needs_tool).lower()}"{flags}>',
             '    <SourceFiles><File name="tool_exports.c"/></SourceFiles>', f'  </{interface}>']
    if units != "none":
        lines.append("  <UnitDefinitions>")
        for name, exponents in base.items():
            scale = factor if factor is not None and "m" in exponents else None
            attributes = " ".join(f'{k}="{e}"' for k, e in exponents.items()) + (f' factor="{scale}"' if scale else "")
            lines.append(f"    <Unit name={quoteattr(name)}><BaseUnit {attributes}/></Unit>" if factor is not None
                         else f"    <Unit name={quoteattr(name)}/>")
        lines.append("  </UnitDefinitions>")
    if units == "declared":
        lines.append("  <TypeDefinitions>")
        lines += [f'    <SimpleType name="{t}"><Real quantity="{t.rsplit(".", 1)[1]}" unit={quoteattr(u)}/>'
                  '</SimpleType>' for u, t in types.items()]
        lines.append("  </TypeDefinitions>")
    lines += [f"  <DefaultExperiment {experiment}/>", "  <ModelVariables>"]
    for name, vr, kind, causality, variability, initial, unit, value, derivative in rows:
        attributes = ""
        if kind == "Real" and unit is not None and units == "own":
            attributes += f" unit={quoteattr(unit)}"
        if kind == "Real" and unit is not None and units == "declared":
            attributes += f' declaredType="{types[unit]}"'
        if value is not None:
            attributes += f' start="{value!r}"'
        if derivative is not None:
            attributes += f' derivative="{derivative}"'
        head = f' initial="{initial}"' if initial else ""
        lines.append(f"    <ScalarVariable name={quoteattr(name)} valueReference=\"{vr}\" causality=\"{causality}\" "
                     f"variability=\"{variability}\"{head}><{kind}{attributes}/></ScalarVariable>")
    index = {row[0]: i for i, row in enumerate(rows, start=1)}
    lines += ["  </ModelVariables>", "  <ModelStructure>", "    <Outputs>",
              f'      <Unknown index="{index["y"]}" dependencies=""/>', "    </Outputs>"]
    if me:
        lines += ["    <Derivatives>", f'      <Unknown index="{index[f"der({position})"]}"/>',
                  f'      <Unknown index="{index[f"der({velocity})"]}"/>', "    </Derivatives>"]
    lines += ["    <InitialUnknowns>", f'      <Unknown index="{index["y"]}"/>',
              f'      <Unknown index="{index["cart.s_max"]}"/>'] + (
        [f'      <Unknown index="{index[f"der({name})"]}"/>' for name in (position, velocity)] if me else [])
    lines += ["    </InitialUnknowns>", "  </ModelStructure>", "</fmiModelDescription>", ""]
    return "\n".join(lines)


def build_plant(output: Path, defines=(), **options) -> Path:
    """Compile ``tool_exports.c`` with ``defines`` into the FMU ``output`` described by
    :func:`description` (``options``); ``-DTE_UNIT`` follows the BaseUnit factor."""
    from ikf.cosim.native_build import _compile_and_pack

    output = Path(output)
    root = output.parent / f".{output.stem}_build"
    shutil.rmtree(root, ignore_errors=True)
    (root / "sources").mkdir(parents=True)
    (root / "modelDescription.xml").write_text(description(**options), encoding="utf-8")
    shutil.copy2(HERE / "tool_exports.c", root / "sources" / "tool_exports.c")
    factor = options.get("factor")
    flags = [f"-D{d}" for d in defines] + (["-DTE_ME"] if options.get("me") else [])
    flags += [f"-DTE_UNIT={1.0 / factor!r}"] if factor else []
    _compile_and_pack(root, options.get("identifier", "CartExport"), 2, ["tool_exports.c"], flags, output)
    shutil.rmtree(root)
    return output


#: The plants: file name -> (defines, description options).
PLANTS = {
    "own": ((), {}),
    "declared": ((), {"units": "declared", "factor": 1.0, "vr_base": 0x90000000}),
    "declared_mm": ((), {"units": "declared", "length": "mm", "factor": 0.001, "vr_base": 0x14000000}),
    "millimetre": ((), {"units": "own", "length": "millimetre", "factor": 0.001}),
    "metre": ((), {"units": "own", "length": "metre", "factor": 1.0}),
    "me_declared": ((), {"me": True, "units": "declared", "factor": 1.0, "vr_base": 0x14000000}),
    "fixed_step": (("TE_FIXED_STEP=0.005",), {"can_vary": False, "step": 0.005, "stop": 2.0}),
    "constant_step": ((), {"can_vary": False, "step": 0.005, "stop": 2.0}),  # any step, held constant
    "clock_at_2": (("TE_START=2.0",), {"start": 2.0, "stop": 6.0, "step": 0.02}),
    "simulink": (("TE_FIXED_STEP=0.005", "TE_SIMULINK_LOOP", "TE_START=1.0"),
                 {"start": 1.0, "stop": 3.0, "step": 0.005,
                  "tool": "Simulink R2023b with FMI Kit 3.1 (grtfmi.tlc, FixedStepDiscrete, 0.005 s)"}),
    "long_names": ((f"TE_EXTRA=5000",), {"extra": 5000, "position": "cart.body.r_0[1]",
                                         "velocity": "cart.body.v_0[1]"}),
    "warns": (("TE_WARN_EVERY=50",), {"stop": 2.0}),
    "discards": (("TE_DISCARD_AT=1.0",), {"stop": 3.0}),
    "ends": (("TE_DISCARD_AT=1.0", "TE_DISCARD_ENDS"), {"stop": 3.0}),
    "chatty": (("TE_LOG_EVERY_STEP",), {"stop": 2.0}),
    "renamed_v2": ((), {"identifier": "Cart_Export_Model"}),
    "quoted": ((), {"position": "cart.'s, \"quoted\"'"}),
    "needs_tool": ((), {"needs_tool": True, "guid": "{not-the-binary's-guid}", "tool": "Dymola Version 2024x"}),
}


@pytest.fixture(scope="module")
def plants(tmp_path_factory):
    def build():
        folder = tmp_path_factory.mktemp("tool_exports")
        return {name: build_plant(folder / f"{name}.fmu", defines, **options)
                for name, (defines, options) in PLANTS.items()}

    return session_value(tmp_path_factory, "tool_export_plants", build)


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    """The quick form's FMUs, native: sensor_c, odometry_c and the estimator."""
    built = built_fmus(tmp_path_factory)
    return {"sensor": built["sensor_c"], "odometry": built["odometry_c"], "estimator": built["estimator"]}


def _quick(plant, tmp_path, native, **options):
    return quick_system(plant, options.pop("position", "cart.s"), tmp_path, fmus=native, **options)


def _alone(plant, *, step=0.01, stop=1.0, start=0.0, record=(), parameters=None, connections=(), fmus=None):
    data = {"system": {"step": step, "stop": stop, "start": start, "record": list(record)},
            "fmus": {"plant": {"path": str(plant), "parameters": dict(parameters or {})}, **(fmus or {})},
            "connections": list(connections)}
    return System.from_dict(data)


def _rows(path):
    with open(path, newline="") as handle:
        return list(csv.reader(handle))


# -- units -----------------------------------------------------------------------------------
def test_a_unit_given_through_a_declared_type_is_the_variables_unit(plants):
    md = read_description(FmuSpec("plant", plants["declared"], {}))
    variables = {v.name: v for v in md.modelVariables}
    assert variables["cart.s"].unit is None  # FMPy leaves it on the declared type
    assert variables["cart.s"].valueReference == variables["y"].valueReference == 0x90000000
    assert variables["time"].causality == "independent"
    assert declared_unit(variables["cart.s"]) == "m" and declared_unit(variables["der(cart.s)"]) == "m/s"
    assert declared_unit(variables["cart.w"]) == "rad/s" and declared_unit(variables["cart.steps"]) is None
    md_mm = read_description(FmuSpec("plant", plants["declared_mm"], {}))
    assert declared_unit(next(v for v in md_mm.modelVariables if v.name == "cart.s")) == "mm"


def test_a_plant_in_mm_through_declared_types_is_refused_without_its_scale(plants, native, tmp_path):
    # Before: the declared type's mm went unseen and the plant's millimetres fed the sensor as metres.
    with pytest.raises(CosimError, match=r"--position cart\.s: the plant declares it in mm, not m; "
                                         r"--scale 0\.001 converts it"):
        _quick(plants["declared_mm"], tmp_path, native)
    result = run_with_metrics(_quick(plants["declared_mm"], tmp_path, native, scale=0.001, stop=2.0, seed=2))
    s, v = _truth(result.time_s)
    np.testing.assert_allclose(result.values["sensor.distance"], s, rtol=1e-14, atol=0)
    np.testing.assert_allclose(result.values["odometry.v_true"], v, rtol=1e-12, atol=1e-15)  # der(cart.s), exact
    np.testing.assert_allclose(result.values["plant.y"], 1000.0 * s, rtol=1e-14)  # the alias of cart.s, in mm
    assert math.isfinite(float(result.metrics["estimator"].rmse_m))


def test_a_base_unit_factor_makes_an_unusual_length_unit_known(plants, native, tmp_path):
    md = read_description(FmuSpec("plant", plants["millimetre"], {}))
    assert length_factor(md, "millimetre") == 0.001 and length_factor(md, "millimetre/s", per_second=True) == 0.001
    assert length_factor(md, "millimetre/s2") is None and length_factor(md, "rad/s", per_second=True) is None
    with pytest.raises(CosimError, match=r"declares it in millimetre, not m; --scale 0\.001 converts it"):
        _quick(plants["millimetre"], tmp_path, native)
    with pytest.raises(CosimError, match=r"--scale -0\.01 does not convert it; --scale -0\.001 converts it"):
        _quick(plants["millimetre"], tmp_path, native, scale=-0.01)
    with pytest.raises(CosimError, match=r"--velocity cart\.w: the plant declares it in rad/s, not m/s"):
        _quick(plants["millimetre"], tmp_path, native, velocity="cart.w", scale=0.001)
    result = run_with_metrics(_quick(plants["millimetre"], tmp_path, native, velocity="cart.v", scale=0.001, stop=1.0))
    np.testing.assert_allclose(result.values["sensor.distance"], _truth(result.time_s)[0], rtol=1e-14)
    # "metre", defined as the metre: a plant in m by its definition (any scale stands).
    system = _quick(plants["metre"], tmp_path, native, scale=-1.0, offset=1.5, stop=1.0)
    assert system.connections[0].scale == -1.0


def test_the_masters_unit_check_reads_declared_types_and_base_units(plants, native):
    def connect(plant):
        return _alone(plant, fmus={"sensor": {"path": str(native["sensor"])}},
                      connections=[{"from": "plant.cart.s", "to": "sensor.distance"}])

    for name in ("declared", "metre", "own"):  # m by a type, by a definition, by name: all the sensor's m
        result = run_system(connect(plants[name]))
        np.testing.assert_allclose(result.values["sensor.distance"], _truth(result.time_s)[0], rtol=1e-14)
    for name, unit in (("declared_mm", "mm"), ("millimetre", "millimetre")):
        with pytest.raises(CosimError, match=rf"plant\.cart\.s is in {unit} but sensor\.distance takes m"):
            run_system(connect(plants[name]))


def test_the_ssp_export_carries_declared_type_units_and_calculated_parameters(plants, tmp_path):
    import re
    import zipfile

    from ikf.cosim.ssp import export_ssp, read_ssp

    export_ssp(_alone(plants["declared"]), tmp_path / "d.ssp")  # no connections: no (invalid, empty) element
    kinds = {c.name: c.kind for c in read_ssp(tmp_path / "d.ssp").system.elements[0].connectors}  # schema-checked
    assert (kinds["y"], kinds["cart.A"], kinds["cart.s_max"]) == ("output", "parameter", "calculatedParameter")
    xml = zipfile.ZipFile(tmp_path / "d.ssp").read("SystemStructure.ssd").decode()
    assert re.search(r'<ssd:Connector name="y" kind="output"><ssc:Real unit="m" ?/>', xml)
    assert re.search(r'<ssd:Connector name="cart.w" kind="parameter"><ssc:Real unit="rad/s" ?/>', xml)


# -- aliases, parameters of every kind, locals ------------------------------------------------
def test_aliases_calculated_parameters_and_fixed_and_tunable_parameters(plants):
    system = _alone(plants["declared"], stop=2.0, parameters={"cart.s0": 0.5, "cart.A": 0.2},
                    record=["plant.cart.s", "plant.cart.v", "plant.der(cart.s)", "plant.cart.s_max",
                            "plant.cart.s_neg", "plant.cart.time", "plant.cart.steps"])
    result = run_system(system)
    t = result.time_s
    s, v = 0.5 + 0.2 * np.sin(OMEGA * t), 0.2 * OMEGA * np.cos(OMEGA * t)
    values = result.values
    np.testing.assert_allclose(values["plant.cart.s"], s, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(values["plant.y"], values["plant.cart.s"])  # one value reference
    np.testing.assert_array_equal(values["plant.der(cart.s)"], values["plant.cart.v"])
    np.testing.assert_allclose(values["plant.cart.v"], v, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(values["plant.cart.s_neg"], -values["plant.cart.s"])
    np.testing.assert_array_equal(values["plant.cart.s_max"], np.full(t.size, 0.5 + 0.2))
    np.testing.assert_allclose(values["plant.cart.time"], t, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(values["plant.cart.steps"], np.arange(t.size))
    with pytest.raises(CosimError, match=r"plant\.cart\.s_max is a calculatedParameter, not a parameter"):
        run_system(_alone(plants["declared"], parameters={"cart.s_max": 1.0}))
    # A tunable parameter is also a connection's destination (set once, in initialisation mode).
    tuned = run_system(_alone(plants["own"], record=["plant.cart.A"], connections=[
        {"from": "plant.cart.s_max", "to": "plant.cart.A", "scale": 0.5}]))
    np.testing.assert_allclose(tuned.values["plant.cart.A"], 0.5 * (S0 + AMPLITUDE))


def test_a_dymola_style_plant_runs_in_the_quick_form_with_its_der_alias(plants, native, tmp_path):
    # No --velocity: der(cart.s), which shares cart.v's value reference, is read, not differenced.
    result = run_with_metrics(_quick(plants["declared"], tmp_path, native, stop=3.0, seed=5))
    s, v = _truth(result.time_s)
    np.testing.assert_allclose(result.values["odometry.v_true"], v, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(result.truth, s, rtol=1e-14)
    assert float(result.metrics["estimator"].rmse_m) < float(result.metrics["dead_reckoning"].rmse_m)


def test_a_model_exchange_export_with_declared_types_and_a_der_alias(plants, native, tmp_path):
    with pytest.raises(CosimError, match=r"--position cart\.v: the plant declares it in m/s, not m"):
        _quick(plants["me_declared"], tmp_path, native, position="cart.v")
    result = run_with_metrics(_quick(plants["me_declared"], tmp_path, native, stop=4.0, seed=1))
    s, v = _truth(result.time_s)
    assert np.abs(result.values["sensor.distance"] - s).max() < 1e-4  # CVode at its default 1e-6
    assert np.abs(result.values["odometry.v_true"] - v).max() < 1e-4


def test_five_thousand_locals_with_long_names(plants, native, tmp_path):
    system = _quick(plants["long_names"], tmp_path, native, position="cart.body.r_0[1]", stop=1.0)
    assert system.connections[1].src_var == "der(cart.body.r_0[1])"
    result = run_with_metrics(system, output=tmp_path / "out.csv", record=True)
    np.testing.assert_allclose(result.values["sensor.distance"], _truth(result.time_s)[0], rtol=1e-14)
    with open(tmp_path / "out.csv", newline="") as handle:
        header = next(csv.reader(handle))
    assert "plant.cart.body.r_0[1]" in header and "plant.y" in header  # the truth, and the output
    assert not any("frame_a" in name for name in header)  # the other locals are read only when asked
    deep = run_system(_alone(plants["long_names"], record=["plant.cart.body.frame_a.r_0[4998]",
                                                            "plant.cart.body.R.T[1667,1]"]))
    np.testing.assert_array_equal(deep.values["plant.cart.body.frame_a.r_0[4998]"], 9 + 4997)  # its vr
    np.testing.assert_array_equal(deep.values["plant.cart.body.R.T[1667,1]"], 9 + 4998)


def test_a_quoted_identifier_with_a_comma_and_quotes_is_one_csv_column(plants, native, tmp_path):
    name = "cart.'s, \"quoted\"'"
    system = _quick(plants["quoted"], tmp_path, native, position=name, stop=0.5)
    result = run_with_metrics(system, output=tmp_path / "out.csv")
    rows = _rows(tmp_path / "out.csv")
    assert f"plant.{name}" in rows[0] and all(len(row) == len(rows[0]) for row in rows)
    column = rows[0].index(f"plant.{name}")
    np.testing.assert_allclose([float(row[column]) for row in rows[1:]], _truth(result.time_s)[0], rtol=1e-14)


def test_a_misspelt_name_among_thousands_is_named_with_the_closest(plants):
    from ikf.cosim.master import _listing

    system = _alone(plants["long_names"], connections=[{"from": "plant.cart.body.r0[1]", "to": "plant.cart.A"}])
    with pytest.raises(CosimError, match=r"plant has no variable 'cart\.body\.r0\[1\]' \(outputs: y\); did you "
                                         r"mean 'cart\.body\.r_0\[1\]'\?"):
        run_system(system)
    names = [f"y[{i}]" for i in range(1, 5001)]
    assert _listing(names) == ", ".join(names[:12]) + ", ... (4988 more)" and _listing([]) == "none"


# -- the step, the start, the stop -----------------------------------------------------------
def test_a_fixed_step_plant_takes_its_own_step_or_a_whole_multiple(plants, native, tmp_path):
    plant = plants["fixed_step"]
    system = _quick(plant, tmp_path, native)
    assert system.step_s == 0.005 and system.stop_s == 2.0  # its DefaultExperiment
    coarse = run_with_metrics(_quick(plant, tmp_path, native, step=0.01))  # two of its steps a step
    np.testing.assert_allclose(coarse.values["sensor.distance"], _truth(coarse.time_s)[0], rtol=1e-14)
    assert coarse.points == 201
    # Not a whole multiple: stepped at the system's step (FMI asks only for a constant one); this
    # plant refuses any other than its own, and the first step's error names the one it wants.
    with pytest.raises(CosimError, match=r"takes steps of 0\.005 s only, not 0\.0075 s.*its DefaultExperiment step "
                                         r"is 0\.005 s, not 0\.0075 s \(\[system\] step = 0\.005, ikf cosim --step "
                                         r"0\.005\)"):
        run_with_metrics(_quick(plant, tmp_path, native, step=0.0075, stop=1.5))
    with pytest.raises(CosimError, match=r"not 0\.0025 s.*its DefaultExperiment step is 0\.005 s"):
        run_system(_alone(plant, step=0.0025))
    result = run_system(_alone(plant, step=0.05, record=["plant.cart.steps"]))
    np.testing.assert_array_equal(result.values["plant.cart.steps"], 10 * np.arange(result.points))


def test_a_plant_that_cannot_vary_its_step_runs_at_a_constant_step_of_another_size(plants, native, tmp_path):
    # canHandleVariableCommunicationStepSize="false" asks for a constant step, not its DefaultExperiment's.
    result = run_with_metrics(_quick(plants["constant_step"], tmp_path, native, step=0.0075, stop=1.5))
    assert result.points == 201 and np.allclose(np.diff(result.time_s), 0.0075, rtol=1e-12)
    np.testing.assert_allclose(result.values["sensor.distance"], _truth(result.time_s)[0], rtol=1e-14)


def test_a_simulink_fmi_kit_export_runs_on_its_own_clock(plants, native, tmp_path):
    # FMI Kit declares canHandleVariableCommunicationStepSize="true", but its doStep takes whole
    # fixed steps from its own clock: another step drifts or stands still, another start is ignored,
    # silently. The master steps it at its own step and start, and refuses others.
    plant = plants["simulink"]
    system = _quick(plant, tmp_path, native)
    assert (system.start_s, system.stop_s, system.step_s) == (1.0, 3.0, 0.005)
    result = run_system(_alone(plant, start=1.0, stop=3.0, step=0.02, record=["plant.cart.time", "plant.cart.steps"]))
    np.testing.assert_allclose(result.values["plant.cart.time"], result.time_s, rtol=1e-12)
    np.testing.assert_array_equal(result.values["plant.cart.steps"], 4 * np.arange(result.points))
    np.testing.assert_allclose(result.values["plant.y"], _truth(result.time_s)[0], rtol=1e-12)
    with pytest.raises(CosimError, match=r"\[system\] step 0\.0075 s: plant steps only at its own 0\.005 s \(a "
                                         r"Simulink FMI Kit export, DefaultExperiment stepSize 0\.005 s\)"):
        run_system(_alone(plant, start=1.0, stop=2.5, step=0.0075))
    with pytest.raises(CosimError, match=r"\[system\] start 0 s: plant is a Simulink FMI Kit export, whose clock "
                                         r"starts at its DefaultExperiment startTime 1 s whatever it is told"):
        run_system(_alone(plant, start=0.0, stop=2.0, step=0.005))
    with pytest.raises(CosimError, match=r"^--step 0\.0025: the plant steps only at its own 0\.005 s"):
        _quick(plant, tmp_path, native, step=0.0025)


def test_a_plant_whose_clock_starts_at_its_default_experiment(plants, native, tmp_path, capsys):
    plant = plants["clock_at_2"]
    system = _quick(plant, tmp_path, native)
    assert (system.start_s, system.stop_s, system.step_s) == (2.0, 6.0, 0.02)
    result = run_with_metrics(system)
    assert result.time_s[0] == 2.0 and result.end_s == pytest.approx(6.0) and result.points == 201
    np.testing.assert_allclose(result.values["sensor.distance"], _truth(result.time_s)[0], rtol=1e-14)
    with pytest.raises(CosimError, match=r"--stop 1\.5: the plant's DefaultExperiment starts at 2 s"):
        _quick(plant, tmp_path, native, stop=1.5)
    # A system file that starts it elsewhere: the FMU's error, and what to change.
    with pytest.raises(CosimError, match=r"plant: fmi2DoStep at t = 0 s .* returned error: Expected "
                                         r"currentCommunicationPoint = 2 .*\(its DefaultExperiment starts at 2 s, "
                                         r"not 0 s \(\[system\] start = 2\)"):
        run_system(_alone(plant))
    assert main(["cosim", "--plant", str(plant), "--position", "cart.s", "--stop", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "starts at 2 s" in err[0]


@pytest.mark.forked  # the quick form of the command line builds and loads the Python sensor and odometry
def test_the_command_lines_quick_form_on_tool_exports(plants, tmp_path, capsys):
    assert main(["cosim", "--plant", str(plants["clock_at_2"]), "--position", "cart.s", "--json",
                 "-o", str(tmp_path / "clock.csv")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["steps"] == 201 and out["stop_s"] == 6.0 and math.isfinite(out["filters"]["estimator"]["rmse_m"])
    rows = _rows(tmp_path / "clock.csv")
    assert float(rows[1][0]) == 2.0 and float(rows[-1][0]) == pytest.approx(6.0)
    assert main(["cosim", "--plant", str(plants["declared_mm"]), "--position", "cart.s", "--scale", "0.001",
                 "--stop", "1", "--json", "-o", str(tmp_path / "mm.csv")]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 101
    rows = _rows(tmp_path / "mm.csv")
    distance = [float(row[rows[0].index("sensor.distance")]) for row in rows[1:]]
    np.testing.assert_allclose(distance, _truth(0.01 * np.arange(101))[0], rtol=1e-12)


# -- the FMU's identity and capabilities --------------------------------------------------------
def test_a_model_identifier_other_than_the_file_name(plants):
    assert plants["renamed_v2"].name == "renamed_v2.fmu"
    result = run_system(_alone(plants["renamed_v2"]))
    np.testing.assert_allclose(result.values["plant.y"], _truth(result.time_s)[0], rtol=1e-14)


def test_an_fmu_that_needs_its_tool_is_refused_in_one_line_naming_it(plants):
    with pytest.raises(CosimError, match=r"^plant: fmi2Instantiate failed; .*needs_tool\.fmu declares "
                                         r"needsExecutionTool=\"true\": it runs only where the tool that exported "
                                         r"it \(Dymola Version 2024x\) is installed"):
        run_system(_alone(plants["needs_tool"]))


def test_an_fmu_without_a_binary_for_this_platform_says_what_it_has(plants, tmp_path):
    import zipfile

    def repacked(name, rename):
        out = tmp_path / f"{name}.fmu"
        with zipfile.ZipFile(plants["own"]) as src, zipfile.ZipFile(out, "w") as dst:
            for item in src.infolist():
                target = rename(item.filename)
                if target:
                    dst.writestr(target, src.read(item.filename))
        return out

    windows = repacked("windows_only", lambda f: f.replace("linux64/CartExport.so", "win64/CartExport.dll"))
    with pytest.raises(CosimError, match=r"^plant: .*windows_only\.fmu's binary cannot be loaded .*\(Cannot find "
                                         r"shared library .*\): it has binaries for win64 only, none for linux64, but "
                                         r"its C sources: build its linux64 binary with `fmpy compile .*windows_only"):
        run_system(_alone(windows))
    bare = repacked("no_sources", lambda f: None if f.startswith(("binaries/", "sources/")) else f)
    with pytest.raises(CosimError, match=r"it carries no binary; export it for linux64 \(or with its sources\)$"):
        run_system(_alone(bare))


# -- what the FMU returns and logs -----------------------------------------------------------
def test_warnings_from_do_step_are_noted_and_the_run_goes_on(plants, tmp_path, capsys):
    result = run_system(_alone(plants["warns"], stop=2.0))
    assert result.points == 201 and result.stopped is None
    np.testing.assert_allclose(result.values["plant.y"], _truth(result.time_s)[0], rtol=1e-14)
    assert result.notes == ("plant: its doStep returned warning 4 times, first at t = 0.49 s: step 50: the "
                            "solver's error estimate is 120% of its tolerance",)
    (tmp_path / "s.toml").write_text(to_toml(_alone(plants["warns"], stop=2.0).to_dict()))
    assert main(["cosim", str(tmp_path / "s.toml"), "-o", str(tmp_path / "out.csv")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ikf cosim: " + result.notes[0]]


def test_a_discard_that_ends_the_simulation_stops_the_run_and_keeps_its_rows(plants, tmp_path, capsys):
    # fmi2Discard, and fmi2GetBooleanStatus(fmi2Terminated) true: the FMU ended the simulation.
    result = run_system(_alone(plants["ends"], stop=3.0), output=tmp_path / "direct.csv")
    assert result.points == 101 and result.end_s == pytest.approx(1.0) and result.time_s.size == 101
    np.testing.assert_allclose(result.values["plant.y"], _truth(result.time_s)[0], rtol=1e-14)
    assert result.stopped == ("plant: fmi2DoStep at t = 1 s with step size 0.01 s returned discard: the cart left "
                              "the rail at t = 1 s (100% of its travel used, bearing at 85 \u00b0C), asking to end "
                              "the simulation (fmi2Terminated); the run stopped at t = 1 s, before the stop time 3 s")
    rows = _rows(tmp_path / "direct.csv")
    assert len(rows) == 102 and float(rows[-1][0]) == pytest.approx(1.0)
    (tmp_path / "s.toml").write_text(to_toml(_alone(plants["ends"], stop=3.0).to_dict()))
    assert main(["cosim", str(tmp_path / "s.toml"), "-o", str(tmp_path / "out.csv"), "--json"]) == 1
    captured = capsys.readouterr()
    assert json.loads(captured.out)["steps"] == 101 and json.loads(captured.out)["stopped"] == result.stopped
    assert captured.err.strip().splitlines()[-1] == (f"ikf cosim: {result.stopped}; its 101 rows up to there are in "
                                                     f"{tmp_path / 'out.csv'}")
    assert _rows(tmp_path / "out.csv") == rows


def test_a_discarded_step_is_an_error_that_keeps_the_rows_before_it(plants, tmp_path, capsys):
    # fmi2Discard without fmi2Terminated (the Reference FMUs answer fmi2Discard to the question).
    message = (r"^plant: fmi2DoStep at t = 1 s with step size 0\.01 s returned discard: the cart left the rail at "
               r"t = 1 s \(100% of its travel used, bearing at 85 \u00b0C\)")
    with pytest.raises(CosimError, match=message + "$"):
        run_system(_alone(plants["discards"], stop=3.0))
    with pytest.raises(CosimError, match=message + rf"; its 101 rows up to t = 1 s are in .*kept\.csv$"):
        run_system(_alone(plants["discards"], stop=3.0), output=tmp_path / "kept.csv")
    rows = _rows(tmp_path / "kept.csv")
    assert len(rows) == 102 and float(rows[-1][0]) == pytest.approx(1.0)
    (tmp_path / "s.toml").write_text(to_toml(_alone(plants["discards"], stop=3.0).to_dict()))
    assert main(["cosim", str(tmp_path / "s.toml"), "-o", str(tmp_path / "out.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ikf cosim: error: plant: fmi2DoStep at t = 1 s")
    assert _rows(tmp_path / "out.csv") == rows


def test_log_messages_with_percent_signs_and_other_encodings(plants, tmp_path):
    assert log_text("20 \u00b0C, 5% more".encode()) == "20 \u00b0C, 5% more"
    assert log_text(b"20 \xb0C") == "20 \u00b0C" and log_text(b"\x81") == "\ufffd" and log_text(None) == ""
    # An FMU that logs at every step: the messages arrive formatted, and the unit keeps the latest.
    unit = FmuUnit(FmuSpec("plant", plants["chatty"], {}), tmp_path)
    try:
        unit.instantiate()
        unit.setup(0.0, 10.0)
        unit.enter_initialization()
        unit.exit_initialization()
        for k in range(3 * MAX_MESSAGES):
            unit.call("fmi2DoStep", unit.fmu.doStep, k * 0.01, 0.01)
        assert len(unit.messages) == MAX_MESSAGES
        assert unit.messages[-1] == (0, f"step {3 * MAX_MESSAGES} at t = {3 * MAX_MESSAGES * 0.01:g} s: 50% done, "
                                        "housing at 20 \u00b0C, 100% duty")
    finally:
        unit.free()
    result = run_system(_alone(plants["chatty"], stop=2.0))
    np.testing.assert_allclose(result.values["plant.y"], _truth(result.time_s)[0], rtol=1e-14)
