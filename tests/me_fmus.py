"""Builders of the model-exchange-only test FMUs of ``tests/me_models.c`` (C, compiled with
``cc`` by the project's own native build, :func:`ikf.cosim.native_build._compile_and_pack`),
and the closed forms of their motion."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

#: The oscillator's parameters (their start values in me_models.c).
OSCILLATOR = {"x_eq": 0.8, "omega": 2.0, "zeta": 0.1, "x0": 1.1, "v0": 0.0}
#: The end stop's parameters (their start values in me_models.c).
END_STOP = {"x_wall": 0.5, "e": 0.8, "a0": 0.0, "a1": -0.1, "t_switch": 3.3037, "x0": 1.0, "v0": -0.23,
            "step_event_after": 1.2345}

#: The clock's period, s (its start value in me_models.c).
CLOCK_PERIOD = 0.25
_KINDS = {  # model identifier, GUID, event indicators, stop time, define
    "oscillator": ("MeOscillator", "{0b6f3c9e-4a1d-4f0e-9a51-me-oscillator}", 0, 10.0, "-DME_OSCILLATOR"),
    "end_stop": ("MeEndStop", "{7d2e9a40-15c3-4b8e-8f0d-me-end-stop}", 1, 8.0, "-DME_END_STOP"),
    "clock": ("MeClock", "{c1a2b3d4-0000-4000-8000-me-clock}", 0, 2.0, "-DME_CLOCK")}

_STATE_VARIABLES = [
    ("x", "output", "continuous", "m", None, None),
    ("der(x)", "local", "continuous", "m/s", None, 1),
    ("v", "{v_causality}", "continuous", "m/s", None, None),
    ("der(v)", "local", "continuous", "m/s2", None, 3),
]


def _variables(kind: str) -> list[tuple]:
    """``(name, causality, variability, unit or None, start or None, derivative-of index or
    None, type)`` in value-reference order (Reals, then Integers), as me_models.c numbers them."""
    if kind == "clock":  # no continuous states
        return [("period", "parameter", "fixed", "s", CLOCK_PERIOD, None, "Real"),
                ("t_last", "output", "discrete", "s", None, None, "Real"),
                ("terminate_at", "parameter", "fixed", "s", 1e300, None, "Real"),
                ("ticks", "output", "discrete", None, None, None, "Integer")]
    states = [(n, c.format(v_causality="local" if kind == "oscillator" else "output"), var, u, s, d, "Real")
              for n, c, var, u, s, d in _STATE_VARIABLES]
    if kind == "oscillator":
        p = OSCILLATOR
        return states + [
            ("drive", "input", "continuous", "m/s2", 0.0, None, "Real"),
            ("x_eq", "parameter", "fixed", "m", p["x_eq"], None, "Real"),
            ("omega", "parameter", "fixed", "rad/s", p["omega"], None, "Real"),
            ("zeta", "parameter", "fixed", None, p["zeta"], None, "Real"),
            ("x0", "parameter", "fixed", "m", p["x0"], None, "Real"),
            ("v0", "parameter", "fixed", "m/s", p["v0"], None, "Real"),
            ("fail_after", "parameter", "fixed", "s", 1e300, None, "Real")]
    p = END_STOP
    return states + [
        ("x_wall", "parameter", "fixed", "m", p["x_wall"], None, "Real"),
        ("e", "parameter", "fixed", None, p["e"], None, "Real"),
        ("a0", "parameter", "fixed", "m/s2", p["a0"], None, "Real"),
        ("a1", "parameter", "fixed", "m/s2", p["a1"], None, "Real"),
        ("t_switch", "parameter", "fixed", "s", p["t_switch"], None, "Real"),
        ("x0", "parameter", "fixed", "m", p["x0"], None, "Real"),
        ("v0", "parameter", "fixed", "m/s", p["v0"], None, "Real"),
        ("t_hit", "output", "discrete", "s", None, None, "Real"),
        ("t_switched", "output", "discrete", "s", None, None, "Real"),
        ("t_step_event", "output", "discrete", "s", None, None, "Real"),
        ("step_event_after", "parameter", "fixed", "s", p["step_event_after"], None, "Real"),
        ("hits", "output", "discrete", None, None, None, "Integer"),
        ("completed_steps", "output", "discrete", None, None, None, "Integer")]


def model_description(kind: str, tolerance: float | None = None) -> str:
    identifier, guid, indicators, stop, _ = _KINDS[kind]
    variables = _variables(kind)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f'<fmiModelDescription fmiVersion="2.0" modelName="{identifier}" guid="{guid}" '
             f'generationTool="ikf tests" variableNamingConvention="structured" '
             f'numberOfEventIndicators="{indicators}">',
             f'  <ModelExchange modelIdentifier="{identifier}" '
             f'completedIntegratorStepNotNeeded="{"false" if kind == "end_stop" else "true"}">',
             '    <SourceFiles><File name="me_models.c"/></SourceFiles>', '  </ModelExchange>',
             '  <UnitDefinitions>'] + [
        f'    <Unit name="{u}"/>' for u in ("m", "m/s", "m/s2", "s", "rad/s")] + [
        '  </UnitDefinitions>',
        f'  <DefaultExperiment startTime="0" stopTime="{stop}" stepSize="0.01"'
        + (f' tolerance="{tolerance}"' if tolerance is not None else "") + '/>',
        '  <ModelVariables>']
    counters = {"Real": 0, "Integer": 0}
    for name, causality, variability, unit, start, derivative, kind_ in variables:
        vr = counters[kind_]
        counters[kind_] += 1
        initial = "" if causality in ("input", "parameter") else ' initial="calculated"'
        if causality == "parameter":
            initial = ' initial="exact"'
        attributes = "".join(f' {k}="{v}"' for k, v in (("unit", unit), ("start", start), ("derivative", derivative))
                             if v is not None)
        lines.append(f'    <ScalarVariable name="{name}" valueReference="{vr}" causality="{causality}" '
                     f'variability="{variability}"{initial}><{kind_}{attributes}/></ScalarVariable>')
    index = {v[0]: i for i, v in enumerate(variables, start=1)}
    outputs = [v[0] for v in variables if v[1] == "output"]
    lines += ['  </ModelVariables>', '  <ModelStructure>', '    <Outputs>']
    lines += [f'      <Unknown index="{index[o]}"/>' for o in outputs]
    derivatives = [index[n] for n in ("der(x)", "der(v)") if n in index]
    lines += ['    </Outputs>'] + (['    <Derivatives>'] + [f'      <Unknown index="{i}"/>' for i in derivatives]
                                   + ['    </Derivatives>'] if derivatives else []) + ['    <InitialUnknowns>']
    unknowns = sorted({index[o] for o in outputs} | set(derivatives))
    lines += [f'      <Unknown index="{i}"/>' for i in unknowns]
    lines += ['    </InitialUnknowns>', '  </ModelStructure>', '</fmiModelDescription>', '']
    return "\n".join(lines)


def build_me_fmu(kind: str, output: Path, tolerance: float | None = None) -> Path:
    """Compile ``tests/me_models.c`` as the model-exchange-only FMU ``kind`` (``oscillator``,
    ``end_stop`` or ``clock``) into ``output``."""
    from ikf.cosim.native_build import _compile_and_pack

    output = Path(output)
    root = output.parent / f".{output.stem}_build"
    shutil.rmtree(root, ignore_errors=True)
    (root / "sources").mkdir(parents=True)
    (root / "modelDescription.xml").write_text(model_description(kind, tolerance), encoding="utf-8")
    shutil.copy2(HERE / "me_models.c", root / "sources" / "me_models.c")
    identifier, define = _KINDS[kind][0], _KINDS[kind][4]
    _compile_and_pack(root, identifier, 2, ["me_models.c"], [define], output)
    shutil.rmtree(root)
    return output


def oscillator_closed_form(t: np.ndarray, x_eq: float, omega: float, zeta: float, x0: float, v0: float):
    """The undriven damped oscillator's position and velocity at ``t`` (underdamped), m and m/s."""
    wd = omega * math.sqrt(1.0 - zeta ** 2)
    a = x0 - x_eq
    b = (v0 + zeta * omega * a) / wd
    decay = np.exp(-zeta * omega * t)
    c, s = np.cos(wd * t), np.sin(wd * t)
    x = x_eq + decay * (a * c + b * s)
    v = decay * ((-zeta * omega) * (a * c + b * s) + (-a * wd * s + b * wd * c))
    return x, v


def end_stop_closed_form(t: np.ndarray, x_wall: float, e: float, a0: float, a1: float, t_switch: float,
                         x0: float, v0: float, **_):
    """The end-stop cart's position and velocity at the sorted times ``t``, and its impact times:
    constant acceleration between events, found by solving each quadratic exactly."""
    x_out, v_out = np.empty_like(t), np.empty_like(t)
    hits = []
    time, x, v = 0.0, x0, v0
    j = 0
    while j < t.size:
        a = a0 if time < t_switch else a1
        # The next impact: x + v s + a s^2 / 2 = x_wall, s > 0 (approaching: the smallest root).
        gap, roots = x - x_wall, []
        if a == 0.0:
            if v < 0:
                roots = [-gap / v]
        else:
            disc = v * v - 2.0 * a * gap
            if disc >= 0:
                roots = [r for r in ((-v - math.sqrt(disc)) / a, (-v + math.sqrt(disc)) / a) if r > 1e-12]
        impact = time + min(roots) if roots else math.inf
        end = min(impact, t_switch if time < t_switch else math.inf)
        while j < t.size and t[j] <= end:
            s = t[j] - time
            x_out[j], v_out[j] = x + v * s + 0.5 * a * s * s, v + a * s
            j += 1
        if math.isinf(end):
            break
        s = end - time
        x, v, time = x + v * s + 0.5 * a * s * s, v + a * s, end
        if end == impact:
            x, v = x_wall, -e * v
            hits.append(end)
    return x_out, v_out, [h for h in hits if h <= t[-1]]
