"""Property-based tests (hypothesis): the filter update's invariants, round trips of the
model, system and CSV files, and the shape and unit checks."""

from __future__ import annotations

import math
import re
import string
import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ikf.core.checks import check_array
from ikf.core.errors import CalibrationError, InputValueError
from ikf.core.kalman import step, update
from ikf.core.noise_table import NoiseTable
from ikf.cosim.system import Connection, FmuSpec, Signal, System, to_toml
from ikf.io import model_to_json, read_columns, read_model, write_columns
from ikf.models.calibration import MAX_PLAUSIBLE_DISTANCE_M, check_units

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
variances = st.floats(min_value=1e-12, max_value=1e6, allow_nan=False, allow_infinity=False)
errors_m = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)


@SETTINGS
@given(err=errors_m, p=variances, z=errors_m, r=variances)
def test_update_gain_is_a_fraction_and_shrinks_the_variance(err, p, z, r):
    err_post, p_post, gain, innovation, s = update(err, p, z, r)
    assert 0.0 < gain < 1.0 or (gain == 1.0 and r / p < 1e-15) or (gain == 0.0 and p / r < 1e-15)
    assert p_post <= min(p, r) * (1 + 4e-16)  # a rounding of the product at most
    assert s == p + r and innovation == z - err
    # The posterior lies between the prior and the measurement.
    assert min(err, z) - 1e-12 <= err_post <= max(err, z) + 1e-12


@SETTINGS
@given(err=errors_m, p=variances, q=variances)
def test_a_missed_step_only_predicts(err, p, q):
    out = step(err, p, math.nan, 1e-4, q)
    assert (out[0], out[1], out[2], out[5]) == (err, p, 0.0, False)
    assert out[6] == err and out[7] == p + q


@st.composite
def noise_tables(draw):
    n = draw(st.integers(min_value=1, max_value=12))
    low = draw(st.floats(min_value=0.1, max_value=1.0))
    widths = draw(st.lists(st.floats(min_value=0.01, max_value=0.5), min_size=n, max_size=n))
    edges = low + np.concatenate([[0.0], np.cumsum(widths)])
    mean = edges[:-1] + 0.5 * np.diff(edges)
    # A std below the bin's width (a model file with a wider one is refused as millivolts).
    std = np.array([draw(st.floats(min_value=1e-4, max_value=0.9 * w)) for w in widths])
    count = np.array(draw(st.lists(st.integers(min_value=2, max_value=10**6), min_size=n, max_size=n)))
    return NoiseTable(edges_v=edges, mean_v=mean, std_v=std, count=count, source=draw(st.text(max_size=20)))


@SETTINGS
@given(table=noise_tables())
def test_model_file_round_trip(tmp_path, sensor, table):
    path = tmp_path / "model.json"
    path.write_text(model_to_json(sensor, table), encoding="utf-8")
    sensor_back, table_back = read_model(path)
    for attr in ("edges_v", "mean_v", "std_v", "count"):
        np.testing.assert_array_equal(getattr(table_back, attr), getattr(table, attr))
    assert table_back.source == table.source
    np.testing.assert_array_equal(sensor_back.voltage(np.linspace(0.3, 1.2, 7)), sensor.voltage(np.linspace(0.3, 1.2, 7)))


names = st.text(alphabet=string.ascii_lowercase + "_", min_size=1, max_size=8).filter(lambda s: s[0] != "_")
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@SETTINGS
@given(fmu_names=st.lists(names, min_size=2, max_size=4, unique=True), step_s=st.floats(1e-4, 1.0),
       steps=st.integers(1, 10_000), offset=finite, scale=finite.filter(lambda x: x != 0),
       seed=st.integers(0, 2**31 - 1))
def test_system_file_round_trip(tmp_path, fmu_names, step_s, steps, offset, scale, seed):
    for name in fmu_names:
        (tmp_path / f"{name}.fmu").write_bytes(b"")
    fmus = tuple(FmuSpec(n, (tmp_path / f"{n}.fmu").resolve(), {"seed": seed}) for n in fmu_names)
    connections = tuple(Connection(a, "y", b, "u", offset, scale) for a, b in zip(fmu_names, fmu_names[1:]))
    system = System("s", fmus, connections, step_s, step_s * steps, 0.0, Signal(fmu_names[0], "y", offset, scale),
                    (fmu_names[-1],))
    text = to_toml(system.to_dict(relative_to=tmp_path))
    back = System.from_dict(tomllib.loads(text), base_dir=tmp_path, source="s.toml")
    assert back.to_dict() == system.to_dict()


@SETTINGS
@given(columns=st.dictionaries(names, st.lists(finite, min_size=3, max_size=3), min_size=1, max_size=5))
def test_csv_round_trip_keeps_every_bit(tmp_path, columns):
    path = tmp_path / "c.csv"
    write_columns(path, {k: np.array(v) for k, v in columns.items()})
    back = read_columns(path, {k: k for k in columns}).values
    for key, values in columns.items():
        np.testing.assert_array_equal(back[key], np.array(values))


@SETTINGS
@given(shape=st.lists(st.integers(1, 4), min_size=1, max_size=3).map(tuple), bad=st.sampled_from([math.nan, math.inf, -1.0]))
def test_check_array_names_the_argument_and_the_bad_value(shape, bad):
    values = np.ones(shape)
    values.flat[-1] = bad
    with pytest.raises(InputValueError, match=r"^my_arg .*" + ("nan" if math.isnan(bad) else re.escape(repr(bad)))):
        check_array("my_arg", values, positive=True)
    with pytest.raises(InputValueError, match="my_arg"):
        check_array("my_arg", np.ones(shape), ndim=len(shape) + 1)


@SETTINGS
@given(factor=st.sampled_from([100.0, 1000.0]), top=st.floats(0.2, 3.0))
def test_distances_in_cm_or_mm_are_refused(factor, top):
    distance = np.linspace(0.15, top, 20) * factor
    if distance.max() <= MAX_PLAUSIBLE_DISTANCE_M:  # still plausible as metres (a 20 m ranger)
        check_units(distance, np.full(20, 1.0))
        return
    with pytest.raises(CalibrationError, match="look like centimetres or millimetres"):
        check_units(distance, np.full(20, 1.0))
