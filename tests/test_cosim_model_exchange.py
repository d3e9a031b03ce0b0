"""Plant FMUs that offer FMI 2.0 model exchange only, run by the fixed-step master.

The FMUs are small C models (``tests/me_models.c``, compiled by the project's native build
into the session's temporary folder, ``tests/me_fmus.py``) that check FMI 2.0's calling
sequence for model exchange: a call out of order fails them. Oracles: the closed forms of
their motion, the exact zero-order-hold discretisation of a linear plant (the matrix
exponential, SciPy), and FMPy's own ``simulate_fmu``.
"""

from __future__ import annotations

import json
import math
import re
import zipfile

import numpy as np
import pytest

from ikf.cli.main import main
from ikf.core.errors import CosimError
from ikf.cosim.master import run_system
from ikf.cosim.model_exchange import DEFAULT_TOLERANCE, integration_tolerance
from ikf.cosim.system import Connection, FmuSpec, System, load_system, to_toml

from me_fmus import CLOCK_PERIOD, END_STOP, OSCILLATOR, build_me_fmu, end_stop_closed_form, oscillator_closed_form


@pytest.fixture(scope="module")
def me(tmp_path_factory):
    folder = tmp_path_factory.mktemp("me")
    return {kind: build_me_fmu(kind, folder / f"{kind}.fmu") for kind in ("oscillator", "end_stop", "clock")}


@pytest.fixture(scope="module")
def cart(tmp_path_factory):
    from ikf.cosim.build import build_fmu

    return build_fmu("cart_c", tmp_path_factory.mktemp("cart") / "cart.fmu")


def _alone(path, stop, *, tolerance=None, parameters=None, record=(), step=0.01):
    return System("me", (FmuSpec("plant", path, dict(parameters or {}), tolerance),), (), step, stop,
                  record=tuple(record))


def test_an_oscillator_follows_its_closed_form_within_the_tolerance(me):
    errors = {}
    for tolerance in (1e-4, 1e-6, 1e-9):
        result = run_system(_alone(me["oscillator"], 10.0, tolerance=tolerance, record=["plant.v"]))
        x, v = oscillator_closed_form(result.time_s, **OSCILLATOR)
        assert result.points == 1001 and result.time_s[-1] == pytest.approx(10.0)
        errors[tolerance] = max(np.abs(result.values["plant.x"] - x).max(), np.abs(result.values["plant.v"] - v).max())
    for tolerance, error in errors.items():
        assert error < 100 * tolerance, (tolerance, error)  # amplitude 0.3 m, 0.6 m/s: within the tolerance
    assert errors[1e-9] < errors[1e-6] / 30 and errors[1e-6] < errors[1e-4] / 10  # and it converges


def test_the_tolerance_comes_from_the_system_file_else_the_fmu_else_the_default(me, tmp_path):
    from fmpy import read_model_description

    declared = build_me_fmu("oscillator", tmp_path / "declared.fmu", tolerance=1e-9)
    md, md_declared = (read_model_description(str(p)) for p in (me["oscillator"], declared))
    assert integration_tolerance(None, md) == DEFAULT_TOLERANCE == 1e-6
    assert integration_tolerance(None, md_declared) == 1e-9
    assert integration_tolerance(1e-3, md_declared) == 1e-3
    error = {}
    for name, path, tolerance in (("default", me["oscillator"], None), ("declared", declared, None),
                                  ("file", declared, 1e-4)):
        result = run_system(_alone(path, 10.0, tolerance=tolerance))
        error[name] = np.abs(result.values["plant.x"] - oscillator_closed_form(result.time_s, **OSCILLATOR)[0]).max()
    assert error["declared"] < error["default"] / 30 and error["file"] > error["default"] * 30
    # The system file's key, checked and written back.
    text = f'[system]\nstep = 0.01\nstop = 1.0\n[fmus.plant]\npath = "{declared}"\ntolerance = 1e-7\n'
    (tmp_path / "s.toml").write_text(text)
    system = load_system(tmp_path / "s.toml")
    assert system.fmus[0].tolerance == 1e-7 and system.to_dict()["fmus"]["plant"]["tolerance"] == 1e-7
    (tmp_path / "again.toml").write_text(to_toml(system.to_dict()))
    assert load_system(tmp_path / "again.toml").fmus[0].tolerance == 1e-7
    assert "tolerance" not in _alone(declared, 1.0).to_dict()["fmus"]["plant"]  # none given, none written
    for bad, message in (("0", "must be > 0"), ("2.0", "must be a relative tolerance below 1"),
                         ('"tight"', "must be a finite number")):
        (tmp_path / "bad.toml").write_text(text.replace("1e-7", bad))
        with pytest.raises(CosimError, match=rf"\[fmus.plant\] tolerance {message}"):
            load_system(tmp_path / "bad.toml")


def test_state_time_and_step_events_are_located(me):
    step = 0.01
    result = run_system(_alone(me["end_stop"], 8.0, tolerance=1e-9, step=step, record=["plant.der(v)"]))
    t = result.time_s
    x, v, hits = end_stop_closed_form(t, **END_STOP)
    assert len(hits) == 2 and all(not math.isclose(h / step, round(h / step)) for h in hits)  # between points
    values = result.values
    np.testing.assert_allclose(values["plant.x"], x, rtol=0, atol=1e-7)
    np.testing.assert_allclose(values["plant.v"], v, rtol=0, atol=1e-7)
    # The state events: each impact located within 1e-6 s of the closed form's, and noted by the FMU.
    assert values["plant.hits"][-1] == 2
    first = np.argmax(values["plant.hits"] >= 1)
    assert t[first - 1] < hits[0] <= t[first]
    assert abs(values["plant.t_hit"][first] - hits[0]) < 1e-6
    assert abs(values["plant.t_hit"][-1] - hits[1]) < 1e-6
    # The time event: stepped to exactly, between two communication points, and the acceleration switched there.
    assert values["plant.t_switched"][-1] == END_STOP["t_switch"]
    switched = t >= END_STOP["t_switch"]
    np.testing.assert_array_equal(values["plant.der(v)"], np.where(switched, END_STOP["a1"], END_STOP["a0"]))
    # The step event: asked for by fmi2CompletedIntegratorStep, handled in event mode at the end
    # of the first integrator step from step_event_after (within that communication step).
    after = END_STOP["step_event_after"]
    assert after <= values["plant.t_step_event"][-1] <= after + step
    assert values["plant.completed_steps"][-1] >= result.points - 1
    # At the default tolerance the events are still located to within the tolerance's reach.
    coarse = run_system(_alone(me["end_stop"], 8.0, step=step))
    assert abs(coarse.values["plant.t_hit"][-1] - hits[1]) < 1e-5
    np.testing.assert_allclose(coarse.values["plant.x"], x, rtol=0, atol=1e-5)


def test_an_fmu_without_continuous_states_runs_its_time_events(me):
    # No states to integrate (the integrator runs a dummy one): only time events, every 0.25 s.
    result = run_system(_alone(me["clock"], 2.0))
    t = result.time_s
    expected = np.floor(t / CLOCK_PERIOD + 1e-9)
    np.testing.assert_array_equal(result.values["plant.ticks"], expected)
    assert result.values["plant.ticks"][-1] == 8
    ticked = expected > 0
    np.testing.assert_array_equal(result.values["plant.t_last"][ticked], CLOCK_PERIOD * expected[ticked])
    # An FMU asking to terminate early is refused, naming it, the time and the call.
    with pytest.raises(CosimError, match=r"^plant: the FMU asked to terminate the simulation at t = 1 s "
                                         r"\(fmi2NewDiscreteStates\)"):
        run_system(_alone(me["clock"], 2.0, parameters={"terminate_at": 1.0}))


def test_an_input_fed_by_another_fmu_is_held_over_each_step(me, cart):
    from scipy.linalg import expm

    h = 0.01
    system = System("driven", (FmuSpec("cart", cart, {"mode": 1}), FmuSpec("plant", me["oscillator"], {}, 1e-10)),
                    (Connection("cart", "x", "plant", "drive", -5.0, 5.0),), h, 8.0, record=("plant.v",))
    result = run_system(system)
    u = result.values["plant.drive"]
    np.testing.assert_array_equal(u, -5.0 + 5.0 * result.values["cart.x"])
    assert np.count_nonzero(np.diff(u)) >= 600  # a new drive at every step the cart moves
    # The exact discretisation of x' = v, v' = -w^2 (x - x_eq) - 2 zeta w v + u, u held over each step.
    w, zeta, x_eq = OSCILLATOR["omega"], OSCILLATOR["zeta"], OSCILLATOR["x_eq"]
    a = np.array([[0.0, 1.0, 0.0], [-w * w, -2 * zeta * w, 1.0], [0.0, 0.0, 0.0]])
    phi = expm(a * h)
    state = np.array([OSCILLATOR["x0"] - x_eq, OSCILLATOR["v0"]])
    expected = np.empty((result.points, 2))
    for k in range(result.points):
        expected[k] = state
        state = phi[:2, :2] @ state + phi[:2, 2] * u[k]
    # The integrator restarts at every step whose drive changed, and each restart's error adds
    # up: over the 800 steps some hundred to thousand times the tolerance (1.4e-7 m/s at 1e-10).
    np.testing.assert_allclose(result.values["plant.x"], expected[:, 0] + x_eq, rtol=0, atol=1e-6)
    np.testing.assert_allclose(result.values["plant.v"], expected[:, 1], rtol=0, atol=1e-6)
    # The same input without the hold (each step's drive read at its end) would differ by far more.
    lagged = expected.copy()
    state = np.array([OSCILLATOR["x0"] - x_eq, OSCILLATOR["v0"]])
    for k in range(result.points):
        lagged[k] = state
        state = phi[:2, :2] @ state + phi[:2, 2] * u[min(k + 1, result.points - 1)]
    assert np.abs(lagged[:, 0] - expected[:, 0]).max() > 1e-4


def test_fmpy_simulates_the_same_trajectory(me):
    from fmpy import simulate_fmu

    for kind, stop in (("oscillator", 10.0), ("end_stop", 8.0)):
        result = run_system(_alone(me[kind], stop, tolerance=1e-8))
        theirs = simulate_fmu(str(me[kind]), fmi_type="ModelExchange", stop_time=stop, output_interval=0.01,
                              relative_tolerance=1e-8, output=["x"])
        times = np.asarray(theirs["time"])
        # FMPy records event points too (twice: before and after); compare at the regular points.
        regular = np.isclose(times / 0.01, np.round(times / 0.01), rtol=0, atol=1e-9)
        _, first = np.unique(np.round(times[regular] / 0.01).astype(int), return_index=True)
        x_fmpy = np.asarray(theirs["x"])[regular][first]
        assert x_fmpy.size == result.points
        np.testing.assert_allclose(result.values["plant.x"], x_fmpy, rtol=0, atol=1e-6)


@pytest.mark.forked
def test_the_quick_form_runs_the_estimator_against_a_model_exchange_plant(me, tmp_path, capsys):
    rows = tmp_path / "rows.csv"
    assert main(["cosim", "--plant", str(me["oscillator"]), "--position", "x", "--seed", "4", "--json",
                 "-o", str(rows)]) == 0
    out = json.loads(capsys.readouterr().out)
    figures = out["filters"]
    assert out["steps"] == 1001  # the plant's DefaultExperiment: 10 s in steps of 0.01 s
    assert all(math.isfinite(figures[name][m]) for name in ("estimator", "dead_reckoning") for m in figures[name])
    assert figures["estimator"]["rmse_m"] < figures["dead_reckoning"]["rmse_m"]
    table = np.genfromtxt(rows, delimiter=",", names=True, deletechars="")
    x, v = oscillator_closed_form(table["time_s"], **OSCILLATOR)
    np.testing.assert_allclose(table["truth_m"], x, rtol=0, atol=1e-5)
    np.testing.assert_allclose(table["sensor.distance"], x, rtol=0, atol=1e-5)
    # The velocity is the plant's exported der(x), not a finite difference: exact at the start too.
    np.testing.assert_allclose(table["odometry.v_true"], v, rtol=0, atol=1e-5)


def test_a_failing_call_names_the_fmu_and_the_call(me, capfd):
    with pytest.raises(CosimError, match=r"^plant: fmi2GetDerivatives at t = 0\.5\d* s returned error: "
                                         r"the derivatives failed at t = 0\.5"):
        run_system(_alone(me["oscillator"], 2.0, parameters={"fail_after": 0.5}))
    assert "[ERROR]" not in capfd.readouterr().err  # SUNDIALS' own handler prints nothing beside it
    with pytest.raises(CosimError, match=r"^plant: fmi2ExitInitializationMode returned error: "
                                         r"parameter omega must be > 0"):
        run_system(_alone(me["oscillator"], 1.0, parameters={"omega": -1.0}))


def _edited(path, out, *replacements):
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(out, "w") as target:
        for item in source.namelist():
            data = source.read(item)
            if item == "modelDescription.xml":
                for old, new in replacements:
                    assert old in data
                    data = data.replace(old, new)
            target.writestr(item, data)
    return out


def test_a_discrete_input_of_a_model_exchange_fmu_is_refused(me, tmp_path):
    discrete = _edited(me["oscillator"], tmp_path / "discrete.fmu",
                       (b'name="drive" valueReference="4" causality="input" variability="continuous"',
                        b'name="drive" valueReference="4" causality="input" variability="discrete"'))
    system = System("d", (FmuSpec("source", me["oscillator"], {}), FmuSpec("plant", discrete, {})),
                    (Connection("source", "x", "plant", "drive"),), 0.01, 0.1)
    with pytest.raises(CosimError, match=r"connection 1 \(source.x -> plant.drive\): plant.drive is a discrete input "
                                         r"of a model-exchange FMU"):
        run_system(system)


def test_an_fmu_offering_both_runs_as_co_simulation(me, tmp_path):
    # Declared for co-simulation too, the FMU is loaded as co-simulation: its binary has no
    # fmi2DoStep, and the message says which interface it was loaded as.
    both = _edited(me["oscillator"], tmp_path / "both.fmu",
                   (b"  <ModelExchange", b'  <CoSimulation modelIdentifier="MeOscillator"/>\n  <ModelExchange'))
    with pytest.raises(CosimError, match=r"plant: .*both.fmu's binary cannot be loaded as the co-simulation FMU "
                                         r".*undefined symbol: fmi2"):
        run_system(_alone(both, 0.1))


def test_a_chattering_model_is_refused_naming_the_fmu_and_the_step(me):
    # Pushed against the stop (0.1 m away, 1 m/s2) with a restitution e = 0.5, the cart bounces
    # ever faster: the impacts accumulate at t = sqrt(0.2) (1 + 2 e / (1 - e)) = 1.342 s (Zeno).
    zeno = {"a0": -1.0, "e": 0.5, "x0": 0.6, "v0": 0.0, "t_switch": 100.0}
    accumulation = math.sqrt(0.2) * (1.0 + 0.5 * 2.0 / (1.0 - 0.5))
    with pytest.raises(CosimError, match=r"^plant: more than 1000 events between t = (\S+) s and (\S+) s "
                                         r"\(chattering") as failure:
        run_system(_alone(me["end_stop"], 3.0, parameters=zeno))
    start, end = map(float, re.search(r"between t = (\S+) s and (\S+) s", str(failure.value)).groups())
    # Refused in the step the bounces accumulate in, or the one before (the last bounces, below
    # the integrator's absolute tolerance, end a few milliseconds early).
    assert end - start == pytest.approx(0.01) and start - 0.01 <= accumulation <= end + 0.01


def test_an_integer_input_without_a_variability_is_refused_as_discrete(me, tmp_path):
    # FMPy reads a missing variability attribute as "continuous", an Integer's too.
    from ikf.cosim.fmi import FmuUnit
    from ikf.cosim.master import _check
    from ikf.cosim.system import Connection, FmuSpec, System

    plant = FmuSpec("plant", me["oscillator"], {})
    system = System("s", (plant,), (Connection("plant", "x", "plant", "drive"),), 0.01, 1.0)
    unit = FmuUnit(plant, tmp_path)
    force = unit.variables["drive"]
    assert unit.kind == "me" and force.causality == "input" and force.variability == "continuous"
    force.type = "Integer"  # as the description of an Integer input without variability reads
    with pytest.raises(CosimError, match=r"plant\.drive is an Integer \(discrete\) input of a model-exchange FMU"):
        _check(system, {"plant": unit}, None)
