"""`ikf calibrate` on CSV files as real rigs write them (issue 9).

A course rig logs a time column, a laser reference and several sensors recorded together;
loggers and spreadsheets write distances in cm or mm, readings in volts, millivolts, ADC
counts or a ranger's cm, with semicolons and decimal commas, a byte-order mark, CRLF line
ends, quoted headers, comment lines, a units row, missing-value words and a header repeated
where the logger restarted. Each is read as the plain file is (the reader's arrays compared
cell for cell), each calibrates with only --distance and --voltage (and --distance-unit for
cm or mm), and each refusal is one line naming what in the data caused it and an option
`ikf calibrate` has.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from ikf.cli.main import build_parser
from ikf.core.errors import LogError
from ikf.io import read_columns
from ikf.models.sweeps import ADC_STEP_V, DROPOUT_FRACTION, Sweep, rig_track, sweep, sweep_models, true_bin_std

from test_cli import run_cli

#: The course rig's sensors: column name -> sensor kind of :mod:`ikf.models.sweeps`.
COURSE = {"ir02": "GP2Y0A02YK0F", "ir21": "GP2Y0A21YK", "ir41": "GP2Y0A41SK", "ir710": "GP2Y0A710K0F",
          "us1": "ultrasonic", "us2": "ultrasonic"}
#: The track the rig drives (m): into the fold-back of the near sensors, beyond the far ones' floor.
TRACK_M = (0.04, 3.4)


def calibrate_options() -> set[str]:
    """Every option string `ikf calibrate` has (what a refusal may name)."""
    parser = build_parser()
    commands = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    return set(commands["calibrate"]._option_string_actions)


def assert_refused_naming_options(code, err, pattern):
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert re.search(pattern, err), err
    named = set(re.findall(r"--[a-z][a-z-]*", err))
    assert named <= calibrate_options(), named - calibrate_options()


def cell(value: float, digits: int = 4) -> str:
    return "" if np.isnan(value) else f"{value:.{digits}f}"


@pytest.fixture(scope="module")
def course():
    """One rig track, every sensor's readings from its own model along it, as one log."""
    rng = np.random.default_rng(20261217)
    distance = rig_track(6000, TRACK_M, rng)
    sweeps = {}
    for name, kind in COURSE.items():
        model = sweep_models()[kind]
        clean = model.clean(distance)
        reading, std, spike = model.read(clean, rng, DROPOUT_FRACTION)
        sweeps[name] = Sweep(distance, reading, clean, std, spike, model)
    lost = rng.random(distance.size) < 0.002  # the laser lost the target: an empty reference cell
    return sweeps, np.where(lost, np.nan, np.round(distance, 4))


def write_course(path, course):
    sweeps, laser = course
    rows = ["t_s,laser_m," + ",".join(sweeps)]
    rows += [f"{k / 17:.3f},{cell(laser[k])}," + ",".join(cell(sw.reading[k]) for sw in sweeps.values())
             for k in range(laser.size)]
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture(scope="module")
def course_csv(tmp_path_factory, course):
    return write_course(tmp_path_factory.mktemp("course") / "course.csv", course)


# The GP2Y0A41SK's 4-35 cm get about 300 of the course's samples: fewer than 10 bins of 30 when
# the rig's stops pile them up at a few distances; calibrate then makes fewer bins.
@pytest.mark.parametrize("name", list(COURSE))
def test_a_course_rig_log_calibrates_every_sensor_with_only_the_two_columns(capsys, tmp_path, course, course_csv,
                                                                          name):
    sweeps, laser = course
    sw = sweeps[name]
    model = tmp_path / f"{name}.json"
    code, out, err = run_cli(capsys, "calibrate", str(course_csv), "--distance", "laser_m", "--voltage", name,
                             "-o", str(model))
    assert code == 0 and err == "", err
    document = json.loads(model.read_text())
    section = document["calibration"]
    assert section["sensor_kind"] == ("linear" if sw.model.name == "ultrasonic" else "ir")
    # Every row with an empty reference or reading is dropped and counted, no more.
    assert section["samples"]["dropped_not_finite"] == int(np.sum(np.isnan(laser) | np.isnan(sw.reading)))
    # The branch found covers most of the true one (on the track), and little beyond it.
    near, far = max(sw.model.branch_m[0], TRACK_M[0]), min(sw.model.branch_m[1], TRACK_M[1])
    found = section["valid_branch"]["near_m"], section["valid_branch"]["far_m"]
    assert min(far, found[1]) - max(near, found[0]) >= 0.85 * (far - near), found
    assert max(0.0, near - found[0]) + max(0.0, found[1] - far) <= 0.05 * (far - near), found
    # Each bin's noise against the generator's own: the 95 % intervals cover it (most bins).
    from ikf.api import load_model

    sensor, table = load_model(model)[:2]
    truth = true_bin_std(sw, found, sensor, table)
    low, high = table.std_ci_v.T
    assert np.mean((low <= truth) & (truth <= high)) >= 0.8, table.std_v / truth
    assert f"wrote {model}" in out


def _plain(sw: Sweep) -> list[list[str]]:
    return [[f"{k / 17:.3f}", f"{d:.4f}", cell(v)] for k, (d, v) in enumerate(zip(sw.distance_m, sw.reading))]


def _text(header, rows, sep=",", end="\n") -> str:
    return end.join(sep.join(r) for r in [header, *rows]) + end


#: Ways loggers and spreadsheets write the plain ``t_s,dist,reading`` file; each reads as it does.
DIALECTS = {
    "semicolon": lambda h, r: _text(h, r, ";"),
    "tab": lambda h, r: _text(h, r, "\t"),
    "semicolon, decimal comma": lambda h, r: _text(h, [[c.replace(".", ",") for c in row] for row in r], ";"),
    "tab, decimal comma": lambda h, r: _text(h, [[c.replace(".", ",") for c in row] for row in r], "\t"),
    "BOM and CRLF": lambda h, r: "\ufeff" + _text(h, r, end="\r\n"),
    "quoted": lambda h, r: _text([f'"{c}"' for c in h], [[f'"{c}"' for c in row] for row in r]),
    "spaces around commas": lambda h, r: _text([f" {c} " for c in h], r, " , "),
    "trailing empty columns": lambda h, r: _text(h + ["", ""], [row + ["", ""] for row in r]),
    "comment lines": lambda h, r: "# rig 3, run 7\n# 17 Hz\n" + _text(h, r[:100] + [["# paused"]] + r[100:]),
    "a units row": lambda h, r: _text(h, [["[s]", "[m]", "[V]"], *r]),
    "the header repeated (logger restarted)": lambda h, r: _text(h, r[:700] + [h] + r[700:]),
    "Excel's sep= line": lambda h, r: "sep=;\n" + _text(h, r, ";"),
    "missing-value words": lambda h, r: _text(h, [row[:2] + [["NA", "N/A", "#N/A", "null", "-", "inf", "NaN"][k % 7]]
                                                  if row[2] == "" else row for k, row in enumerate(r)]),
}


@pytest.fixture(scope="module")
def base_sweep():
    return sweep("GP2Y0A21YK", np.random.default_rng(9), n=1500)


@pytest.mark.parametrize("dialect", DIALECTS)
def test_every_dialect_reads_as_the_plain_file(tmp_path, base_sweep, dialect):
    header, rows = ["t_s", "dist", "reading"], _plain(base_sweep)
    (tmp_path / "plain.csv").write_text(_text(header, rows))
    (tmp_path / "other.csv").write_bytes(DIALECTS[dialect](header, rows).encode("utf-8"))
    roles = {"distance": "dist", "voltage": "reading"}
    plain = read_columns(tmp_path / "plain.csv", roles, optional=frozenset(roles), positive=frozenset({"distance"}))
    other = read_columns(tmp_path / "other.csv", roles, optional=frozenset(roles), positive=frozenset({"distance"}))
    for role in roles:
        np.testing.assert_array_equal(other.values[role], plain.values[role])
    assert np.isnan(plain.values["voltage"]).sum() > 0  # the sweep has dropped readings to mark


def test_a_missing_value_word_in_a_required_column_is_still_an_error(tmp_path):
    (tmp_path / "log.csv").write_text("t,v\n0.0,1\nNA,2\n")
    with pytest.raises(LogError, match=r"line 3: column 't' holds 'NA', not a number"):
        read_columns(tmp_path / "log.csv", {"time": "t", "v": "v"}, optional=frozenset({"v"}))


def test_a_spreadsheet_export_in_cm_and_adc_counts_gives_the_model_of_metres_and_volts(capsys, tmp_path, base_sweep):
    """BOM, CRLF, semicolons, decimal commas, a units row, NA cells, the header repeated, the
    distance in cm and the readings in ADC counts: with --distance-unit cm, the same noise in
    metres as the plain file in m and V (the readings' unit changes the model's, not the noise)."""
    sw = base_sweep
    counts = np.round(sw.reading / ADC_STEP_V)
    plain = [[f"{k / 17:.3f}", f"{d:.4f}", "" if np.isnan(c) else repr(float(c * ADC_STEP_V))]
             for k, (d, c) in enumerate(zip(sw.distance_m, counts))]
    (tmp_path / "plain.csv").write_text(_text(["t_s", "laser_m", "ir"], plain))
    rows = [[f"{k / 17:.3f}".replace(".", ","), f"{100 * d:.2f}".replace(".", ","), "NA" if np.isnan(c) else f"{c:.0f}"]
            for k, (d, c) in enumerate(zip(sw.distance_m, counts))]
    header = ["t_s", "laser_cm", "ir"]
    text = "\ufeff# rig 3\r\n" + _text(header, [["s", "cm", "counts"], *rows[:800], header, *rows[800:]], ";", "\r\n")
    (tmp_path / "export.csv").write_text(text, newline="")
    documents = []
    for name, distance, unit in (("plain.csv", "laser_m", []), ("export.csv", "laser_cm", ["--distance-unit", "cm"])):
        code, out, err = run_cli(capsys, "calibrate", str(tmp_path / name), "--distance", distance, "--voltage", "ir",
                                 *unit, "-o", str(tmp_path / f"{name}.json"))
        assert code == 0, err
        documents.append(json.loads((tmp_path / f"{name}.json").read_text()))
    metres, export = documents
    assert (metres["sensor"]["unit"], export["sensor"]["unit"]) == ("V", "raw")
    assert export["calibration"]["samples"] == metres["calibration"]["samples"]
    assert export["calibration"]["valid_branch"] == pytest.approx(metres["calibration"]["valid_branch"], rel=1e-9)
    np.testing.assert_allclose(export["calibration"]["r_bins_m2"], metres["calibration"]["r_bins_m2"], rtol=1e-6)
    np.testing.assert_allclose(export["noise_table"]["std_v"], np.array(metres["noise_table"]["std_v"]) / ADC_STEP_V,
                               rtol=1e-6)
    assert "--distance-unit cm" in export["calibration"]["command"]
    assert "(distances read in cm, shown in m)" in out


@pytest.mark.parametrize("unit, digits", [("cm", 2), ("mm", 1)])
def test_a_distance_in_cm_or_mm_with_its_unit_gives_the_model_of_metres(capsys, tmp_path, unit, digits):
    sw = sweep("ultrasonic", np.random.default_rng(3), n=1500)
    scale = {"cm": 100, "mm": 1000}[unit]
    logged = np.round(scale * sw.distance_m, digits)  # as the rig logged them, in cm or mm
    # The same numbers in metres to the bit (a branch end sits on a sample's distance, where a
    # stopped rig left many: one ulp moves them across a bin edge).
    for name, column in (("m.csv", logged * (1 / scale)), (f"{unit}.csv", logged)):
        (tmp_path / name).write_text(_text(["d", "r"], [[repr(float(d)), cell(v)] for d, v in zip(column, sw.reading)]))
    code, _, err = run_cli(capsys, "calibrate", str(tmp_path / "m.csv"), "--distance", "d", "--voltage", "r",
                           "-o", str(tmp_path / "m.json"))
    assert code == 0, err
    code, _, err = run_cli(capsys, "calibrate", str(tmp_path / f"{unit}.csv"), "--distance", "d", "--voltage", "r",
                           "--distance-unit", unit, "-o", str(tmp_path / "u.json"))
    assert code == 0, err
    metres, given = (json.loads((tmp_path / n).read_text()) for n in ("m.json", "u.json"))
    assert given["sensor"]["unit"] == metres["sensor"]["unit"] == "m"
    for section in ("sensor", "noise_table"):  # all but the file names they record
        drop = {"name", "source"}
        assert ({k: v for k, v in given[section].items() if k not in drop}
                == {k: v for k, v in metres[section].items() if k not in drop})
    # Without the unit, the refusal says what the numbers look like and which option reads them.
    code, _, err = run_cli(capsys, "calibrate", str(tmp_path / f"{unit}.csv"), "--distance", "d", "--voltage", "r",
                           "-o", str(tmp_path / "x.json"))
    assert_refused_naming_options(code, err, rf"--distance-unit {unit}")
    assert not (tmp_path / "x.json").exists()


def _distances(typical: float, n: int = 201) -> str:
    """Distances whose 90th percentile (what the unit is judged on) is ``typical``, and readings."""
    d = np.linspace(typical / 10, 1.1 * typical, n)
    return _text(["d", "v"], [[f"{x:.6f}", f"{1 / (x / typical + 0.3):.4f}"] for x in d])


@pytest.mark.parametrize("text, options, message", [
    # 90 % of the distances below 330: 3.3 m in cm and 0.33 m in mm are both a sensor's range
    (_distances(330), [], r"distance values up to 330 look like centimetres or millimetres, not metres "
                            r"\(3\.3 m in cm or 0\.33 m in mm\): give --distance-unit cm or --distance-unit mm$"),
    (_distances(3300), [], r"up to 3300 look like millimetres, not metres \(3\.3 m in mm\): give --distance-unit mm$"),
    (_distances(3300), ["--distance-unit", "cm"], r"look like millimetres, not centimetres \(3\.3 m in mm\): give "
                                                  r"--distance-unit mm$"),
    (_distances(9e4), [], r"up to 90000 are beyond 20 m even read as millimetres: check that --distance names"),
    (_distances(3.3), ["--distance-unit", "cm"], r"up to 3\.3 are only 0\.033 m read as cm, nearer than a "
                                                   r"calibration sweep reaches \(3\.3 m as metres\): leave out "
                                                   r"--distance-unit cm$"),
    (_distances(33), ["--distance-unit", "mm"], r"up to 33 are only 0\.033 m read as mm, .* \(0\.33 m in cm\): "
                                                   r"--distance-unit cm$"),
    ("d,v\ncm,V\n" + _distances(330).split("\n", 1)[1], [],
     r"line 2: the units row gives 'cm' for column 'd', but it is read in m: give --distance-unit cm$"),
    ("d,v\n[mm],[V]\n" + _distances(330).split("\n", 1)[1], ["--distance-unit", "cm"],
     r"line 2: the units row gives '\[mm\]' for column 'd', but it is read in cm: give --distance-unit mm$"),
    (_distances(330), ["--distance-unit", "cm", "--max-distance", "150"],
     r"--max-distance 150 is in m whatever --distance-unit \(at most 20 m\): 150 cm is --max-distance 1\.5$"),
    (_distances(3.3), ["--voltage", "V"], r"no column 'V'; the file has columns 'd', 'v'$"),
    ("d,v,note\n0.5,1.0,ok\n", ["--voltage", "note"], r"line 2: column 'note' holds 'ok', not a number$"),
    ("d;v\n0,5;1,0\n1.234,5;1,0\n", [], r"line 3: column 'd' holds '1.234,5', not a number \(a thousands separator\? "
                                        r"write numbers without one\)$"),
    ('d,v\n0.5,1.0\n"1,5",1.0\n', [], r"line 3: column 'd' holds '1,5', not a number \(a decimal comma\? write "
                                      r"numbers with a decimal point\)$"),
    ("", [], r"the file is empty \(expected a header row and data\)$"),
    ("d,v\r\n", [], r"the file has a header but no data rows$"),
])
def test_refusals_are_one_line_naming_the_cause_and_an_option_that_exists(capsys, tmp_path, text, options, message):
    (tmp_path / "cal.csv").write_text(text)
    argv = ["calibrate", str(tmp_path / "cal.csv"), "--distance", "d", "--voltage", "v", *options,
            "-o", str(tmp_path / "m.json")]
    code, _, err = run_cli(capsys, *argv)
    assert_refused_naming_options(code, err, r"^ikf calibrate: error: .*" + message)
    assert not (tmp_path / "m.json").exists()


def test_an_unknown_distance_unit_is_a_usage_error_listing_the_units(capsys, tmp_path):
    (tmp_path / "cal.csv").write_text(_distances(3.3))
    with pytest.raises(SystemExit) as stop:
        run_cli(capsys, "calibrate", str(tmp_path / "cal.csv"), "--distance", "d", "--voltage", "v",
                "--distance-unit", "in")
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and "invalid choice: 'in' (choose from" in err
    assert all(unit in err for unit in ("'m'", "'cm'", "'mm'"))


def test_the_api_reads_distances_in_their_unit(tmp_path):
    from ikf import api
    from ikf.core.errors import CalibrationError

    sw = sweep("ultrasonic", np.random.default_rng(5), n=1500)
    ok = np.isfinite(sw.reading)
    metres = api.calibrate({"distance": sw.distance_m[ok], "voltage": sw.reading[ok]})
    millimetres = api.calibrate({"distance": 1000 * sw.distance_m[ok], "voltage": sw.reading[ok]}, distance_unit="mm")
    np.testing.assert_allclose(millimetres.table.std_v, metres.table.std_v, rtol=1e-9)
    with pytest.raises(CalibrationError, match=r"give --distance-unit cm or --distance-unit mm"):
        api.calibrate({"distance": 100 * sw.distance_m[ok], "voltage": sw.reading[ok]})
