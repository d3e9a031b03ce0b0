"""Logs and sweeps written as real rigs and loggers write them (an Arduino's serial capture, a
board's counters, a ROS export, clock times): each either reads as the same data written plainly
(with a note for what was skipped or unwrapped) or is refused in one line naming the line, the
value and an option that exists.

The reading is tested through the functions `ikf run`, `ikf tune` and `ikf report --log` share
(:func:`ikf.io.read_log`, :func:`ikf.estimation.fusion.read_fused_log`,
:func:`ikf.estimation.study.check_log`, :func:`ikf.estimation.fusion.check_fused_log`), and the
command line where its words matter.
"""

from __future__ import annotations

import datetime
import json

import numpy as np
import pytest

from ikf.core.errors import LogError
from ikf.core.scenarios import PaperScenario
from ikf.io import model_to_json, read_columns, read_log
from ikf.models.rig import simulate
from log_helpers import assert_one_line_error, run_cli, write_log

COLUMNS = dict(time="t", velocity="v_odo", voltage="ir_v", truth="x_enc")
RUN = ("--time", "t", "--velocity", "v_odo", "--voltage", "ir_v", "--truth", "x_enc")


@pytest.fixture(scope="module")
def paper_log(rig):
    return simulate(PaperScenario(), rig, seed=4)


@pytest.fixture(scope="module")
def folder(tmp_path_factory, sensor, table):
    folder = tmp_path_factory.mktemp("formats")
    (folder / "model.json").write_text(model_to_json(sensor, table))
    return folder


@pytest.fixture(scope="module")
def plain(folder, paper_log):
    """The log as plain text lines (header first) and as read from its plain file."""
    path = write_log(folder / "plain.csv", paper_log)
    return path.read_text().splitlines(), read_log(path, **COLUMNS)


def _write(folder, name, lines, end="\n", prefix=""):
    path = folder / name
    path.write_bytes((prefix + end.join(lines) + end).encode("utf-8"))
    return path


def _same_rows(log, reference, keep=None):
    keep = slice(None) if keep is None else keep
    np.testing.assert_array_equal(log.time_s, reference.time_s[keep])
    np.testing.assert_array_equal(log.v_odo_mps, reference.v_odo_mps[keep])
    np.testing.assert_array_equal(log.voltage_v, reference.voltage_v[keep])
    np.testing.assert_array_equal(log.x_ref_m, reference.x_ref_m[keep])


# -- an Arduino's serial capture ---------------------------------------------------------------

def test_a_banner_before_the_header_crlf_and_a_bom_read_as_the_plain_file(folder, plain):
    lines, reference = plain
    path = _write(folder, "banner.csv", ["Starting...", "Sensor ready", *lines], end="\r\n", prefix="\ufeff")
    log = read_log(path, **COLUMNS)
    _same_rows(log, reference)
    assert log.notes == ()  # a banner is not data: nothing was skipped


def test_a_banner_before_a_semicolon_header_with_decimal_commas_reads_as_the_plain_file(folder, plain):
    lines, _ = plain
    text = [line.replace(",", ";").replace(".", ",") for line in lines[:50]]
    log = read_log(_write(folder, "banner-semicolon.csv", ["Starting...", "", "Sensor ready", *text]), **COLUMNS)
    _same_rows(log, read_log(_write(folder, "first-50.csv", lines[:50]), **COLUMNS))


def test_an_arduino_serial_monitor_capture_with_its_timestamps_reads_as_the_plain_file(folder, plain):
    lines, reference = plain
    stamped = [f"12:00:{k // 100 % 60:02d}.{k % 100:02d}0 -> {line}" for k, line in
               enumerate(["Starting...", *lines])]
    _same_rows(read_log(_write(folder, "monitor.csv", stamped, end="\r\n"), **COLUMNS), reference)


def test_bytes_that_are_not_utf8_from_serial_noise_are_a_banner_or_a_garbled_row(folder, plain):
    lines, reference = plain
    body = "\n".join(lines[1:]).encode()
    path = folder / "bytes.csv"
    k = 300
    rows = body.split(b"\n")
    rows[k] = rows[k][:5] + b"\xff\xfe" + rows[k][5:]
    path.write_bytes(b"\xff\x00\xfeStarting...\n" + lines[0].encode() + b"\n" + b"\n".join(rows) + b"\n")
    log = read_log(path, **COLUMNS)
    keep = np.ones(reference.n_steps, dtype=bool)
    keep[k] = False
    _same_rows(log, reference, keep)
    assert f"line {k + 3}: bytes that are not UTF-8 text (0xff)" in log.notes[0]
    # a file in another encoding is still refused as such, naming the first line it is in
    path.write_bytes(("t,v,V,note\n" + "".join(f"{0.1 * j:.1f},0.1,1.0,mesuré\n" for j in range(200)))
                     .encode("latin-1"))
    with pytest.raises(LogError, match=r"bytes.csv, line 2: not UTF-8 text \(it holds the byte 0xe9"):
        read_log(path, time="t", velocity="v", voltage="V")


@pytest.mark.parametrize("spacing", ["print(t, v, ir, x)", "aligned columns"])
def test_columns_separated_by_spaces_read_as_the_plain_file(folder, plain, spacing):
    lines, reference = plain
    if spacing == "aligned columns":
        width = 2 + max(len(cell) for line in lines for cell in line.split(","))
        text = ["".join(f"{cell:>{width}}" for cell in line.split(",")) for line in lines]
    else:
        text = [line.replace(",", " ") for line in lines]
    _same_rows(read_log(_write(folder, "spaced.csv", ["Sensor ready", *text]), **COLUMNS), reference)
    # a row missing a cell: which one cannot be told, so it is skipped, never read shifted
    short = list(text)
    short[50] = " ".join(short[50].split()[:2] + short[50].split()[3:])
    log = read_log(_write(folder, "spaced-short.csv", short), time="t", velocity="v_odo", voltage="x_enc",
                   truth="ir_v")
    assert log.n_steps == reference.n_steps - 1 and "line 51: 3 cells, but the header names 4" in log.notes[0]


def test_a_missing_column_after_a_banner_lists_the_headers_columns_not_the_banners(folder):
    path = _write(folder, "banner-missing.csv", ["Starting...", "t,v,V", "0.0,0.1,1.0", "0.1,0.1,1.0"])
    with pytest.raises(LogError, match=r"no column 'x'; the file has columns 't', 'v', 'V'$"):
        read_log(path, time="t", velocity="v", voltage="V", truth="x")


#: Serial noise: (what it does to a line, the words the note gives for it).
GARBLES = {
    "a garbled cell": (lambda line: line.replace(",", ",4.5x", 1), "holds '4.5x"),
    "two lines run together": (lambda line: line + line, "cells, but the header names 4 columns"),
    "one field too many": (lambda line: line + ",7", "5 cells, but the header names 4 columns"),
    "one field too few": (lambda line: line.rsplit(",", 1)[0], "3 cells, too few for column 'x_enc'"),
}


@pytest.mark.parametrize("garble", GARBLES)
def test_a_garbled_line_is_skipped_and_named_in_a_warning(folder, plain, garble):
    lines, reference = plain
    edit, words = GARBLES[garble]
    k = 500  # data row k is on line k + 2
    text = list(lines)
    text[k + 1] = edit(text[k + 1])
    log = read_log(_write(folder, "garbled.csv", text), **COLUMNS)
    keep = np.ones(reference.n_steps, dtype=bool)
    keep[k] = False
    _same_rows(log, reference, keep)
    assert len(log.notes) == 1 and f"line {k + 2}: " in log.notes[0] and words in log.notes[0], log.notes
    assert f"skipped 1 of {reference.n_steps} rows that cannot be read" in log.notes[0]


def test_a_last_line_cut_off_when_the_logger_stopped_is_skipped(folder, plain):
    lines, reference = plain
    text = lines[:-1] + [lines[-1][:lines[-1].rfind(",")]]  # the truth's cell never arrived
    log = read_log(_write(folder, "cut.csv", text), **COLUMNS)
    _same_rows(log, reference, slice(0, -1))
    assert f"line {len(lines)}: 3 cells, too few" in log.notes[0]


def test_a_board_banner_mid_file_is_skipped_and_the_filters_run_as_on_the_plain_file(capsys, folder, plain):
    lines, _ = plain
    text = list(lines)
    text[300:300] = ["Starting...", "Sensor ready"]  # printed by a board that kept its clock
    path = _write(folder, "midbanner.csv", text)
    model = folder / "model.json"
    code, out, err = run_cli(capsys, "run", path, *RUN, "--table", model, "--json")
    assert code == 0, err
    assert "warning:" in err and "skipped 2 of" in err and "line 301: column 't' holds 'Starting...'" in err, err
    assert "Traceback" not in err
    code, clean, err = run_cli(capsys, "run", folder / "plain.csv", *RUN, "--table", model, "--json")
    assert code == 0, err
    got, want = json.loads(out)["filters"], json.loads(clean)["filters"]
    for name in ("conventional", "proposed", "dead_reckoning"):
        assert got[name]["rmse_m"] == want[name]["rmse_m"]


def test_more_garbled_rows_than_serial_noise_are_refused_naming_the_first(capsys, folder, plain):
    lines, reference = plain
    text = list(lines)
    bad = range(10, len(text), 50)  # 2 % of the rows
    for k in bad:
        text[k] = text[k].replace(",", ",x", 1)
    path = _write(folder, "noisy.csv", text)
    code, _, err = run_cli(capsys, "run", path, *RUN, "--table", folder / "model.json")
    assert_one_line_error(code, err, f"{path}, line 11: column 'v_odo' holds 'x",
                          f"({len(bad)} of the {reference.n_steps} rows cannot be read", "at most 1% of the rows")


def _scored_rmse(capsys, path, folder):
    """``ikf run --json`` on ``path``: each filter's RMSE and its estimates (``-o``) by column."""
    out = folder / f"{path.stem}-estimates.csv"
    code, text, err = run_cli(capsys, "run", path, *RUN, "--table", folder / "model.json", "--json", "-o", out)
    assert code == 0, err
    figures = json.loads(text)["filters"]
    header, *rows = out.read_text().splitlines()
    columns = dict(zip(header.split(","), np.array([row.split(",") for row in rows], dtype=float).T))
    return {name: figures[name]["rmse_m"] for name in ("conventional", "proposed")}, columns, err


def test_a_truth_that_drops_out_is_left_out_of_the_figures(capsys, folder, plain, paper_log):
    """A laser that loses the target on 5 % of the rows: the filters run on every row (they never
    read the truth) and are scored on the rows that have one, said in a warning."""
    lines, reference = plain
    text = [line if k % 20 != 5 else line.rsplit(",", 1)[0] + "," for k, line in enumerate(lines)]  # 5 % empty
    path = _write(folder, "laser-dropouts.csv", text)
    figures, estimates, err = _scored_rmse(capsys, path, folder)
    has = np.arange(reference.n_steps) % 20 != 4
    assert f"column 'x_enc' is empty on {np.sum(~has)} of {reference.n_steps} rows" in err
    assert "the figures are over the rows that have one" in err
    assert np.isnan(estimates["truth_m"][~has]).all()
    for name, rmse in figures.items():  # the oracle: NumPy over the rows with a truth
        error = estimates[f"x_hat_{name}_m"][has] - reference.x_ref_m[has]
        assert rmse == pytest.approx(float(np.sqrt(np.mean(error ** 2))), rel=1e-12), name
    _, clean, _ = _scored_rmse(capsys, write_log(folder / "with-truth.csv", paper_log), folder)
    np.testing.assert_array_equal(estimates["x_hat_proposed_m"], clean["x_hat_proposed_m"])


def test_a_truth_with_no_value_is_refused_naming_truth(capsys, folder, plain):
    lines, _ = plain
    text = [lines[0]] + [line.rsplit(",", 1)[0] + "," for line in lines[1:]]
    path = _write(folder, "laser-off.csv", text)
    code, _, err = run_cli(capsys, "run", path, *RUN, "--table", folder / "model.json")
    assert_one_line_error(code, err, f"{path}: column 'x_enc': no row has a value", "leave out --truth")


def test_a_lasers_out_of_range_code_in_the_truth_is_not_scored(capsys, folder, paper_log):
    truth = paper_log.x_ref_m.copy()
    truth[200:230] = 8.191  # the laser lost the target
    figures, estimates, err = _scored_rmse(capsys, write_log(folder / "laser-code.csv", paper_log, truth=truth),
                                           folder)
    assert "column 'x_enc' reads 8.191 m on 30 rows, apart from all its other values" in err
    assert "out-of-range code, not a position; those rows are not scored" in err
    has = np.ones(paper_log.n_steps, dtype=bool)
    has[200:230] = False
    error = estimates["x_hat_proposed_m"][has] - paper_log.x_ref_m[has]
    assert figures["proposed"] == pytest.approx(float(np.sqrt(np.mean(error ** 2))), rel=1e-12)
    truth[200:230] = paper_log.x_ref_m.max()  # a rig that stood at its farthest point: a position
    _, _, err = _scored_rmse(capsys, write_log(folder / "stood.csv", paper_log, truth=truth), folder)
    assert "out-of-range" not in err


def test_arduinos_nan_inf_and_ovf_are_missed_readings(folder, plain):
    lines, reference = plain
    text = list(lines)
    words = ["nan", "inf", "ovf", "-inf", " ovf "]
    for k, word in zip(range(100, 105), words):
        cells = text[k + 1].split(",")
        cells[2] = word
        text[k + 1] = ",".join(cells)
    log = read_log(_write(folder, "ovf.csv", text), **COLUMNS)
    assert np.isnan(log.voltage_v[100:105]).all() and log.notes == ()
    np.testing.assert_array_equal(log.voltage_v[105:], reference.voltage_v[105:])


# -- the board's clock -------------------------------------------------------------------------

def _with_time(lines, times):
    return [lines[0]] + [",".join([t] + line.split(",")[1:]) for t, line in zip(times, lines[1:])]


def test_a_micros_counter_that_wraps_is_unwrapped_and_named(folder, plain):
    lines, reference = plain
    start = 2 ** 32 - 5_000_000  # micros() 5 s before it wraps, 71.6 min after the board started
    ticks = start + np.round(reference.time_s * 1e6).astype(np.int64)
    path = _write(folder, "wrap.csv", _with_time(lines, [str(t % 2 ** 32) for t in ticks]))
    log = read_log(path, **COLUMNS, time_unit="us")
    np.testing.assert_allclose(log.time_s - log.time_s[0], reference.time_s - reference.time_s[0], atol=1e-9)
    wrapped = int(np.argmax(ticks >= 2 ** 32))
    assert len(log.notes) == 1 and f"line {wrapped + 2}: column 't'" in log.notes[0]
    assert "micros() (2^32 us) wrapped; unwrapped" in log.notes[0]
    # the same counter already divided into seconds
    seconds = read_log(_write(folder, "wrap-s.csv", _with_time(lines, [f"{(t % 2 ** 32) / 1e6:.6f}" for t in ticks])),
                       **COLUMNS)
    np.testing.assert_allclose(np.diff(seconds.time_s), np.diff(reference.time_s), atol=1e-6)


def test_a_board_reset_mid_file_is_refused_naming_its_line_and_the_split(capsys, folder, plain):
    lines, reference = plain
    times = reference.time_s.copy()
    times[400:] -= times[400]  # the board reset: millis() starts again from 0
    path = _write(folder, "reset.csv", _with_time(lines, [f"{t:.3f}" for t in times]))
    code, _, err = run_cli(capsys, "run", path, *RUN, "--table", folder / "model.json")
    assert_one_line_error(code, err, f"{path}, line 402: column 't': time must increase strictly",
                          "(decreasing)", "the clock went back (the logger restarted, a board reset?): split the log")


def test_every_line_written_twice_is_refused_as_that(folder, plain):
    lines, _ = plain
    doubled = [lines[0]] + [line for line in lines[1:] for _ in range(2)]
    rows = len(lines) - 1
    with pytest.raises(LogError, match=rf"line 3: {rows} of the {2 * rows} rows repeat the row before in every "
                                       r"column \(a logger that writes each line twice"):
        read_log(_write(folder, "doubled.csv", doubled), **COLUMNS)


def test_a_line_written_twice_is_dropped_and_a_repeated_time_with_other_values_refused(folder, plain):
    lines, reference = plain
    text = lines[:201] + [lines[200]] + lines[201:]  # data row 199 (line 201) written twice
    log = read_log(_write(folder, "twice.csv", text), **COLUMNS)
    _same_rows(log, reference)
    assert "skipped 1 row that repeats the row before in every column" in log.notes[0]
    assert "line 202" in log.notes[0]
    cells = lines[200].split(",")
    cells[2] = "0.5"
    text = lines[:201] + [",".join(cells)] + lines[201:]
    with pytest.raises(LogError, match=r"line 202: column 't': time must increase strictly, but .* \(duplicate\) "
                                       r"follows .*; two rows at one time with different values: a clock coarser"):
        read_log(_write(folder, "same-time.csv", text), **COLUMNS)


@pytest.mark.parametrize("name, header, factor, unit, start", [
    ("millis", "t", 1e3, "ms", 0),
    ("Unix epoch in ms", "t", 1e3, "ms", 1_700_000_000_000),
    ("ROS %time in ns", "%time", 1e9, "ns", 1_700_000_000_000_000_000),
])
def test_a_time_in_ms_or_ns_is_read_with_time_unit(capsys, folder, plain, name, header, factor, unit, start):
    lines, reference = plain
    counts = [str(start + int(round(t * factor))) for t in reference.time_s]
    text = _with_time(lines, counts)
    text[0] = text[0].replace("t,", f"{header},", 1)
    path = _write(folder, f"{unit}.csv", text)
    columns = dict(COLUMNS, time=header)
    with pytest.raises(LogError, match=f"give --time-unit {unit}"):
        read_log(path, **columns)
    log = read_log(path, **columns, time_unit=unit)
    np.testing.assert_allclose(log.time_s - log.time_s[0], reference.time_s - reference.time_s[0], atol=1e-6)
    model = folder / "model.json"
    code, out, err = run_cli(capsys, "run", path, "--time", header, *RUN[2:], "--table", model, "--time-unit", unit,
                             "--json")
    assert code == 0, err
    code, clean, err = run_cli(capsys, "run", folder / "plain.csv", *RUN, "--table", model, "--json")
    for filt in ("conventional", "proposed", "dead_reckoning"):  # a float's 0.2 us at 1.7e9 s apart
        assert json.loads(out)["filters"][filt]["rmse_m"] == pytest.approx(
            json.loads(clean)["filters"][filt]["rmse_m"], rel=1e-4)


@pytest.mark.parametrize("style", ["ISO-8601 T", "ISO-8601 space", "ISO-8601 Z", "ISO-8601 offset",
                                   "time of day", "time of day over midnight"])
def test_clock_times_read_as_seconds(folder, plain, style):
    lines, reference = plain
    utc = datetime.timezone.utc
    start = datetime.datetime(2024, 5, 1, 23, 59, 50 if style.endswith("midnight") else 0)
    moments = [start + datetime.timedelta(seconds=float(t)) for t in reference.time_s]
    write = {
        "ISO-8601 T": lambda m: m.isoformat(timespec="milliseconds"),
        "ISO-8601 space": lambda m: m.isoformat(sep=" ", timespec="microseconds"),
        "ISO-8601 Z": lambda m: m.isoformat(timespec="milliseconds") + "Z",
        "ISO-8601 offset": lambda m: m.replace(tzinfo=utc).astimezone(
            datetime.timezone(datetime.timedelta(hours=2))).isoformat(timespec="milliseconds"),
        "time of day": lambda m: m.strftime("%H:%M:%S.%f")[:-3],
        "time of day over midnight": lambda m: m.strftime("%H:%M:%S.%f")[:-3],
    }[style]
    log = read_log(_write(folder, "clock.csv", _with_time(lines, [write(m) for m in moments])), **COLUMNS)
    np.testing.assert_allclose(log.time_s - log.time_s[0], reference.time_s - reference.time_s[0], atol=1e-6)
    if style.startswith("ISO"):  # seconds since 1970, the zone taken into account
        assert log.time_s[0] == pytest.approx(start.replace(tzinfo=utc).timestamp() + reference.time_s[0])
    if style.endswith("midnight"):
        assert "a time of day (midnight) wrapped; unwrapped (+86400)" in log.notes[0]
    else:
        assert log.notes == ()
    # only the time column reads clock times
    path = _write(folder, "clock-velocity.csv", ["t,v,V", "0.0,12:00:00,1.0", "0.1,0.1,1.0"])
    with pytest.raises(LogError, match=r"line 2: column 'v' holds '12:00:00', not a number"):
        read_log(path, time="t", velocity="v", voltage="V")




@pytest.mark.parametrize("cell, column, hint", [
    ("01/05/2024 12:00:03", "t", "a date or time ikf cannot read: write it as ISO-8601"),
    ("12.3cm", "x_enc", "a number with its unit? write the number alone"),
    ("1234 ms", "t", "a number with its unit? write the number alone"),
])
def test_a_cell_ikf_cannot_read_everywhere_says_how_to_write_it(capsys, folder, cell, column, hint):
    header = "t,v_odo,ir_v,x_enc"
    rows = [[f"{0.02 * k:.2f}", "0.1", "1.0", "0.6"] for k in range(20)]
    for row in rows:
        row[header.split(",").index(column)] = cell
    path = _write(folder, "words.csv", [header, *(",".join(r) for r in rows)])
    code, _, err = run_cli(capsys, "run", path, *RUN, "--table", folder / "model.json")
    assert_one_line_error(code, err, f"line 2: column {column!r} holds {cell!r}, not a number ({hint}")


# -- units a rig logs in -----------------------------------------------------------------------

def test_raw_adc_counts_given_a_model_in_volts_name_table_and_calibrate(capsys, folder, paper_log):
    counts = np.round(paper_log.voltage_v / 5.0 * 1023)
    path = write_log(folder / "counts.csv", type(paper_log)(paper_log.time_s, paper_log.v_odo_mps, counts,
                                                             paper_log.x_ref_m))
    code, _, err = run_cli(capsys, "run", path, *RUN, "--table", folder / "model.json")
    assert_one_line_error(code, err, "voltage values up to", "look like millivolts or ADC counts, but the model "
                          "(--table) reads volts: give --table a model that `ikf calibrate` made")


def test_a_wheel_rpm_as_velocity_names_its_conversion(capsys, folder, paper_log):
    rpm = paper_log.v_odo_mps / (np.pi * 0.065) * 60 * 20  # a fast robot's wheel of 6.5 cm
    path = write_log(folder / "rpm.csv", paper_log, velocity=rpm)
    code, _, err = run_cli(capsys, "run", path, *RUN, "--table", folder / "model.json")
    assert_one_line_error(code, err, "looks like cm/s or mm/s", "pi*D/60 for a wheel's rpm of diameter D m")


# -- the shared checks carry the notes to run, tune and report --------------------------------

def test_the_notes_of_reading_are_warnings_of_run_tune_and_reports_check(folder, plain, sensor, table):
    from ikf import api
    from ikf.estimation.study import check_log

    lines, _ = plain
    text = list(lines)
    text[600] = text[600] + ",9"
    path = _write(folder, "noted.csv", text)
    log = api.read_log(path, **COLUMNS)
    assert check_log(log, sensor, table).warnings[0] == log.notes[0]  # ikf report --log: the same check
    replayed = api.replay(path, folder / "model.json", drive_lag_s=0.2, **COLUMNS)  # a lag re-makes the log
    assert replayed.warnings[0] == log.notes[0]
    tuned = api.tune(path, folder / "model.json", **COLUMNS)
    assert tuned.warnings[0] == log.notes[0]


def test_a_fused_log_reads_and_warns_as_one_sensors(folder, plain, sensor, table):
    from ikf.estimation.fusion import SensorChannel, check_fused_log, read_fused_log

    lines, reference = plain
    start = 2 ** 32 - 5_000_000
    text = _with_time(lines, [str((start + int(round(t * 1e6))) % 2 ** 32) for t in reference.time_s])
    text[0:0] = ["Starting..."]
    text[700] = text[700].replace(",", ",?", 1)  # data row 698
    path = _write(folder, "fused.csv", text)
    log = read_fused_log(path, time="t", velocity="v_odo", sensors={"ir": "ir_v"}, truth="x_enc", time_unit="us")
    assert len(log.notes) == 2 and "skipped 1 of" in log.notes[0] and "micros() (2^32 us) wrapped" in log.notes[1]
    keep = np.ones(reference.n_steps, dtype=bool)
    keep[698] = False
    np.testing.assert_array_equal(log.readings["ir"], reference.voltage_v[keep])
    warnings = check_fused_log(log, [SensorChannel("ir", sensor, table)], x0_m=float(reference.x_ref_m[0])).warnings
    assert warnings[:2] == log.notes


def test_report_takes_time_unit_and_refuses_a_log_before_any_work(capsys, folder, plain):
    from ikf.cli.main import build_parser
    from ikf.cli.report import content_command

    args = build_parser().parse_args(["report", "--log", "run.csv", *RUN, "--time-unit", "ms"])
    assert "--time-unit ms" in content_command(args, 20)
    lines, reference = plain
    path = _write(folder, "report-ms.csv", _with_time(lines, [str(int(round(t * 1e3))) for t in reference.time_s]))
    pdf = folder / "report.pdf"
    code, _, err = run_cli(capsys, "report", "-o", pdf, "--log", path, *RUN, "--quick", "--quiet")
    assert_one_line_error(code, err, "give --time-unit ms")
    assert not pdf.exists()


# -- calibration sweeps -----------------------------------------------------------------------

def test_a_calibration_capture_with_serial_noise_gives_the_model_of_its_readable_rows(capsys, tmp_path):
    from ikf import api
    from ikf.models.sweeps import sweep

    sw = sweep("GP2Y0A21YK", np.random.default_rng(9), n=1500)
    rows = [f"{k / 17:.3f},{d:.4f}," + ("" if np.isnan(v) else f"{v:.4f}")
            for k, (d, v) in enumerate(zip(sw.distance_m, sw.reading))]
    bad = {100: rows[100].replace(",", ",1.2x", 1), 800: rows[800] + ",9", 1200: rows[1200] + rows[1201]}
    noisy = [bad.get(k, row) for k, row in enumerate(rows)]
    (tmp_path / "noisy.csv").write_text("Starting...\r\nt,d,ir\r\n" + "\r\n".join(noisy) + "\r\n")
    (tmp_path / "clean.csv").write_text("t,d,ir\n" + "\n".join(r for k, r in enumerate(rows) if k not in bad) + "\n")
    got = api.calibrate(tmp_path / "noisy.csv", distance="d", voltage="ir")
    want = api.calibrate(tmp_path / "clean.csv", distance="d", voltage="ir")
    np.testing.assert_array_equal(got.table.std_v, want.table.std_v)
    np.testing.assert_array_equal(got.sensor.parameters, want.sensor.parameters)
    assert len(got.notes) == 1 and "skipped 3 of 1500 rows" in got.notes[0] and "line 103: " in got.notes[0]
    code, _, err = run_cli(capsys, "calibrate", tmp_path / "noisy.csv", "--distance", "d", "--voltage", "ir",
                           "-o", tmp_path / "m.json")
    assert code == 0 and f"warning: {got.notes[0]}" in err.splitlines(), err


def test_a_fused_run_is_scored_on_the_rows_with_a_truth(paper_log, sensor, table):
    from ikf.estimation.fusion import FusedLog, SensorChannel, fuse
    from ikf.estimation.study import speed_q

    truth = paper_log.x_ref_m.copy()
    gaps = np.random.default_rng(8).random(truth.size) < 0.15
    truth[gaps] = np.nan
    readings = {"ir": paper_log.voltage_v, "ir_copy": paper_log.voltage_v}
    channels = (SensorChannel("ir", sensor, table), SensorChannel("ir_copy", sensor, table))
    q = speed_q(paper_log.v_odo_mps, paper_log.time_s)
    gappy = fuse(FusedLog(paper_log.time_s, paper_log.v_odo_mps, readings, truth), channels, q_m2=q,
                 x0_m=float(paper_log.x_ref_m[0]))
    for name in ("proposed", "conventional", "alone:ir"):
        error = gappy.estimates[name].x_hat_m[~gaps] - paper_log.x_ref_m[~gaps]
        assert gappy.filters[name].metrics.rmse_m == pytest.approx(float(np.sqrt(np.mean(error ** 2))), rel=1e-12)


def test_the_reports_replay_section_says_how_many_rows_have_no_truth(paper_log):
    from ikf.models.log import Log
    from ikf.reports.document import _unscored_sentence

    truth = paper_log.x_ref_m.copy()
    truth[10:40] = np.nan
    gappy = Log(paper_log.time_s, paper_log.v_odo_mps, paper_log.voltage_v, truth)
    assert f"missing on 30 of the {paper_log.n_steps:,} rows" in _unscored_sentence(gappy)
    assert _unscored_sentence(paper_log) == ""


@pytest.mark.parametrize("code, rows", [(8.191, [300, 600, 900]), (8.191, [700]), (0.0, range(400, 440)), (-1.0, range(400, 440))])
def test_a_few_rows_of_a_reference_code_are_not_scored(capsys, folder, paper_log, code, rows):
    # Three rows of the out-of-range code (too few to stand out by count alone: each jumps 7 m and
    # back), or a laser's 0 / -1 for "no target" (a distance from the sensor is positive).
    truth = paper_log.x_ref_m.copy()
    rows = [r for r in rows if r < truth.size]
    truth[rows] = code
    figures, estimates, err = _scored_rmse(capsys, write_log(folder / f"code-{code:g}.csv", paper_log, truth=truth),
                                           folder)
    assert f"on {len(rows)} rows" in err and "not scored" in err
    has = np.ones(truth.size, dtype=bool)
    has[rows] = False
    error = estimates["x_hat_proposed_m"][has] - paper_log.x_ref_m[has]
    assert figures["proposed"] == pytest.approx(float(np.sqrt(np.mean(error ** 2))), rel=1e-12)


def test_a_code_on_a_track_long_against_it_is_found_by_its_jumps():
    from ikf.io import _out_of_range_code

    track = np.linspace(0.2, 5.0, 2000)  # 4.8 m of travel: a code of 8.191 m lies only 3.2 m beyond
    coded = track.copy()
    for start in (300, 900, 1500, 1800):
        coded[start:start + 10] = 8.191
    assert _out_of_range_code(coded) == 8.191
    stood = np.concatenate([track, np.full(40, 5.0)])  # a rig that stood at its farthest point
    assert _out_of_range_code(stood) is None


def test_times_of_day_refuse_a_time_unit_and_a_sparse_log_is_not_told_to_give_one(folder, plain):
    lines, reference = plain
    start = datetime.datetime(2024, 5, 1, 12, 0, 0)
    of_day = [(start + datetime.timedelta(seconds=float(t))).strftime("%H:%M:%S.%f")[:-3] for t in reference.time_s]
    path = _write(folder, "of-day.csv", _with_time(lines, of_day))
    with pytest.raises(LogError, match=r"column 't' holds times of day or dates, read as seconds: leave out "
                                       r"--time-unit ms"):
        read_log(path, **COLUMNS, time_unit="ms")
    sparse = [(start + datetime.timedelta(seconds=2.0 * k)).strftime("%H:%M:%S") for k in range(len(of_day))]
    with pytest.raises(LogError, match=r"time steps of 2 s \(median\) between its times of day") as refused:
        read_log(_write(folder, "of-day-sparse.csv", _with_time(lines, sparse)), **COLUMNS)
    assert "--time-unit" not in str(refused.value) and "--trust-units" in str(refused.value)


def test_a_micros_counter_that_wraps_twice_is_unwrapped_twice(folder, plain):
    from ikf.io import Columns, time_axis

    ticks = (np.arange(5000, dtype=np.int64) * 2_000_000) % 2 ** 32  # rows 2 s apart over 2.8 h
    out = time_axis("x.csv", Columns({"time": ticks.astype(float)}, np.arange(ticks.size) + 2), "t", 1e-6)
    np.testing.assert_allclose(np.diff(out.values["time"]), 2.0, rtol=1e-9)
    assert len(out.notes) == 2 and all("micros() (2^32 us) wrapped" in note for note in out.notes)


@pytest.mark.parametrize("banner", ["Sharp GP2Y0A02\tready", "Ready; 50 Hz", "boot, 3 sensors"])
def test_a_banner_holding_a_separator_does_not_choose_it(folder, plain, banner):
    lines, reference = plain
    _same_rows(read_log(_write(folder, "sep-banner.csv", [banner, *lines]), **COLUMNS), reference)
    semicolons = [line.replace(",", ";") for line in lines]
    if ";" not in banner:
        _same_rows(read_log(_write(folder, "sep-banner-semi.csv", [banner, *semicolons]), **COLUMNS), reference)


def test_twenty_banner_lines_are_read_and_more_refused(folder, plain):
    from ikf.io import MAX_PREAMBLE_LINES

    lines, reference = plain
    banner = [f"boot step {k}" for k in range(MAX_PREAMBLE_LINES)]
    _same_rows(read_log(_write(folder, "banner20.csv", [*banner, *lines]), **COLUMNS), reference)
    with pytest.raises(LogError):
        read_log(_write(folder, "banner21.csv", ["one more", *banner, *lines]), **COLUMNS)


# -- a file without a header ------------------------------------------------------------------

BY_NUMBER = dict(time="1", velocity="2", voltage="3", truth="4")


@pytest.mark.parametrize("separator", [",", ";", "\t", " "])
def test_a_log_without_a_header_reads_by_column_number_as_the_plain_file(folder, plain, separator):
    lines, reference = plain
    body = lines[1:]
    if separator != ",":
        body = [line.replace(",", separator) for line in body]
        if separator == ";":  # as a spreadsheet in a decimal-comma locale writes it
            body = [line.replace(".", ",") for line in body]
    _same_rows(read_log(_write(folder, f"no-header-{ord(separator)}.csv", body), **BY_NUMBER), reference)


def test_column_numbers_also_read_a_file_with_a_header(folder, plain):
    lines, reference = plain
    _same_rows(read_log(_write(folder, "numbers-with-header.csv", lines), **BY_NUMBER), reference)


def test_a_log_without_a_header_run_by_column_number_gives_the_plain_files_figures(capsys, folder, plain):
    lines, _ = plain
    path = _write(folder, "no-header-run.csv", lines[1:])
    figures = []
    for source, columns in ((folder / "plain.csv", RUN), (path, ("--time", 1, "--velocity", 2, "--voltage", 3,
                                                                 "--truth", 4))):
        code, out, err = run_cli(capsys, "run", source, *columns, "--table", folder / "model.json", "--json")
        assert code == 0, err
        figures.append(json.loads(out))
    assert figures[0] == figures[1]


@pytest.mark.parametrize("options, message", [
    (["--distance", "d", "--voltage", "v"], "the file has no header line (line 1 holds only numbers: 0.097, "
                                            "3.201); give each column by its number, counting from 1 "
                                            "(e.g. --distance 1 for the first)"),
    (["--distance", "0", "--voltage", "2"], "its columns are numbered from 1 to 2, got '0'"),
    (["--distance", "d", "--voltage", "2"], "give every column by its number, counting from 1 (not 'd' by name)"),
    (["--distance", "1", "--voltage", "3"], "no column '3'; its rows have 2 columns: give numbers from 1 to 2"),
    (["--distance", "1", "--voltage", "1"], "column '1' is given for both distance and voltage"),
])
def test_a_file_without_a_header_given_names_or_a_number_it_lacks_is_refused_in_one_line(capsys, tmp_path,
                                                                                          options, message):
    path = tmp_path / "sweep.csv"
    path.write_text("0.097,3.201\n0.098,3.1\n0.2,1.5\n")
    code, _, err = run_cli(capsys, "calibrate", path, *options, "-o", tmp_path / "m.json")
    assert_one_line_error(code, err, message)
    assert not (tmp_path / "m.json").exists()


def test_a_sweep_without_a_header_calibrates_by_column_number_as_with_one(tmp_path):
    from ikf import api
    from ikf.models.sweeps import sweep

    sw = sweep("GP2Y0A41SK", np.random.default_rng(12), n=2000)
    rows = [f"{d:.4f}," + ("nan" if np.isnan(v) else f"{v:.4f}") for d, v in zip(sw.distance_m, sw.reading)]
    (tmp_path / "bare.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "named.csv").write_text("d,ir\n" + "\n".join(rows) + "\n")
    got = api.calibrate(tmp_path / "bare.csv", distance="1", voltage="2")
    want = api.calibrate(tmp_path / "named.csv", distance="d", voltage="ir")
    np.testing.assert_array_equal(got.table.std_v, want.table.std_v)
    np.testing.assert_array_equal(got.sensor.parameters, want.sensor.parameters)
    assert got.branch == want.branch


@pytest.mark.parametrize("header, names", [("0,1,2", ("1", "2")), ("1,2,3", ("2", "3")), (",0,1", ("0", "1"))])
def test_a_header_of_column_numbers_is_a_header_named_by_them(tmp_path, header, names):
    # pandas' to_csv of unnamed columns writes 0,1,2 (",0,1" with its index): names, not a sample.
    rows = [f"{k},{0.2 + 0.001 * k:.4f},{2.0 - 0.0005 * k:.4f}" for k in range(300)]
    if header.startswith(","):
        rows = [row.split(",", 1)[1] for row in rows]
        rows = [f"{k},{row}" for k, row in enumerate(rows)]
    (tmp_path / "numbered.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    data = read_columns(tmp_path / "numbered.csv", {"distance": names[0], "voltage": names[1]})
    assert data.values["distance"].size == 300 and data.values["distance"][0] == 0.2


def test_a_log_without_a_header_by_number_reads_past_a_cut_first_line_a_banner_and_clock_times(folder, plain):
    lines, reference = plain
    body = lines[1:]
    cut = _write(folder, "cut-first.csv", [body[0][-12:], *body])  # a capture that began mid-line
    log = read_log(cut, **BY_NUMBER)
    _same_rows(log, reference)
    assert len(log.notes) == 1 and "line 1" in log.notes[0]
    semicolons = [line.replace(",", ";").replace(".", ",") for line in lines[:50]]
    banner = _write(folder, "banner-comma.csv", ["IR rig v2, 115200 baud", *semicolons])
    _same_rows(read_log(banner, **BY_NUMBER), read_log(_write(folder, "first-50b.csv", lines[:50]), **COLUMNS))
    stamped = [f"12:{int(t // 60):02d}:{t % 60:06.3f}," + line.split(",", 1)[1]
               for t, line in zip(reference.time_s, body[:200])]
    log = read_log(_write(folder, "clock-no-header.csv", stamped), **BY_NUMBER)
    np.testing.assert_allclose(log.time_s - log.time_s[0], reference.time_s[:200] - reference.time_s[0], atol=1e-9)


def test_a_units_row_under_a_header_still_counts_when_columns_are_given_by_number(capsys, tmp_path):
    rows = [f"{0.1 + 0.001 * k:.4f},{2.5 - 0.0015 * k:.4f}" for k in range(300)]
    (tmp_path / "mm.csv").write_text("enc,ir\nmm,V\n" + "\n".join(rows) + "\n")
    code, _, err = run_cli(capsys, "calibrate", tmp_path / "mm.csv", "--distance", "1", "--voltage", "2",
                           "-o", tmp_path / "m.json")
    assert_one_line_error(code, err, "the units row gives 'mm' for column '1'", "--distance-unit mm")


def test_a_required_column_number_beyond_the_rows_names_the_columns_the_rows_have(capsys, folder, plain):
    lines, _ = plain
    for source in (_write(folder, "no-header-beyond.csv", lines[1:]), folder / "plain.csv"):  # header or none
        code, _, err = run_cli(capsys, "run", source, "--time", 1, "--velocity", 2, "--voltage", 3, "--truth", 9,
                               "--table", folder / "model.json")
        assert_one_line_error(code, err, "no column '9'; its rows have 4 columns: give numbers from 1 to 4")


def test_a_header_of_column_labels_is_read_by_its_labels_whatever_is_asked(capsys, tmp_path):
    rows = [f"{0.2 + 0.001 * k:.4f},{2.0 - 0.0005 * k:.4f},{k}" for k in range(300)]
    (tmp_path / "pandas.csv").write_text("0,1,2\n" + "\n".join(rows) + "\n")
    data = read_columns(tmp_path / "pandas.csv", {"distance": "0", "voltage": "1"})
    assert data.values["distance"][0] == 0.2 and data.values["voltage"][0] == 2.0
    code, _, err = run_cli(capsys, "calibrate", tmp_path / "pandas.csv", "--distance", "1", "--voltage", "3",
                           "-o", tmp_path / "m.json")
    assert_one_line_error(code, err, "the header labels the columns '0', '1', '2' (as pandas' to_csv does): give "
                                     "those labels, which '3' is none of")
