"""The native fused estimator FMU (several sensors; FMI 2.0 and 3.0, CasADi-generated C)
against the in-process fused filter (``ikf run --sensor``) bit for bit, and its FMI
machinery: validation, state with the lag history, reset, two instances, bad parameters.
No Python FMU is loaded here (the Python fused FMU is only described)."""

from __future__ import annotations

import re
import zipfile

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from ikf.cli.main import main
from ikf.core.kalman import GATED, MISSED, USED
from ikf.core.noise_table import NoiseTable
from ikf.cosim.build import build_fmu
from ikf.estimation.fusion import FusedLog, fused_estimate, fused_models
from ikf.estimation.study import DEFAULT_Q1, speed_q
from ikf.io import model_to_json
from fmu_helpers import session_value
from native_helpers import Native, interleaved
from test_fmu_fused import P0_M2, Q_M2, SETS, by_reading_pass, course, subset

#: noise_mode -> the fused filter of `ikf run --sensor` it is (kind, --r-rule).
MODES = {0: ("conventional", "per-bin"), 1: ("proposed", "per-bin"), 2: ("proposed", "continuous")}


def with_gaps(log: FusedLog) -> FusedLog:
    """The course with readings missing: a gap per sensor at its own place, and one step none reads."""
    readings = {}
    for s, (name, values) in enumerate(log.readings.items()):
        values = values.copy()
        values[40 + 17 * s: 46 + 17 * s] = np.nan
        values[150] = np.nan
        readings[name] = values
    return FusedLog(log.time_s, log.v_odo_mps, readings, log.x_ref_m)


def native_fused(tmp_path_factory, count, fmi):
    def compute():
        channels, _ = subset(*course(tmp_path_factory), SETS[count])
        return build_fmu("estimator", tmp_path_factory.getbasetemp() / f"native_fused{count}_{fmi}.fmu",
                         sensors=channels, q_m2=Q_M2, fmi=fmi)
    return session_value(tmp_path_factory, f"native_fused_{count}_{fmi}", compute)


def drive(unit, log, names, k0=0, k1=None):
    """Step the unit through the log; every output per step."""
    k1 = log.n_steps if k1 is None else k1
    wanted = ["x_hat", "err_hat", "P", "x_dr"] + [f"{s}_{o}" for s in names for o in ("status", "R", "K", "innovation")]
    out = {name: np.empty(k1 - k0) for name in wanted}
    for k in range(k0, k1):
        unit.set("v_odo", float(log.v_odo_mps[k]))
        for s in names:
            unit.set(f"{s}_voltage", float(log.readings[s][k]))
        for name in wanted:
            out[name][k - k0] = unit.get(name)
        if k + 1 < log.n_steps:
            unit.step(float(log.time_s[k]), float(log.time_s[k + 1] - log.time_s[k]))
    return out


def drive_default(path, log, names, x0):
    unit = Native(path, "fused").start(x0=x0, P0=P0_M2, gate=9.0)
    out = drive(unit, log, names)
    unit.free()
    return out


def assert_same_outputs(got, expected):
    for name, values in expected.items():
        np.testing.assert_array_equal(got[name], values, err_msg=name)


def assert_same_as_pass(out, x_dr, result, names):
    """The FMU's outputs against a fused pass, to the bit (NaN where NaN)."""
    same = np.testing.assert_array_equal
    same(out["x_dr"], x_dr)
    same(out["x_hat"], x_dr - result.err_post)
    same(out["err_hat"], result.err_post)
    same(out["P"], result.p_post)
    for s, name in enumerate(names):
        same(out[f"{name}_status"], result.status[:, s])
        same(out[f"{name}_K"], result.gain[:, s])
        same(out[f"{name}_innovation"], result.innovation[:, s])
        same(out[f"{name}_R"], np.where(result.observed[:, s], result.r[:, s], np.nan))


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("count", [2, 6])
def test_the_native_fused_estimator_is_bit_identical_to_the_fused_pass(tmp_path_factory, count, fmi):
    channels, log = subset(*course(tmp_path_factory), SETS[count])
    log = with_gaps(log)
    names = tuple(c.name for c in channels)
    path = native_fused(tmp_path_factory, count, fmi)
    x0 = float(log.x_ref_m[0])
    for mode, (kind, rule) in MODES.items():
        oracle = fused_estimate(log, channels, fused_models(channels, kind, r_rule=rule), Q_M2, x0, P0_M2, gate=9.0)
        unit = Native(path, "fused").start(noise_mode=mode, x0=x0, P0=P0_M2, gate=9.0)
        assert not unit.errors(), unit.messages
        out = drive(unit, log, names)
        unit.free()
        np.testing.assert_array_equal(out["x_hat"], oracle.x_hat_m)
        assert_same_as_pass(out, oracle.x_dr_m, oracle.result, names)
        status = oracle.result.status
        assert (status == USED).any(axis=0).all() and (status[150] == MISSED).all()
        if count == 6 and mode == 1:
            assert (status == GATED).any()
    # ikf run's per-step Q, q0 + q1 (v dt)^2 (its default has q1 = 3)
    q = speed_q(log.v_odo_mps, log.time_s, Q_M2, DEFAULT_Q1)
    oracle = fused_estimate(log, channels, fused_models(channels, "proposed"), q, x0, P0_M2, gate=9.0)
    unit = Native(path, "fused").start(q1=DEFAULT_Q1, x0=x0, P0=P0_M2, gate=9.0)
    out_q1 = drive(unit, log, names)
    unit.free()
    assert_same_as_pass(out_q1, oracle.x_dr_m, oracle.result, names)
    assert np.ptp(q) > 0 and not np.array_equal(out_q1["P"], drive_default(path, log, names, x0)["P"])
    # The lags are at work: without them the same readings give another estimate.
    no_lag = [c._replace(lag_s=0.0) for c in channels]
    other = fused_estimate(log, no_lag, fused_models(no_lag, "conventional"), Q_M2, x0, P0_M2, gate=9.0)
    assert np.abs(other.x_hat_m - out["x_hat"]).max() > 1e-4


@pytest.mark.parametrize("fmi", [2, 3])
def test_acceptance_by_the_reading_and_the_gate_off_equal_the_fused_pass(tmp_path_factory, fmi):
    channels, log = subset(*course(tmp_path_factory), SETS[2])
    log = with_gaps(log)
    names = tuple(c.name for c in channels)
    path = native_fused(tmp_path_factory, 2, fmi)
    x0 = float(log.x_ref_m[0])
    for gate in (0.0, 4.0):
        x_dr, result = by_reading_pass(channels, log, x0, gate)
        unit = Native(path, "fused").start(accept=0, gate=gate, x0=x0, P0=P0_M2)
        out = drive(unit, log, names)
        unit.free()
        assert_same_as_pass(out, x_dr, result, names)


def test_ikf_run_on_a_log_with_empty_cells_gives_the_fmus_numbers(tmp_path, tmp_path_factory, capsys):
    """The CLI end to end: `ikf run --sensor` on a CSV with empty cells, the FMU built by
    `ikf fmu build estimator --sensor` on the same values (the models read from the same files)."""
    channels, log = subset(*course(tmp_path_factory), SETS[2])
    log = with_gaps(log)
    names = [c.name for c in channels]
    columns = {"t": log.time_s, "v": log.v_odo_mps, **{f"raw_{n}": log.readings[n] for n in names}}
    lines = [",".join(columns)]
    for k in range(log.n_steps):
        lines.append(",".join("" if np.isnan(a[k]) else repr(float(a[k])) for a in columns.values()))
    (tmp_path / "log.csv").write_text("\n".join(lines) + "\n")
    sensors, lags = [], []
    for c in channels:
        (tmp_path / f"{c.name}.json").write_text(model_to_json(c.sensor, c.table))
        sensors += ["--sensor", f"{c.name}={tmp_path / (c.name + '.json')}"]
        lags += ["--lag", f"{c.name}={c.lag_s!r}"]
    assert main(["fmu", "build", "estimator", *sensors, *lags, "--fmi", "3", "-o", str(tmp_path / "f.fmu")]) == 0
    assert "FMI 3.0 co-simulation" in capsys.readouterr().out
    x0 = float(log.x_ref_m[0])
    run_sensors = [a.replace("=", f"=raw_{a.split('=')[0]}:", 1) if a.endswith(".json") else a for a in sensors]
    for mode, (kind, rule) in MODES.items():
        out_csv = tmp_path / f"run{mode}.csv"
        assert main(["run", str(tmp_path / "log.csv"), "--time", "t", "--velocity", "v", *run_sensors, *lags,
                     "--q", repr(Q_M2), "--x0", repr(x0), "--p0", repr(P0_M2), "--gate", "9", "--r-rule", rule,
                     "-o", str(out_csv)]) == 0
        capsys.readouterr()
        table = np.genfromtxt(out_csv, delimiter=",", names=True)
        unit = Native(tmp_path / "f.fmu", "fused").start(noise_mode=mode, Q=Q_M2, x0=x0, P0=P0_M2, gate=9.0)
        out = drive(unit, log, names)
        unit.free()
        np.testing.assert_array_equal(out["x_hat"], table[f"x_hat_{kind}_m"])
        if kind == "proposed":
            for name in names:
                np.testing.assert_array_equal(out[f"{name}_status"], table[f"{name}_status"])
                np.testing.assert_array_equal(out[f"{name}_K"], table[f"{name}_gain"])
    # Without --q, ikf run's Q is q0 + q1 (v dt)^2 per step: the FMU's Q and q1.
    assert main(["run", str(tmp_path / "log.csv"), "--time", "t", "--velocity", "v", *run_sensors, *lags,
                 "--x0", repr(x0), "--p0", repr(P0_M2), "--gate", "9", "-o", str(tmp_path / "default.csv")]) == 0
    capsys.readouterr()
    table = np.genfromtxt(tmp_path / "default.csv", delimiter=",", names=True)
    q0 = float(speed_q(log.v_odo_mps, log.time_s, None, 0.0)[0])  # its default q0 (q1 = 0: the same every step)
    unit = Native(tmp_path / "f.fmu", "fused").start(Q=q0, q1=DEFAULT_Q1, x0=x0, P0=P0_M2, gate=9.0)
    out = drive(unit, log, names)
    unit.free()
    np.testing.assert_array_equal(out["x_hat"], table["x_hat_proposed_m"])


@pytest.mark.parametrize("fmi", [2, 3])
def test_validate_sources_and_the_python_fused_fmus_variables(tmp_path_factory, tmp_path, fmi):
    path = native_fused(tmp_path_factory, 2, fmi)
    assert validate_fmu(str(path)) == []
    names = zipfile.ZipFile(path).namelist()
    assert {"sources/fused_estimator.c", "sources/estimator_shell.h", "sources/estimator_shell.inc",
            "sources/ikf_generated.c", "sources/ikf_model.h"} <= set(names)
    assert f"binaries/{'linux64' if fmi == 2 else 'x86_64-linux'}/IkfFusedEstimator.so" in names
    assert not [n for n in names if n.endswith(".py")]
    if fmi == 3:
        assert {"sources/buildDescription.xml", "sources/estimator_fmi3.inc"} <= set(names)
        return
    channels, _ = subset(*course(tmp_path_factory), SETS[2])
    python = build_fmu("estimator_py", tmp_path / "py.fmu", sensors=channels, q_m2=Q_M2)
    native_md, python_md = read_model_description(str(path)), read_model_description(str(python))
    native = {v.name: v for v in native_md.modelVariables}
    py = {v.name: v for v in python_md.modelVariables}
    assert set(native) == set(py)
    for name, v in py.items():
        w = native[name]
        assert (w.type, w.causality, w.variability, w.unit, w.description) == \
            (v.type, v.causality, v.variability, v.unit, v.description), name
        if v.start is not None:
            assert float(w.start) == float(v.start), name
    deps = {md: {u.variable.name: {d.name for d in u.dependencies} for u in md.outputs} for md in (native_md, python_md)}
    assert deps[native_md] == deps[python_md]


@pytest.mark.parametrize("fmi", [2, 3])
def test_state_restores_estimate_covariance_gate_runs_and_lag_history(tmp_path_factory, fmi):
    channels, log = subset(*course(tmp_path_factory), SETS[6])
    names = tuple(c.name for c in channels)
    path = native_fused(tmp_path_factory, 6, fmi)
    x0 = float(log.x_ref_m[0])
    unit = Native(path, "a").start(x0=x0, P0=P0_M2)
    drive(unit, log, names, 0, 100)
    state = unit.get_state()
    blob = unit.serialize(state)
    first = drive(unit, log, names, 100, 200)
    unit.set_state(state)
    assert_same_outputs(drive(unit, log, names, 100, 200), first)
    unit.free_state(state)
    # Into a fresh instance started elsewhere with another history: everything travels.
    other = Native(path, "b", unzipdir=unit.unzipdir).start(x0=x0 + 0.5, P0=1.0, Q=1e-3)
    drive(other, log, names, 0, 30)
    restored = other.deserialize(blob)
    other.set_state(restored)
    assert other.get("x0") == x0 and other.get("sonar_slow.lag") == channels[5].lag_s
    assert_same_outputs(drive(other, log, names, 100, 200), first)
    other.free_state(restored)
    with pytest.raises(FMICallException):
        other.deserialize(blob[:-8])
    assert "serialized state" in other.errors()[-1]
    unit.free()
    other.free()
    oracle = fused_estimate(log, channels, fused_models(channels, "proposed"), Q_M2, x0, P0_M2)
    np.testing.assert_array_equal(first["x_hat"], oracle.x_hat_m[100:200])


@pytest.mark.parametrize("fmi", [2, 3])
def test_reset_and_two_instances(tmp_path_factory, fmi):
    channels, log = subset(*course(tmp_path_factory), SETS[2])
    names = tuple(c.name for c in channels)
    path = native_fused(tmp_path_factory, 2, fmi)
    x0 = float(log.x_ref_m[0])
    unit = Native(path, "a").start(x0=0.9, Q=1e-6, noise_mode=0)
    drive(unit, log, names, 0, 20)
    unit.fmu.reset()
    assert unit.get("Q") == Q_M2 and unit.get("noise_mode") == 1
    unit.start(x0=x0, P0=P0_M2)
    assert unit.get("x_dr") == x0 and unit.get("sonar_voltage") == 0.0
    alone = drive(unit, log, names)  # from the start again: the run of a new instance
    unit.free()
    a = Native(path, "a").start(x0=x0, P0=P0_M2)
    b = Native(path, "b").start(x0=0.5, noise_mode=0, Q=1e-4)
    inputs = {"v_odo": log.v_odo_mps, **{f"{s}_voltage": log.readings[s] for s in names}}
    np.testing.assert_array_equal(np.array(interleaved(a, b, log.time_s, inputs, 120)), alone["x_hat"][:120])
    a.free()
    b.free()


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("name, value, message", [
    ("Q", -1.0, r"parameter Q must be finite and > 0 m\^2, got -1"),
    ("q1", -3.0, r"parameter q1 must be finite and >= 0, got -3"),
    ("noise_mode", 3, r"parameter noise_mode must be 0 .* got 3"),
    ("accept", 5, r"parameter accept must be 0 .* got 5"),
    ("gate", -1.0, r"parameter gate must be finite and >= 0"),
    ("P0", 0.0, r"parameter P0 must be finite and > 0"),
    ("x0", float("nan"), r"parameter x0 must be finite m, got nan"),
    ("sonar.lag", -0.1, r"parameter sonar\.lag must be finite and >= 0 s, got -0.1"),
])
def test_a_bad_parameter_is_an_error_naming_it(tmp_path_factory, fmi, name, value, message):
    unit = Native(native_fused(tmp_path_factory, 2, fmi), "est")
    unit.refused_start(name, value, message)
    assert np.isnan(unit.get("x_hat")) and unit.get("sonar_status") == MISSED
    with pytest.raises(FMICallException):
        unit.step(0.0, 0.05)
    unit.free()


def test_a_fixed_lag_a_tunable_mode_a_sensor_without_continuous_fit_and_the_history_bound(tmp_path_factory,
                                                                                         tmp_path):
    channels, log = subset(*course(tmp_path_factory), SETS[2])
    unit = Native(native_fused(tmp_path_factory, 2, 2), "est").start()
    unit.set("sonar_voltage", float(log.readings["sonar"][0]))
    unit.step(0.0, 0.05)
    with pytest.raises(FMICallException):
        unit.set("sonar.lag", 1.0)
    assert "parameter sonar.lag is fixed after initialisation" in unit.errors()[-1]
    unit.set("noise_mode", 7)  # tunable: refused at the next step, mended, it goes on
    with pytest.raises(FMICallException):
        unit.step(0.05, 0.05)
    assert "parameter noise_mode must be" in unit.errors()[-1]
    unit.set("noise_mode", 2)
    unit.step(0.05, 0.05)
    assert np.isfinite(unit.get("x_hat"))
    unit.free()
    # A model file without a continuous noise fit: modes 0 and 1 run, 2 is refused naming the sensor.
    t = channels[0].table
    plain = NoiseTable(edges_v=t.edges_v, mean_v=t.mean_v, std_v=t.std_v, count=t.count)
    old = [channels[0]._replace(table=plain), channels[1]]
    path = build_fmu("estimator", tmp_path / "old.fmu", sensors=old)
    for mode in (0, 1):
        Native(path, "est").start(noise_mode=mode).free()
    unit = Native(path, "est")
    unit.refused_start("noise_mode", 2, f"sensor {old[0].name}: noise_mode 2 cannot run with its model: the noise "
                       "table has no continuous")
    unit.free()
    # The lag history holds a bounded number of samples: a lag of more steps is refused, naming it.
    unit = Native(native_fused(tmp_path_factory, 2, 2), "est").start()
    unit.set("v_odo", 0.1)
    h, k = 5e-5, 0
    with pytest.raises(FMICallException):
        for k in range(8000):  # 0.3 s of lag is 6000 such steps
            unit.step(k * h, h)
    assert re.search(r"the longest sensor lag, 0\.3 s, spans more than 4095 communication steps of 5e-05 s",
                     unit.errors()[-1])
    travelled = 0.0
    for _ in range(k):  # the refused step did not move the state
        travelled += h * 0.1
    assert k == 4095 and unit.get("x_dr") == unit.get("x0") + travelled
    unit.free()


@pytest.mark.parametrize("fmi", [2, 3])
def test_200_instantiate_free_cycles_do_not_grow_the_memory(tmp_path_factory, fmi):
    unit = Native(native_fused(tmp_path_factory, 6, fmi), "cycled")
    grown = unit.memory_growth({f"{name}_voltage": 1.0 for name in SETS[6]})
    # An FMU state holds the lag history (64 KiB): 200 leaked instances or states would be megabytes,
    # a leak of 80 bytes a cycle 16 KB.
    assert grown < 16384, f"the heap in use grew by {grown} bytes over 200 cycles"


def test_fmi3_needs_the_native_fused_estimator(tmp_path_factory, tmp_path, capsys):
    channels, _ = course(tmp_path_factory)
    (tmp_path / "m.json").write_text(model_to_json(channels[2].sensor, channels[2].table))
    code = main(["fmu", "build", "estimator_py", "--sensor", f"a={tmp_path / 'm.json'}", "--fmi", "3", "-o",
                 str(tmp_path / "x.fmu")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("ikf fmu build: error: --fmi 3: only the native estimator") and \
        len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.fmu").exists()
