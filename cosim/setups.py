"""The project's co-simulation set-ups: the paper's scenario, and any plant FMU wired to
the ikf sensor, odometry and estimator FMUs (``ikf cosim --plant``)."""

from __future__ import annotations

import math
from pathlib import Path

from ikf.core.errors import CosimError
from ikf.cosim.estimates import run_with_metrics
from ikf.cosim.master import CosimResult
from ikf.cosim.system import Connection, FmuSpec, Signal, System, whole_steps_problem


def _shortest(value: float) -> str:
    """``value`` in the fewest digits that read back as it (0.001, 0.0254, 1e-06)."""
    return repr(float(f"{value:.12g}"))


def paper_cosim(seed: int, workdir, *, run: int = 0, table=None, sensor=None) -> CosimResult:
    """The paper's scenario as a co-simulation: the rig, sensor, odometry and two estimators.

    Builds the rig (paper motion), sensor and odometry FMUs (``seed``, ``run``; Python
    FMUs, whose noise is NumPy's stream of that run) and the native estimator FMU (C
    generated from the filter, no Python inside) into ``workdir``, runs the estimator
    twice, as ``proposed`` (R per bin) and ``conventional`` (constant pooled R), from the
    scenario's start with
    ``P0 = (0.01 m)^2`` and the odometry model's Q, and writes the set-up as
    ``paper.toml`` there (the FMUs are unpacked there too). Run ``run`` of seed ``seed`` equals run ``run`` of
    ``ikf.estimation.study.run_study(StudyConfig(rig, runs > run, seed=seed))``.
    """
    from ikf.cosim.build import build_fmu
    from ikf.cosim.system import to_toml
    from ikf.core.scenarios import PaperScenario

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    paths = {kind: build_fmu(kind, workdir / f"{kind}.fmu", sensor=sensor, table=table)
             for kind in ("rig", "sensor", "odometry", "estimator")}
    system = paper_system(paths, seed, run, PaperScenario())
    (workdir / "paper.toml").write_text(to_toml(system.to_dict(relative_to=workdir)), encoding="utf-8")
    return run_with_metrics(system, workdir=workdir)


def paper_system(paths: dict, seed: int, run: int, scenario) -> System:
    """The paper's set-up as a :class:`System` over already built FMUs (``paths[kind]``)."""
    time_s, _ = scenario.drive()
    fmus = (FmuSpec("rig", Path(paths["rig"]), {"mode": 1}),
            FmuSpec("sensor", Path(paths["sensor"]), {"seed": int(seed), "run": int(run)}),
            FmuSpec("odometry", Path(paths["odometry"]), {"seed": int(seed), "run": int(run)}),
            FmuSpec("proposed", Path(paths["estimator"]), {"noise_mode": 1, "x0": scenario.start_m}),
            FmuSpec("conventional", Path(paths["estimator"]), {"noise_mode": 0, "x0": scenario.start_m}))
    connections = [Connection("rig", "x", "sensor", "distance"), Connection("rig", "v", "odometry", "v_true")]
    for est in ("proposed", "conventional"):
        connections += [Connection("odometry", "v_odo", est, "v_odo"),
                        Connection("sensor", "voltage", est, "ir_voltage")]
    return System("paper", fmus, tuple(connections), scenario.dt_s, float(time_s[-1]), 0.0,
                  Signal("rig", "x_ref"), ("proposed", "conventional"))


#: Length units a plant may declare by name alone, in metres (the quick form's --scale that
#: converts them); a unit the plant defines with a BaseUnit is known by its definition.
_TO_METRES = {"mm": 1e-3, "cm": 1e-2, "dm": 0.1, "km": 1e3, "in": 0.0254, "ft": 0.3048}


def length_factor(md, declared: str, per_second: bool = False) -> float | None:
    """The factor from the unit ``declared`` by a plant (model description ``md``) to m (to
    m/s with ``per_second``), or None if it is another quantity.

    The plant's own UnitDefinitions decide when they define the unit with a BaseUnit
    (``<Unit name="mm"><BaseUnit m="1" factor="0.001"/></Unit>``, whatever its name), else
    its name: m, mm, cm, dm, km, in, ft (with ``/s`` for a velocity).
    """
    from ikf.cosim.fmi import BASE_UNITS, unit_definition

    definition = unit_definition(md, declared)
    if definition is not None:
        exponents, factor, offset = definition
        wanted = tuple(1 if k == "m" else -1 if k == "s" and per_second else 0 for k in BASE_UNITS)
        return factor if exponents == wanted and offset == 0.0 and factor > 0 else None
    if declared.endswith("/s") != per_second or declared.endswith("/s2"):
        return None
    return {"m": 1.0, **_TO_METRES}.get(declared.removesuffix("/s") if per_second else declared)


def quick_system(plant, position: str, workdir, *, velocity: str | None = None, offset: float = 0.0,
                 scale: float = 1.0, stop: float | None = None, step: float | None = None, seed: int = 0,
                 table=None, sensor=None, fmus: dict | None = None) -> System:
    """Wire the sensor, odometry and estimator around any plant FMU with a position output.

    ``distance = offset + scale * position`` feeds the sensor; the velocity output (or,
    without one, the plant's ``der(position)`` if it exports one, as Modelica tools do for a
    state, else the position's backward finite difference), times ``scale``, feeds the
    odometry; the estimator starts at the plant's initial distance and is measured
    against that same distance. The run starts at the plant's DefaultExperiment start time
    (else 0); stop time and step default to its DefaultExperiment (else 10 s after the start
    and 0.01 s). A Simulink FMI Kit plant, which steps only at its own fixed step
    (:func:`ikf.cosim.fmi.fixed_step_problem`), takes a step that is a whole multiple of it. ``fmus`` maps ``sensor``, ``odometry`` and
    ``estimator`` to FMUs already built (e.g. the native ``sensor_c`` and ``odometry_c``, whose
    variables have the same names), else they are built into ``workdir`` from ``table`` and
    ``sensor``.
    """
    from ikf.cosim.build import build_fmu
    from ikf.cosim.fmi import declared_unit, experiment_value, fixed_step_problem, read_description

    plant = Path(plant)
    if not plant.is_file():
        raise CosimError(f"{plant}: no such plant FMU")
    md = read_description(FmuSpec("plant", plant, {}))
    variables = {v.name: v for v in md.modelVariables}
    factors = {}  # option -> (variable, declared unit, its factor to m or m/s)
    for option, name, unit in (("--position", position, "m"), ("--velocity", velocity, "m/s")):
        declared = declared_unit(variables.get(name)) if name is not None else None
        if not declared:
            continue
        factor = length_factor(md, declared, per_second=unit == "m/s")
        if factor is None:  # another quantity: no scale makes it one
            raise CosimError(f"{option} {name}: the plant declares it in {declared}, not {unit}; give the plant's "
                             f"{'position' if unit == 'm' else 'velocity'} output in {unit}")
        factors[option] = (name, declared, factor)
    if len({f for _, _, f in factors.values()}) > 1:  # --scale converts both alike
        (p_name, p_unit, _), (v_name, v_unit, _) = factors["--position"], factors["--velocity"]
        raise CosimError(f"--position {p_name} is in {p_unit} but --velocity {v_name} in {v_unit}: --scale converts "
                         "both alike; give a velocity in the position's unit per second")
    for option, (name, declared, factor) in factors.items():
        # Another length unit: --scale is then the conversion (and the sign); in m any scale stands.
        if factor != 1.0 and not math.isclose(abs(scale), factor, rel_tol=1e-9):
            unit = "m" if option == "--position" else "m/s"
            given = "" if scale == 1.0 else f"--scale {scale:g} does not convert it; "
            raise CosimError(f"{option} {name}: the plant declares it in {declared}, not {unit}; {given}"
                             f"--scale {_shortest(math.copysign(factor, scale))} converts it")
    start = experiment_value(md, "startTime") or 0.0
    if stop is None:
        declared_stop = experiment_value(md, "stopTime")
        stop = declared_stop if declared_stop is not None and declared_stop > start else start + 10.0
    elif stop <= start:
        raise CosimError(f"--stop {stop:g}: the plant's DefaultExperiment starts at {start:g} s; give a stop after it")
    if step is None:
        declared_step = experiment_value(md, "stepSize")
        step = declared_step if declared_step is not None and declared_step > 0 else 0.01
    problem = fixed_step_problem("the plant", md, float(step))
    if problem:
        raise CosimError(f"--step {step:g}: {problem}")
    problem = whole_steps_problem(start, float(stop), float(step))
    if problem:
        raise CosimError(f"--stop/--step: {problem}")
    workdir = Path(workdir)
    paths = dict(fmus) if fmus is not None else {
        kind: build_fmu(kind, workdir / f"{kind}.fmu", sensor=sensor, table=table)
        for kind in ("sensor", "odometry", "estimator")}
    fmus = (FmuSpec("plant", plant, {}),
            FmuSpec("sensor", paths["sensor"], {"seed": int(seed)}),
            FmuSpec("odometry", paths["odometry"], {"seed": int(seed)}),
            FmuSpec("estimator", paths["estimator"], {}))
    speed = velocity if velocity is not None else f"der({position})"
    connections = (Connection("plant", position, "sensor", "distance", offset, scale),
                   Connection("plant", speed, "odometry", "v_true", 0.0, scale),
                   Connection("plant", position, "estimator", "x0", offset, scale),
                   Connection("odometry", "v_odo", "estimator", "v_odo"),
                   Connection("sensor", "voltage", "estimator", "ir_voltage"))
    return System("quick", fmus, connections, float(step), float(stop), float(start),
                  Signal("plant", position, offset, scale), ("estimator",))
