"""Careless and hostile input (issue 13): a one-line error naming file, column and line,
never a traceback, never a lost or overwritten file, never a silent wrong answer."""

from __future__ import annotations

import bz2
import dataclasses
import gzip
import json
import lzma
import os
import re

import numpy as np
import pytest

from ikf.cli.main import main
from ikf.core.errors import CosimError, LogError, NoiseTableError
from ikf.core.scenarios import PaperScenario
from ikf.io import (WRITE_CHUNK_ROWS, atomic_write, json_text, loads_strict, model_to_json, read_columns,
                    read_log, read_model, write_columns)
from ikf.models.rig import simulate

from fmu_helpers import built_fmus, run_ikf_watching


def run_cli(capsys, *args):
    try:
        code = main([str(a) for a in args])
    except SystemExit as stop:  # argparse's usage errors
        code = stop.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *parts):
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for part in parts:
        assert re.search(part, err), err


@pytest.fixture(scope="module")
def log_text(rig):
    log = simulate(PaperScenario(), rig, seed=4)
    rows = zip(log.time_s, log.v_odo_mps, log.voltage_v, log.x_ref_m)
    return "t,v_odo,ir_v,x_enc\n" + "".join(",".join(repr(float(c)) for c in r) + "\n" for r in rows)


RUN = ("--time", "t", "--velocity", "v_odo", "--voltage", "ir_v", "--truth", "x_enc")


# -- 1: encodings and compression ----------------------------------------------------------

@pytest.mark.parametrize("suffix, compress", [(".gz", gzip.compress), (".bz2", bz2.compress),
                                              (".xz", lzma.compress)])
def test_compressed_csv_is_read_like_the_plain_file(capsys, tmp_path, log_text, suffix, compress):
    plain = tmp_path / "run.csv"
    plain.write_text(log_text)
    packed = tmp_path / f"run.csv{suffix}"
    packed.write_bytes(compress(log_text.encode()))
    code, expected, err = run_cli(capsys, "run", plain, *RUN, "--json")
    assert code == 0, err
    code, out, err = run_cli(capsys, "run", packed, *RUN, "--json")
    assert code == 0, err
    assert json.loads(out) == json.loads(expected)


@pytest.mark.parametrize("encoding, message", [
    ("latin-1", r"not UTF-8 text \(it holds the byte 0xe9, which UTF-8 cannot decode there\); save it as UTF-8"),
    ("utf-16", r"not UTF-8 text .*UTF-16 \(save it as UTF-8\)"),
])
def test_text_that_is_not_utf8_is_one_line_naming_the_file(capsys, tmp_path, log_text, encoding, message):
    path = tmp_path / "accents.csv"
    path.write_bytes(("# mesuré le 3 mai\n" + log_text).encode(encoding))
    for command in (["run", path, *RUN], ["calibrate", path, "--distance", "x_enc", "--voltage", "ir_v",
                                         "-o", tmp_path / "m.json"],
                    ["report", "--log", path, *RUN, "-o", tmp_path / "r.pdf"]):
        code, _, err = run_cli(capsys, *command)
        assert_one_line_error(code, err, re.escape(str(path)), message)
    assert not (tmp_path / "m.json").exists() and not (tmp_path / "r.pdf").exists()


def test_a_damaged_compressed_file_is_named_as_such(tmp_path, log_text):
    path = tmp_path / "cut.csv.gz"
    path.write_bytes(gzip.compress(log_text.encode())[:500])
    with pytest.raises(LogError, match=r"cut.csv.gz: a damaged gzip file"):
        read_columns(path, {"t": "t"})


# -- 2: outputs that would destroy inputs, checked before the work -------------------------

def test_an_output_that_is_an_input_is_refused_and_the_input_kept(capsys, tmp_path, log_text):
    path = tmp_path / "run.csv"
    path.write_text(log_text)
    os.link(path, tmp_path / "hard.csv")
    (tmp_path / "soft.csv").symlink_to(path)
    (tmp_path / "sub").mkdir()
    for output in (path, tmp_path / "hard.csv", tmp_path / "soft.csv", tmp_path / "sub" / ".." / "run.csv"):
        code, _, err = run_cli(capsys, "run", path, *RUN, "-o", output)
        assert_one_line_error(code, err, r"-o would overwrite the input")
        code, _, err = run_cli(capsys, "calibrate", path, "--distance", "x_enc", "--voltage", "ir_v", "-o", output)
        assert_one_line_error(code, err, r"-o would overwrite the input")
    assert path.read_text() == log_text


def test_outputs_are_checked_before_any_work(capsys, tmp_path):
    # The system file does not even exist: the output is refused first, in no time.
    code, _, err = run_cli(capsys, "cosim", tmp_path / "none.toml", "-o", tmp_path / "missing" / "x.csv")
    assert_one_line_error(code, err, r"folder '.*missing' does not exist")
    code, _, err = run_cli(capsys, "cosim", tmp_path / "none.toml", "-o", tmp_path / "x", "--ssp", tmp_path / "x")
    assert_one_line_error(code, err, r"-o and --ssp name the same file|--ssp and -o name the same file")
    code, _, err = run_cli(capsys, "fmu", "build", "sensor", "-o", tmp_path)
    assert_one_line_error(code, err, r"is a folder")


def test_the_temporary_file_lives_in_the_outputs_folder_and_vanishes(tmp_path):
    folder = tmp_path / "out"
    folder.mkdir()
    seen = []

    def write(handle):
        seen.extend(p.name for p in folder.iterdir())
        handle.write(b"half")
        raise KeyboardInterrupt  # interrupted mid-write

    with pytest.raises(KeyboardInterrupt):
        atomic_write(folder / "result.csv", write)
    assert len(seen) == 1 and seen[0].startswith(".result.csv.")
    assert list(folder.iterdir()) == []


def test_an_output_that_is_a_pipe_is_written_into_never_replaced(capsys, tmp_path, log_text):
    import stat
    import threading

    (tmp_path / "run.csv").write_text(log_text)
    pipe = tmp_path / "pipe"  # as /dev/stdout or /dev/null are: renaming a file over one replaces it
    os.mkfifo(pipe)
    got = []
    reader = threading.Thread(target=lambda: got.append(pipe.read_bytes()), daemon=True)
    reader.start()
    code, _, err = run_cli(capsys, "run", tmp_path / "run.csv", *RUN, "-o", pipe)
    reader.join(timeout=60)
    assert code == 0, err
    assert stat.S_ISFIFO(os.stat(pipe).st_mode) and got[0].startswith(b"time_s,") and got[0].count(b"\n") == 1232
    # A reader that leaves early: one line naming the output.
    reader = threading.Thread(target=lambda: open(pipe, "rb").close(), daemon=True)
    reader.start()
    code, _, err = run_cli(capsys, "run", tmp_path / "run.csv", *RUN, "-o", pipe)
    reader.join(timeout=60)
    assert_one_line_error(code, err, rf"{re.escape(str(pipe))}: cannot write \(Broken pipe\)")
    assert stat.S_ISFIFO(os.stat(pipe).st_mode)


def test_an_output_through_a_symbolic_link_replaces_its_target_and_keeps_the_link(capsys, tmp_path, log_text):
    (tmp_path / "run.csv").write_text(log_text)
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "real.csv").write_text("old\n")
    (tmp_path / "link.csv").symlink_to(tmp_path / "results" / "real.csv")
    code, _, err = run_cli(capsys, "run", tmp_path / "run.csv", *RUN, "-o", tmp_path / "link.csv")
    assert code == 0, err
    assert (tmp_path / "link.csv").is_symlink()
    assert (tmp_path / "results" / "real.csv").read_text().startswith("time_s,")
    assert sorted(p.name for p in (tmp_path / "results").iterdir()) == ["real.csv"]


# -- 7: a long output is streamed, byte-exact at the chunk boundaries ------------------------

def test_written_columns_read_back_exactly_across_chunks(tmp_path, rng):
    n = 2 * WRITE_CHUNK_ROWS + 7
    values = {"a": rng.standard_normal(n) * 10.0 ** rng.integers(-300, 300, n), "k": rng.integers(-5, 5, n)}
    path = write_columns(tmp_path / "big.csv", values)
    back = read_columns(path, {"a": "a", "k": "k"})
    np.testing.assert_array_equal(back.values["a"], values["a"])
    np.testing.assert_array_equal(back.values["k"], values["k"])
    assert back.lines[-1] == n + 1


# -- 8: strict JSON; a result that is not finite is an error ---------------------------------

def test_json_is_strict_null_not_nan():
    text = json_text({"a": float("nan"), "b": [np.float64(np.inf), 1.5], "c": np.int64(3)})
    assert loads_strict(text) == {"a": None, "b": [None, 1.5], "c": 3}
    with pytest.raises(ValueError, match="NaN is not JSON"):
        loads_strict('{"a": NaN}')


def test_simulate_json_parses_as_strict_json(capsys):
    code, out, err = run_cli(capsys, "simulate", "--seeds", "3", "--json")
    assert code == 0, err
    data = loads_strict(out)
    assert None in data["filters"]["proposed"]["per_bin_rmse_m"]  # bins the path never visits


@pytest.mark.parametrize("command", [["simulate", "--seeds", "3"], ["simulate", "--seeds", "3", "--json"],
                                     ["run", "LOG", *RUN, "--p0", "1e308", "-o", "OUT"]])
def test_an_overflowing_filter_is_an_error_not_dashes(capsys, tmp_path, log_text, command):
    (tmp_path / "run.csv").write_text(log_text)
    places = {"LOG": tmp_path / "run.csv", "OUT": tmp_path / "out.csv"}
    code, out, err = run_cli(capsys, *[places.get(c, c) for c in command], "--q", "1e308")
    assert_one_line_error(code, err, r"estimate is not finite from time .* s on \(Q = 1e\+308 m\^2")
    assert out == "" and not (tmp_path / "out.csv").exists()


def test_a_model_file_with_nan_is_refused(tmp_path, sensor, table):
    path = tmp_path / "m.json"
    path.write_text(model_to_json(sensor, table).replace('"confidence": 0.95', '"confidence": NaN'))
    with pytest.raises(NoiseTableError, match=r"m.json: not valid JSON \(NaN is not JSON"):
        read_model(path)


# -- 9: seeds are used whole or refused --------------------------------------------------------

def test_a_large_seed_is_used_whole_by_the_study(capsys):
    figures = []
    for seed in ("0", str(2 ** 32), str(2 ** 64 + 1)):
        code, out, err = run_cli(capsys, "simulate", "--seeds", "2", "--seed", seed, "--json")
        assert code == 0, err
        figures.append(json.loads(out)["filters"]["proposed"]["rmse_m"])
    assert len(set(figures)) == 3


@pytest.mark.parametrize("command", [["cosim", "--plant", "p.fmu", "--position", "x"], ["report"]])
def test_a_seed_an_fmu_cannot_hold_is_refused(capsys, command):
    code, _, err = run_cli(capsys, *command, "--seed", str(2 ** 32))
    assert_one_line_error(code, err, r"expected a seed, a whole number <= 2147483647, got 4294967296")
    code, _, err = run_cli(capsys, *command, "--seed", "-1")
    assert_one_line_error(code, err, r">= 0, got -1")


# -- 10: velocity and time in the wrong unit -------------------------------------------------

def _scaled(log_text, column, factor):
    lines = log_text.splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        cells[column] = repr(float(cells[column]) * factor)
        out.append(",".join(cells))
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("column, factor, message", [
    (1, 100.0, r"line \d+: column 'v_odo': velocity [\d.]+ looks like cm/s or mm/s: ikf expects m/s"),
    (0, 1000.0, r"line 3: column 't': time steps of 10 \(median\) look like milliseconds: ikf expects s"),
])
def test_velocity_and_time_in_the_wrong_unit_are_refused_unless_trusted(capsys, tmp_path, log_text, column,
                                                                         factor, message):
    path = tmp_path / "units.csv"
    path.write_text(_scaled(log_text, column, factor))
    code, _, err = run_cli(capsys, "run", path, *RUN)
    assert_one_line_error(code, err, re.escape(str(path)), message, "--trust-units")
    code, out, err = run_cli(capsys, "run", path, *RUN, "--trust-units", "--json")
    assert code == 0, err and json.loads(out)["steps"] > 0


# -- 13: one rule for locations, strict cells and headers, model files -----------------------

@pytest.mark.parametrize("edit, message", [
    (lambda rows: rows.__setitem__(3, "1_0,0.1,1.0,0.6"), r"line 4: column 't' holds '1_0', not a number"),
    (lambda rows: rows.__setitem__(3, "inf,0.1,1.0,0.6"), r"line 4: column 't' holds 'inf', not a number"),
    (lambda rows: rows.__setitem__(3, "0.03,0.1,1e999,0.6"), r"line 4: column 'ir_v' holds '1e999', too large"),
    (lambda rows: rows.__setitem__(3, "0.03,٣,1.0,0.6"), r"line 4: column 'v_odo' holds '٣', not a number"),
    (lambda rows: rows.__setitem__(3, "0.03,0.1,1.0,0.6,7"), r"line 4: 5 cells, but the header names 4 columns"),
    (lambda rows: rows.__setitem__(0, "t,v_odo,ir_v,t"), r"line 1: column 't' appears more than once"),
    (lambda rows: rows.__setitem__(3, "0.03,0.1\x00,1.0,0.6"), r"line 4: column 'v_odo' holds '0.1\\x00', not"),
])
def test_cells_and_headers_are_read_strictly(capsys, tmp_path, edit, message):
    rows = ["t,v_odo,ir_v,x_enc"] + [f"{0.01 * k:.2f},0.1,1.0,0.6" for k in range(10)]
    edit(rows)
    path = tmp_path / "strict.csv"
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")
    code, _, err = run_cli(capsys, "run", path, *RUN)
    assert_one_line_error(code, err, re.escape(f"{path}, ") + message)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(version=99), r'"version" is 99; this ikf reads versions 1 to'),
    (lambda d: d.update(version=True), r'"version" is true'),
    (lambda d: d.pop("version"), r'"version" is null'),
    (lambda d: d.update(sensor="x"), r'"sensor" must be an object \{\.\.\.\}, got "x"'),
    (lambda d: d.update(noise_table=[1, 2]), r'"noise_table" must be an object'),
    (lambda d: d["noise_table"].update(std_v=[1000.0] * len(d["noise_table"]["std_v"]),
                                       variance_v2=[1e6] * len(d["noise_table"]["std_v"]),
                                       std_ci_v=[[900.0, 1100.0]] * len(d["noise_table"]["std_v"])),
     r"std_v of bin 0 is 1000 V, wider than the bins' whole span"),
])
def test_model_files_out_of_format_or_reason_are_refused(capsys, tmp_path, sensor, table, edit, message):
    document = json.loads(model_to_json(sensor, table))
    edit(document)
    path = tmp_path / "model.json"
    path.write_text(json.dumps(document))
    code, _, err = run_cli(capsys, "simulate", "--seeds", "2", "--table", path)
    assert_one_line_error(code, err, re.escape(str(path)), message)


def test_log_errors_name_the_users_column_and_physical_line(tmp_path):
    path = tmp_path / "back.csv"
    path.write_text("# exported\nt_s,v,V\n0.0,0.1,1.0\n\n0.2,0.1,1.0\n0.1,0.1,1.0\n")
    with pytest.raises(LogError, match=r"back.csv, line 6: column 't_s': time must increase strictly"):
        read_log(path, time="t_s", velocity="v", voltage="V")


# -- 11: system files and FMUs ---------------------------------------------------------------

def test_a_stop_between_two_steps_is_refused(tmp_path):
    from ikf.cosim.system import load_system

    (tmp_path / "p.fmu").write_bytes(b"")
    (tmp_path / "s.toml").write_text('[system]\nstep = 0.01\nstop = 12.305\n[fmus.p]\npath = "p.fmu"\n')
    with pytest.raises(CosimError, match=r"stop 12.305 s is not a whole number of steps of 0.01 s from 0 s "
                                         r"\(1230.5 steps\); use stop = 12.3 or 12.31"):
        load_system(tmp_path / "s.toml")
    (tmp_path / "ok.toml").write_text('[system]\nstep = 0.01\nstop = 15.6\n[fmus.p]\npath = "p.fmu"\n')
    assert load_system(tmp_path / "ok.toml").n_steps == 1560


@pytest.fixture(scope="module")
def paper_setup(tmp_path_factory):
    from ikf.cosim.setups import paper_system

    return paper_system(built_fmus(tmp_path_factory), 0, 0, PaperScenario())


def _parameters(system, name, **values):
    return dataclasses.replace(system, fmus=tuple(
        s._replace(parameters=dict(s.parameters, **values)) if s.name == name else s
        for s in system.fmus))


@pytest.mark.parametrize("name, values, message", [
    ("proposed", {"noise_mode": True}, r"proposed.noise_mode is Integer; cannot set it to True"),
    ("sensor", {"seed": 2 ** 32}, r"sensor.seed is Integer; cannot set it to 4294967296 \(an FMI Integer has 32 bits\)"),
    ("proposed", {"x0": True}, r"proposed.x0 is Real; cannot set it to True"),
])
def test_parameter_values_must_fit_their_fmi_type(paper_setup, name, values, message):
    from ikf.cosim.estimates import run_with_metrics

    with pytest.raises(CosimError, match=message):
        run_with_metrics(_parameters(paper_setup, name, **values))


def test_a_feedthrough_loop_inside_one_fmu_is_refused(paper_setup):
    from ikf.cosim.estimates import run_with_metrics
    from ikf.cosim.system import Connection

    looped = tuple(c for c in paper_setup.connections if (c.dst_fmu, c.dst_var) != ("proposed", "ir_voltage"))
    looped += (Connection("proposed", "x_hat", "proposed", "ir_voltage", 0.0, 2.0),)  # scaled: no unit mismatch
    with pytest.raises(CosimError, match=r"algebraic loop: connection \d+ \(proposed.x_hat -> proposed.ir_voltage "
                                         r"\(offset 0, scale 2\)\) feeds proposed's output x_hat back into its "
                                         r"input ir_voltage"):
        run_with_metrics(dataclasses.replace(paper_setup, connections=looped))


def test_a_line_break_in_a_users_name_stays_on_one_line(capsys, tmp_path):
    (tmp_path / "s.toml").write_text('[system]\nstep = 0.1\nstop = 1.0\n[fmus."a\\nb"]\npath = 3\n')
    code, _, err = run_cli(capsys, "cosim", tmp_path / "s.toml")
    assert_one_line_error(code, err, r"\[fmus.a\\nb\] path must be a string")


# -- 5: a Monte Carlo study in chunks gives the same figures as one batch ---------------------

def test_a_study_in_chunks_equals_one_batch_and_reports_progress(rig):
    from ikf.core.noise import BinnedR, branch_readings, observe
    from ikf.estimation.metrics import compute_metrics
    from ikf.estimation.study import StudyConfig, estimate, run_study, voltage_rule
    from ikf.models.rig import simulate_batch

    config = StudyConfig(rig, runs=7, seed=5)
    whole = run_study(config)
    # A study that fits one chunk computes exactly what one batch of all runs gives.
    batch = simulate_batch(config.scenario, rig, 5, 7)
    observations = observe(batch.voltage_v, rig.sensor, rig.table)
    est = estimate(batch, observations, BinnedR.from_table(rig.sensor, rig.table), whole.q_m2, 1.0 * config.scenario.start_m,
                   config.initial_std_m ** 2, gate=config.gate,
                   branch=branch_readings(batch.voltage_v, rig.sensor, rig.table),
                   voltage=voltage_rule(rig.sensor, rig.table, whole.config.update))  # the study's update
    direct = compute_metrics(est.x_hat_m, batch.x_ref_m, est.observations.bin, rig.table.n_bins, est.result.observed)
    for a, b in zip(whole.filters["proposed"].metrics, direct):
        np.testing.assert_array_equal(a, b)
    calls = []
    chunked = run_study(config, progress=lambda done, total: calls.append((done, total)), chunk_runs=3)
    for name in whole.filters:  # the same runs; sums over time may round differently per chunk width
        for field, a, b in zip(whole.filters[name].metrics._fields, whole.filters[name].metrics,
                               chunked.filters[name].metrics):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=0, err_msg=f"{name} {field}")
    np.testing.assert_allclose(chunked.best_constant_search[1], whole.best_constant_search[1], rtol=1e-12)
    for name in whole.filters:  # the readings' fates, pooled over the chunks
        a, b = whole.filters[name].counts, chunked.filters[name].counts
        assert (a is None) == (b is None), name
        if a is not None:
            assert {k: v for k, v in a.items() if k != "mean_nis"} == {k: v for k, v in b.items() if k != "mean_nis"}
            assert b["mean_nis"] == pytest.approx(a["mean_nis"], rel=1e-12)
    np.testing.assert_allclose(chunked.best_constant.r_m2, whole.best_constant.r_m2, rtol=5e-3)
    assert chunked.log.n_runs == 3 and whole.log.n_runs == 7
    np.testing.assert_allclose(chunked.estimates["proposed"].x_hat_m, whole.estimates["proposed"].x_hat_m[:, :3],
                               rtol=1e-13, atol=0)
    assert calls[-1][0] == calls[-1][1] and all(d <= t for d, t in calls)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)


# -- 6 and 3: co-simulations stream, say how long they take, and stop on Ctrl-C ----------------

def _cart_system(fmus, steps: int, step_s: float = 0.01):
    """The native cart alone (no Python FMU: it runs in the test process), ``steps`` steps."""
    from ikf.cosim.system import FmuSpec, System

    return System("cart", (FmuSpec("cart", fmus["cart_c"], {"mode": 0}),), (), step_s, steps * step_s)


@pytest.mark.parametrize("edit, message", [
    ({"stop_s": 1e12}, (r"1e\+14 steps of 0.01 s from 0 s to 1e\+12 s would take at least 31.7 years \(5 FMUs at "
                        r"2 us each a step, faster than any run measured\), more than the 1 day allowed")),
    ({"step_s": 1e-12, "stop_s": 16.0}, r"1.6e\+13 steps of 1e-12 s .* would take at least 5.07 years"),
])
def test_a_cosimulation_that_would_take_years_is_refused_before_any_fmu_runs(capsys, paper_setup, tmp_path, edit,
                                                                              message):
    from ikf.cosim.system import to_toml

    (tmp_path / "long.toml").write_text(to_toml(dataclasses.replace(paper_setup, **edit).to_dict()))
    code, _, err = run_cli(capsys, "cosim", tmp_path / "long.toml", "-o", tmp_path / "out.csv")
    assert_one_line_error(code, err, message, r"raise the limit \(ikf cosim --max-hours\)")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.toml"]  # no output, no working folder left
    # --max-hours moves the limit (here below even the fastest master's estimate).
    code, _, err = run_cli(capsys, "cosim", tmp_path / "long.toml", "--max-hours", "1e-9")
    assert_one_line_error(code, err, r"more than the 3.6e-06 s allowed")


@pytest.mark.forked
def test_a_cosimulation_projected_too_long_from_its_pace_is_refused_early(paper_setup, tmp_path):
    from ikf.cosim.estimates import run_with_metrics

    # 1.9e6 steps: under the 20 s the floor (5 FMUs at 2 us a step) allows, so the pace decides; at the
    # native FMUs' pace (some 30 us a step here, 15 us on a machine twice as fast) 28-60 s or more. (1e5
    # steps, as this test once had, took only 3 s at the native pace on a quiet machine.)
    long_run = dataclasses.replace(paper_setup, stop_s=19000.0)
    with pytest.raises(CosimError, match=r"1.9e\+06 steps of 0.01 s from 0 s to 19000 s would take about .* \(from "
                                         r"the pace of .* s of it\), more than the 20 s allowed: use a larger step"):
        run_with_metrics(long_run, output=tmp_path / "out.csv", max_wall_s=20.0, record=False)
    assert list(tmp_path.iterdir()) == []  # the partial file is gone


def test_a_long_cosimulation_announces_how_long_it_will_take(tmp_path_factory, tmp_path, monkeypatch):
    from ikf.core import pace
    from ikf.cosim.master import run_system

    monkeypatch.setattr(pace, "NOTICE_S", 0.0)  # every run counts as long
    monkeypatch.setattr(pace, "PROBE_S", 0.0)  # measured at once
    notes = []
    run_system(_cart_system(built_fmus(tmp_path_factory), 100), record=False, notice=notes.append, workdir=tmp_path)
    assert len(notes) == 1 and re.fullmatch(r"100 steps of 0.01 s from 0 s to 1 s: about .* to go; Ctrl-C stops it",
                                            notes[0]), notes


def test_a_streamed_cosimulation_holds_no_more_memory_for_more_steps(tmp_path_factory, tmp_path):
    import tracemalloc

    from ikf.cosim.master import CHUNK_ROWS, run_system

    fmus = built_fmus(tmp_path_factory)

    def peak(steps, **options):
        run_system(_cart_system(fmus, 50), workdir=tmp_path, **options)  # imports and caches, once
        tracemalloc.start()
        try:
            result = run_system(_cart_system(fmus, steps), workdir=tmp_path, **options)
            return tracemalloc.get_traced_memory()[1], result
        finally:
            tracemalloc.stop()

    short, _ = peak(2 * CHUNK_ROWS, record=False, output=tmp_path / "short.csv")
    long, result = peak(16 * CHUNK_ROWS, record=False, output=tmp_path / "long.csv")
    assert result.points == 16 * CHUNK_ROWS + 1 and result.time_s is None and not result.values
    assert sum(1 for _ in (tmp_path / "long.csv").open()) == 16 * CHUNK_ROWS + 2  # header and every point
    # Eight times the steps, the same memory (within 100 kB). A row of time and the cart's three
    # outputs is 32 B: keeping the 16 chunks takes 0.5 MB, which the measure sees in a recorded
    # run (less the CSV formatting a streamed run does and a recorded one does not).
    assert long < short + 100_000, (short, long)
    recorded, kept = peak(16 * CHUNK_ROWS, record=True)
    assert recorded > long + 200_000, (long, recorded)
    # The streamed file holds exactly what the recorded run kept.
    write_columns(tmp_path / "kept.csv", kept.to_columns())
    assert (tmp_path / "kept.csv").read_bytes() == (tmp_path / "long.csv").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.csv", "long.csv", "short.csv"]


def test_a_study_that_would_take_years_is_refused_after_its_first_chunks(capsys):
    code, out, err = run_cli(capsys, "simulate", "--seeds", 10 ** 9, "--json", "--quiet")
    assert_one_line_error(code, err, r"1000000000 Monte Carlo runs would take about [\d.]+ years \(from the pace of "
                                     r".* s of it\), more than the 1 day allowed: give fewer --seeds, or raise the "
                                     r"limit \(--max-hours\)")
    assert out == ""


def test_recording_a_run_too_large_for_memory_is_refused_before_it_starts(paper_setup):
    from ikf.cosim.estimates import run_with_metrics

    huge = dataclasses.replace(paper_setup, stop_s=1e5)  # 1e7 steps: minutes at the floor, GiB to record
    with pytest.raises(CosimError, match=r"1e\+07 steps of 0.01 s from 0 s to 100000 s would record .* GiB\), more "
                                         r"than the 2 GiB a run may hold in memory: stream it to a file instead"):
        run_with_metrics(huge)


@pytest.mark.forked
def test_metrics_summed_chunk_by_chunk_equal_those_of_the_whole_run(paper_setup, tmp_path):
    from ikf.cosim.estimates import run_with_metrics
    from ikf.cosim.master import CHUNK_ROWS
    from ikf.estimation.metrics import compute_metrics

    result = run_with_metrics(paper_setup, workdir=tmp_path)
    assert result.points > CHUNK_ROWS  # more than one chunk
    for name in ("proposed", "conventional"):
        v = result.values
        whole = compute_metrics(v[f"{name}.x_hat"], result.truth, v[f"{name}.reading_bin"].astype(np.intp), 10,
                                v[f"{name}.observed"].astype(bool))
        for field, a, b in zip(whole._fields, whole, result.metrics[name]):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-15, err_msg=f"{name} {field}")
    assert list(tmp_path.iterdir()) == []  # the unpacked FMUs are gone


def test_ctrl_c_during_a_cosimulation_stops_it_with_status_130_and_no_output(paper_setup, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from ikf.cosim.system import to_toml

    long_run = dataclasses.replace(paper_setup, stop_s=5000.0)  # minutes of stepping if not stopped
    (tmp_path / "long.toml").write_text(to_toml(long_run.to_dict()))
    (tmp_path / "tmp").mkdir()
    (tmp_path / "out").mkdir()
    child = subprocess.Popen([sys.executable, "-m", "ikf", "cosim", tmp_path / "long.toml", "-o",
                              tmp_path / "out" / "out.csv"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=dict(os.environ, TMPDIR=str(tmp_path / "tmp"), PYTHONFAULTHANDLER="1"),
                             # as from a terminal: Ctrl-C not ignored, whatever this test process inherited
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        for _ in range(600):  # rows are being written: the run is under way
            if any(p.name.startswith(".out.csv.") and p.stat().st_size > 0 for p in (tmp_path / "out").iterdir()):
                break
            time.sleep(0.1)
        assert child.poll() is None, child.communicate()
        unpacked = [p for p in (tmp_path / "out").glob(".ikf_quick_*/.ikf_cosim_*/*")]
        assert sorted(p.name for p in unpacked) == ["conventional", "odometry", "proposed", "rig", "sensor"]
        child.send_signal(signal.SIGINT)
        try:
            out, err = child.communicate(timeout=60)
        except subprocess.TimeoutExpired:  # say where it hangs: faulthandler dumps every thread on SIGABRT
            child.send_signal(signal.SIGABRT)
            _, err = child.communicate(timeout=30)
            pytest.fail(f"the co-simulation did not stop within 60 s of Ctrl-C; where it was:\n{err[-4000:]}")
    finally:
        child.kill()
    assert child.returncode == 130, err
    assert err.endswith("ikf cosim: interrupted\n") and "Traceback" not in err and out == ""
    # No output, no partial file, no working folder; nothing in the system's temporary folder.
    assert list((tmp_path / "out").iterdir()) == [] and list((tmp_path / "tmp").iterdir()) == []


def test_cosim_makes_no_file_outside_the_outputs_folder(tmp_path_factory, tmp_path):
    """(The report's own check: ``tests/test_report.py``, on its module report.)"""
    fmus = built_fmus(tmp_path_factory)
    watched, out = tmp_path / "tmp", tmp_path / "out dir"  # a space in the output's path, too
    watched.mkdir()
    out.mkdir()
    # The quick form builds three Python FMUs and unpacks four.
    run = run_ikf_watching(["cosim", "--plant", fmus["cart_c"], "--position", "x", "--stop", "1",
                            "-o", out / "run.csv"], tmp_path, watched)
    assert run.code == 0 and not run.seen, (run.err, run.seen)
    assert sorted(p.name for p in out.iterdir()) == ["run.csv"]


# -- 12: every Python FMU refuses calls out of the FMI calling sequence -----------------------

#: Per FMU kind: parameters, inputs to set once stepping, and an output that moves with a
#: step (a noise draw, the state) and so shows whether a refused step left the FMU where it was.
SEQUENCE_CASES = {
    "estimator_py": ({}, {"ir_voltage": 1.0, "v_odo": 0.5}, "x_dr"),  # the native one: tests/test_native_fmu.py
    "sensor": ({}, {"distance": 0.8}, "voltage"),
    "odometry": ({}, {"v_true": 0.3}, "v_odo"),
    "rig": ({"mode": 0}, {"drive": 1.0}, "x"),  # driven: it moves from the first step
}


@pytest.mark.forked
@pytest.mark.parametrize("kind", sorted(SEQUENCE_CASES))
def test_every_python_fmu_refuses_steps_out_of_the_calling_sequence(tmp_path_factory, tmp_path, kind):
    from fmpy import extract
    from fmpy.fmi1 import FMICallException

    from fmu_helpers import Harness

    parameters, inputs, moving = SEQUENCE_CASES[kind]
    path = built_fmus(tmp_path_factory)[kind]

    def refused(unit, time, pattern):
        before = len(unit.messages)
        with pytest.raises(FMICallException):
            unit.fmu.doStep(time, 0.01)
        assert any(status == 3 and re.search(pattern, m) for status, m in unit.messages[before:]), unit.messages

    def logged(unit, call, pattern):
        before = len(unit.messages)
        call()  # pythonfmu cannot return an error here without dropping the instance: logged, ignored
        assert any(status == 3 and re.search(pattern, m) for status, m in unit.messages[before:]), unit.messages

    unit = Harness(path, "seq", unzipdir=extract(str(path), str(tmp_path / "unpacked")))
    refused(unit, 0.0, r"seq: fmi2DoStep before fmi2EnterInitializationMode is not allowed")
    logged(unit, unit.fmu.exitInitializationMode, r"seq: fmi2ExitInitializationMode before "
                                                   r"fmi2EnterInitializationMode is not allowed .*; ignored")
    unit.fmu.setupExperiment(startTime=2.0)
    for name, value in parameters.items():
        unit.set(name, value)
    unit.fmu.enterInitializationMode()
    refused(unit, 2.0, r"fmi2DoStep in initialisation mode")
    logged(unit, unit.fmu.enterInitializationMode, r"fmi2EnterInitializationMode in initialisation mode")
    unit.fmu.exitInitializationMode()
    for name, value in inputs.items():
        unit.set(name, value)
    refused(unit, 0.0, r"currentCommunicationPoint 0.0 s, but the FMU is at t = 2.0 s")  # its own start time
    unit.fmu.doStep(2.0, 0.01)
    value = unit.get(moving)
    refused(unit, 2.5, r"currentCommunicationPoint 2.5 s, but the FMU is at t = 2.01 s")
    assert unit.get(moving) == value  # a refused step does not move the state (nor draw noise)
    unit.fmu.doStep(2.01, 0.01)
    assert unit.get(moving) != value  # an accepted one does
    unit.fmu.terminate()
    refused(unit, 2.02, r"fmi2DoStep after fmi2Terminate")
    unit.free()


def test_calibration_and_replay_problems_name_the_file_and_line(capsys, tmp_path, log_text):
    samples = tmp_path / "cal.csv"
    # Most distances <= 0: refused (a few are dropped and named, tests/test_calibrate_real_habits.py).
    samples.write_text("d,v\n" + "".join(f"{-0.2 - 0.001 * k},{1.0 + 0.001 * k}\n" for k in range(150))
                       + "0.5,1.0\n")
    code, _, err = run_cli(capsys, "calibrate", samples, "--distance", "d", "--voltage", "v", "-o", tmp_path / "m.json")
    assert_one_line_error(code, err, re.escape(f"{samples}: distance must be > 0 m, got -0.2 at row 0 (and in 150 of "
                                               "151 rows)"))
    samples.write_text("d,v\n" + "".join(f"{20 + 0.1 * k},{1.0 + 0.001 * k}\n" for k in range(50)))
    code, _, err = run_cli(capsys, "calibrate", samples, "--distance", "d", "--voltage", "v", "-o", tmp_path / "m.json")
    # (judged on the typical, 90th-percentile value: a few sentinel rows must not decide)
    assert_one_line_error(code, err, re.escape(f"{samples}: distance values up to ") + r"2\d\.\d+ look like centimetres")
    log = tmp_path / "mv.csv"
    log.write_text(_scaled(log_text, 2, 1000.0))
    code, _, err = run_cli(capsys, "run", log, *RUN)
    assert_one_line_error(code, err, re.escape(f"{log}: voltage values up to"), "look like millivolts")


def test_a_pipe_is_read_whole_and_a_device_is_refused(tmp_path, log_text):
    import threading

    fifo = tmp_path / "log.pipe"
    os.mkfifo(fifo)
    writer = threading.Thread(target=lambda: fifo.write_bytes(gzip.compress(log_text.encode())))
    writer.start()
    piped = read_columns(fifo, {"t": "t"})  # the compression is recognised without consuming the pipe
    writer.join()
    assert piped.values["t"].size == log_text.count("\n") - 1
    with pytest.raises(LogError, match=r"/dev/zero: is not a regular file"):
        read_columns("/dev/zero", {"t": "t"})


# -- more careless input: outputs named like inputs, columns, separators, gaps, bins -----------

def _tuned_file(folder):
    path = folder / "t.json"
    path.write_text(json.dumps({"q0_m2": 4e-8, "q1": 3.0, "r_scale": 1.0, "neg_log_likelihood": 0.0,
                                "default_neg_log_likelihood": 0.0, "readings": 10}))
    return path


@pytest.mark.parametrize("argv, victim", [
    (lambda f: ["gains", "--table", f / "model.json", "-o", f / "model.json"], "model.json"),
    (lambda f: ["tune", f / "run.csv", *RUN, "-o", f / "run.csv"], "run.csv"),
    (lambda f: ["run", f / "run.csv", *RUN, "--tuned", f / "t.json", "-o", f / "t.json"], "t.json"),
])
def test_every_command_refuses_an_output_that_is_one_of_its_inputs(capsys, tmp_path, log_text, sensor, table, argv,
                                                                   victim):
    (tmp_path / "run.csv").write_text(log_text)
    (tmp_path / "model.json").write_text(model_to_json(sensor, table))
    _tuned_file(tmp_path)
    before = (tmp_path / victim).read_bytes()
    code, out, err = run_cli(capsys, *argv(tmp_path))
    assert_one_line_error(code, err, rf"{victim}: -o would overwrite the input .*{victim}; give another output file")
    assert (tmp_path / victim).read_bytes() == before and out == ""


@pytest.mark.parametrize("argv, message", [
    (["gains", "-o", "DIR"], r"DIR: -o is a folder; give a file name in it"),
    (["report", "-o", "run.pdf.csv"], r"run.pdf.csv: the report is a PDF; give -o a name ending in .pdf"),
    (["run", "RUN", "--time", "t", "--velocity", "v_odo", "--voltage", "ir_v", "--truth", "ir_v"],
     r"column 'ir_v' is given for both voltage and truth \(--voltage and --truth\); give each its own column"),
    (["calibrate", "RUN", "--distance", "x_enc", "--voltage", "x_enc", "-o", "m.json"],
     r"column 'x_enc' is given for both distance and voltage"),
    (["run", "RUN", *RUN, "--tuned", "DIR"], r"DIR: cannot read the tuned noise \(Is a directory\)"),
    (["run", "RUN", *RUN, "--tuned", "EMPTY"], r"EMPTY: not a file from `ikf tune` \(not valid JSON: Expecting value "
                                               r"at line 1\)$"),
    (["run", "RUN", *RUN, "--tuned", "LIST"], r"LIST: not a file from `ikf tune` \(it is not a JSON object\)$"),
    (["run", "RUN", *RUN, "--tuned", "MODEL"], r"MODEL: not a file from `ikf tune` \(it lacks 'q0_m2', 'q1', "),
])
def test_careless_options_are_one_line_naming_the_file(capsys, tmp_path, log_text, sensor, table, argv, message):
    (tmp_path / "DIR").mkdir()
    (tmp_path / "RUN").write_text(log_text)
    (tmp_path / "EMPTY").write_text("")
    (tmp_path / "LIST").write_text("[1, 2]")
    (tmp_path / "MODEL").write_text(model_to_json(sensor, table))
    before = sorted(p.name for p in tmp_path.iterdir())
    names = {"DIR", "RUN", "EMPTY", "LIST", "MODEL", "run.pdf.csv", "m.json"}
    code, out, err = run_cli(capsys, *[tmp_path / a if a in names else a for a in argv])
    assert_one_line_error(code, err, message.replace("DIR", re.escape(str(tmp_path / "DIR")))
                          if message.startswith("DIR") else message)
    assert "Traceback" not in err and out == "" and sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.parametrize("separator", [";", "\t", ", "])
def test_semicolon_tab_and_spaced_csv_read_as_the_comma_file(capsys, tmp_path, log_text, separator):
    (tmp_path / "comma.csv").write_text(log_text)
    (tmp_path / "other.csv").write_text(log_text.replace(",", separator))
    results = []
    for name in ("comma.csv", "other.csv"):
        code, out, err = run_cli(capsys, "run", tmp_path / name, *RUN, "--json")
        assert code == 0, err
        results.append(json.loads(out))
    assert results[0] == results[1]


@pytest.mark.parametrize("separator", [";", "\t"])
def test_a_decimal_comma_reads_in_a_semicolon_or_tab_file_and_is_named_in_a_comma_file(capsys, tmp_path, log_text,
                                                                                      separator):
    rows = log_text.splitlines()
    euro = [rows[0].replace(",", separator)] + [separator.join(c.replace(".", ",") for c in r.split(","))
                                                 for r in rows[1:]]
    (tmp_path / "euro.csv").write_text("\n".join(euro) + "\n")
    (tmp_path / "comma.csv").write_text(log_text)
    results = []
    for name in ("comma.csv", "euro.csv"):
        code, out, err = run_cli(capsys, "run", tmp_path / name, *RUN, "--json")
        assert code == 0, err
        results.append(json.loads(out))
    assert results[0] == results[1]
    # Separated by commas, "0,0" is not one number: named, with the hint.
    quoted = [rows[0]] + [",".join(f'"{c.replace(".", ",")}"' for c in r.split(",")) for r in rows[1:]]
    (tmp_path / "quoted.csv").write_text("\n".join(quoted) + "\n")
    code, _, err = run_cli(capsys, "run", tmp_path / "quoted.csv", *RUN)
    assert_one_line_error(code, err, r"quoted.csv, line 2: column 't' holds '0,0', not a number \(a decimal comma\? "
                                     r"write numbers with a decimal point\)")


def test_a_break_in_the_time_axis_is_refused_unless_trusted(capsys, tmp_path, log_text):
    rows = log_text.splitlines()
    joined = rows[:601] + [",".join([repr(float(r.split(",")[0]) + 100.0)] + r.split(",")[1:]) for r in rows[601:]]
    (tmp_path / "joined.csv").write_text("\n".join(joined) + "\n")
    code, _, err = run_cli(capsys, "run", tmp_path / "joined.csv", *RUN)
    assert_one_line_error(code, err, r"joined.csv, line 602: column 't': a gap of 100.01 s in time after 5.99 s, "
                                     r"10001 times the median step \(0.01 s\): a break in the log", "--trust-units")
    code, out, err = run_cli(capsys, "run", tmp_path / "joined.csv", *RUN, "--trust-units", "--json")
    assert code == 0 and json.loads(out)["steps"] == len(rows) - 1, err
    # A dropout of a few samples is no break.
    dropped = rows[:300] + rows[305:]
    (tmp_path / "dropout.csv").write_text("\n".join(dropped) + "\n")
    code, out, err = run_cli(capsys, "run", tmp_path / "dropout.csv", *RUN, "--json")
    assert code == 0, err


@pytest.mark.parametrize("bins, message", [
    ("1000000", r"--bins 1000000 is more bins than the \d+ samples on the valid branch: set fewer --bins"),
    ("1001 --bins-by count --min-count 1", r"--bins 1001 is more bins than the \d+ samples"),
    ("50", r"too few samples \(--min-count 30\): bin 0 .* has \d+ samples; .*; and \d+ more bins"),
])
def test_more_bins_than_the_samples_can_fill_are_refused(capsys, tmp_path, sensor, table, rng, bins, message):
    from ikf.core.readings import ir_reading

    distance = np.repeat(np.linspace(0.2, 1.5, 40), 25)
    voltage = ir_reading(distance, rng.standard_normal(distance.size), sensor, table)
    write_columns(tmp_path / "cal.csv", {"d": distance, "v": voltage})
    code, _, err = run_cli(capsys, "calibrate", tmp_path / "cal.csv", "--distance", "d", "--voltage", "v",
                           "--bins", *bins.split(), "-o", tmp_path / "m.json")
    assert_one_line_error(code, err, message)
    assert not (tmp_path / "m.json").exists()


def test_equal_count_edges_with_more_bins_than_values_stay_inside_the_values():
    from ikf.models.calibration import equal_count_edges

    values = np.linspace(0.5, 2.5, 7)
    edges = equal_count_edges(values, 50, 0.4, 2.6)
    assert edges[0] == 0.4 and edges[-1] == 2.6 and np.all(np.diff(edges) > 0)
    # Every inner edge lies halfway between two neighbouring values: at most one per gap.
    np.testing.assert_allclose(edges[1:-1], (values[:-1] + values[1:]) / 2)


@pytest.mark.parametrize("scale, message", [
    ("1e300", r"--noise-scale\) 1e\+300 makes the noise std of bin \d+ 3e\+298 V, wider than the bins' whole span"),
    ("1e-300", r"--noise-scale\) 1e-300 makes the noise of bin \d+ vanish \(.* V, a variance of 0 in double"),
])
def test_a_noise_scale_that_leaves_no_noise_model_is_refused(capsys, scale, message):
    code, out, err = run_cli(capsys, "simulate", "--seeds", "2", "--quiet", "--noise-scale", scale)
    assert_one_line_error(code, err, message)
    assert out == ""


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["noise_table"]["std_v"].__setitem__(0, "1_0e-3"), r"\"noise_table\".\"std_v\" holds \"1_0e-3\", not a "
                                                                   r"number \(write numbers without quotes\)"),
    (lambda d: d["noise_table"]["mean_v"].__setitem__(2, True), r"\"noise_table\".\"mean_v\" holds true, not a number"),
    (lambda d: d["noise_table"]["std_v"].__setitem__(0, [0.03]), r"noise table: bin standard deviation must be numeric"),
    (lambda d: d["noise_table"].__setitem__("edges_v", [v + 100 for v in d["noise_table"]["edges_v"]]),
     r"bin edge 0 at 100.\d+ V lies off the sensor curve's valid branch .*: the noise table does not match the sensor"),
])
def test_a_model_file_with_quoted_numbers_or_a_table_off_its_sensor_is_refused_by_every_command(
        capsys, tmp_path, sensor, table, edit, message):
    document = json.loads(model_to_json(sensor, table))
    edit(document)
    path = tmp_path / "model.json"
    path.write_text(json.dumps(document))
    for command in (["gains"], ["fmu", "build", "sensor", "-o", tmp_path / "s.fmu"]):
        code, _, err = run_cli(capsys, *command, "--table", path)
        assert_one_line_error(code, err, re.escape(str(path)) + ": " , message)
    assert not (tmp_path / "s.fmu").exists()


@pytest.mark.parametrize("source, message", [
    ("rig.v", r"connection 1 \(rig.v -> sensor.distance\): rig.v is in m/s but sensor.distance takes m; connect a "
              r"variable of that unit \(or convert with offset and scale\)"),
    ("der(rig.x)", r"connection 1 \(rig.der\(x\) -> sensor.distance\): rig.der\(x\) is in m/s but sensor.distance "
                   r"takes m"),
])
def test_a_connection_between_variables_of_different_units_is_refused(paper_setup, source, message):
    from ikf.cosim.estimates import run_with_metrics
    from ikf.cosim.system import System

    document = paper_setup.to_dict()
    document["connections"] = [f"{source} -> sensor.distance"] + [
        c for c in document["connections"] if c["to"] != "sensor.distance"]
    with pytest.raises(CosimError, match=message):
        run_with_metrics(System.from_dict(document))


def test_der_of_an_fmu_variable_reads_either_way():
    from ikf.cosim.system import _connection

    problems = []
    assert _connection("der(rig.x) -> odometry.v_true", 1, problems) == _connection("rig.der(x) -> odometry.v_true", 1,
                                                                                    problems)
    assert problems == []


@pytest.mark.parametrize("options, message", [
    (["--position", "v"], r"--position v: the plant declares it in m/s, not m; give the plant's position output in m"),
    (["--position", "x", "--velocity", "a"], r"--velocity a: the plant declares it in m/s2, not m/s"),
])
def test_the_quick_form_refuses_a_position_or_velocity_in_another_unit(capsys, tmp_path_factory, tmp_path, options,
                                                                       message):
    plant = built_fmus(tmp_path_factory)["cart_c"]
    code, out, err = run_cli(capsys, "cosim", "--plant", plant, *options, "--stop", "1", "-o", tmp_path / "o.csv")
    assert_one_line_error(code, err, message)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--q=--"], r"argument --q: expected a value, got '--'"),  # argparse passed an empty list on
    (["gains", "--dt", "1_0e-3"], r"argument --dt: expected a number, got '1_0e-3'"),  # float() read it as 0.01
    (["gains", "--q", "\u0661e-8"], r"argument --q: expected a number"),  # a non-ASCII digit
])
def test_option_values_are_read_as_strictly_as_cells(capsys, argv, message):
    code, out, err = run_cli(capsys, *argv)
    assert_one_line_error(code, err, message)
    assert out == ""
