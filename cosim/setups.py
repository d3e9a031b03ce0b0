"""The project's co-simulation set-ups: the paper's scenario, and any plant FMU wired to
the ikf sensor, odometry and estimator FMUs (``ikf cosim --plant``)."""

from __future__ import annotations

import math
from pathlib import Path

from ikf.core.errors import CosimError
from ikf.cosim.estimates import run_with_metrics
from ikf.cosim.master import CosimResult
from ikf.cosim.system import Connection, FmuSpec, Signal, System, whole_steps_problem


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


#: Length units a plant may declare, in metres (the quick form's --scale that converts them).
_TO_METRES = {"mm": 1e-3, "cm": 1e-2, "dm": 0.1, "km": 1e3, "in": 0.0254, "ft": 0.3048}


def quick_system(plant, position: str, workdir, *, velocity: str | None = None, offset: float = 0.0,
                 scale: float = 1.0, stop: float | None = None, step: float | None = None, seed: int = 0,
                 table=None, sensor=None) -> System:
    """Wire the sensor, odometry and estimator around any plant FMU with a position output.

    ``distance = offset + scale * position`` feeds the sensor; the velocity output (or,
    without one, the plant's ``der(position)`` if it exports one, as Modelica tools do for a
    state, else the position's backward finite difference), times ``scale``, feeds the
    odometry; the estimator starts at the plant's initial distance and is measured
    against that same distance. Stop time and step default to the plant's
    DefaultExperiment (else 10 s and 0.01 s).
    """
    from ikf.cosim.build import build_fmu
    from ikf.cosim.fmi import declared_unit, read_description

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
        length = declared.removesuffix("/s") if unit == "m/s" else declared
        factor = ({"m": 1.0, **_TO_METRES}.get(length) if declared.endswith("/s") == (unit == "m/s")
                  and not declared.endswith("/s2") else None)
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
                             f"--scale {math.copysign(factor, scale):g} converts it")
    experiment = md.defaultExperiment
    if stop is None:
        stop = float(experiment.stopTime) if experiment is not None and experiment.stopTime else 10.0
    if step is None:
        step = float(experiment.stepSize) if experiment is not None and experiment.stepSize else 0.01
    problem = whole_steps_problem(0.0, float(stop), float(step))
    if problem:
        raise CosimError(f"--stop/--step: {problem}")
    workdir = Path(workdir)
    paths = {kind: build_fmu(kind, workdir / f"{kind}.fmu", sensor=sensor, table=table)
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
    return System("quick", fmus, connections, float(step), float(stop), 0.0,
                  Signal("plant", position, offset, scale), ("estimator",))
