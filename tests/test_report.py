"""``ikf report``: the PDF's sections, its Table 1 against ``ikf simulate``, rendering,
byte-identical reruns, and every bad input a user can give."""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess

import numpy as np
import pypdf
import pytest

from ikf.estimation.metrics import Interval
from ikf.cli.main import main
from ikf.text import with_interval
from ikf.io import model_to_json, write_columns
from ikf.core.noise_table import NoiseTable
from ikf.models.rig import simulate
from ikf.core.scenarios import PaperScenario
from ikf.reports.document import SECTIONS
from ikf.reports.progress import Progress, progress_for
from ikf.reports.provenance import report_date
from ikf.reports.tables import FILTER_LABELS
from fmu_helpers import run_in_fork, run_ikf_watching

EPOCH = "1700000000"
RUNS = "4"
SEED = "3"


def run_cli(args, capsys):
    """``ikf ARGS`` in-process: exit status, stdout, stderr."""
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def make_report(path, *extra):
    """``ikf report --quick ...`` in a forked process (its co-simulation loads Python FMUs)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOURCE_DATE_EPOCH", EPOCH)
        args = ["report", "--quick", "--quiet", "--seeds", RUNS, "--seed", SEED, "-o", str(path), *extra]
        assert run_in_fork(main, args) == 0
    return path


def report_log_args(log_csv) -> list[str]:
    return ["--log", str(log_csv), "--time", "t_s", "--velocity", "v_odo", "--voltage", "ir_v", "--truth", "x_enc"]


def pdf_text(path) -> list[str]:
    return [page.extract_text() for page in pypdf.PdfReader(str(path)).pages]


@pytest.fixture(scope="module")
def log_csv(tmp_path_factory, rig):
    """A simulated experiment written as a recorded log with a truth column."""
    log = simulate(PaperScenario(), rig, seed=11)
    path = tmp_path_factory.mktemp("log") / "experiment.csv"
    write_columns(path, {"t_s": log.time_s, "v_odo": log.v_odo_mps, "ir_v": log.voltage_v, "x_enc": log.x_ref_m})
    return path


@pytest.fixture(scope="module")
def report_run(tmp_path_factory, log_csv):
    """The module's report as a user makes it: ``python -m ikf report`` without ``-o``, in a
    folder whose name has a space, with the temporary folder watched for files left behind."""
    base = tmp_path_factory.mktemp("report")
    folder, watched = base / "my reports", base / "tmp"
    folder.mkdir()
    watched.mkdir()
    args = ["report", "--quick", "--quiet", "--seeds", RUNS, "--seed", SEED, *report_log_args(log_csv)]
    return folder, run_ikf_watching(args, folder, watched, epoch=EPOCH)


@pytest.fixture(scope="module")
def report(report_run):
    folder, run = report_run
    assert run.code == 0, run.err
    return folder / "ikf-report.pdf"


@pytest.fixture(scope="module")
def pages(report):
    return pdf_text(report)


def test_the_pdf_has_every_section(pages):
    text = "\n".join(pages)
    for title in SECTIONS:
        assert title in text, title
    assert "Table 1 analog" in text and "Table 2 analog" in text
    for figure in ("the paper's Fig. 2", "the paper's Fig. 3", "the paper's Fig. 4", "the paper's Fig. 5",
                   "the paper's Fig. 6", "the paper's Fig. 7"):
        assert figure in text
    assert "SHA-256" in text and f"--seed {SEED} --seeds {RUNS} --quick" in text


def test_gain_analysis_and_cosimulation_sections_have_their_content(pages):
    text = "\n".join(pages)
    for index, marker in ((7, "Steady state per bin"), (8, "FMU")):
        body = text.split(SECTIONS[index], 2)[-1].split(SECTIONS[index + 1])[0]
        assert marker in body and "left out" not in body


def _table_row(text: str, label: str) -> str:
    """The line of the Table 1 analog that starts with the filter's label."""
    block = text.split("Table 1 analog: error", 1)[1].split("Paired differences", 1)[0]
    rows = [line for line in block.splitlines() if re.match(re.escape(label) + r" [-+0-9]", line)]
    assert len(rows) == 1, (label, block)
    return rows[0]


def test_table1_numbers_equal_ikf_simulate_json(pages, capsys):
    code, out, _ = run_cli(["simulate", "--seeds", RUNS, "--seed", SEED, "--json"], capsys)
    assert code == 0
    study = json.loads(out)
    text = next(p for p in pages if "Table 1 analog: error" in p)
    figures = dict(study["filters"], best_constant=study["best_constant"])
    for name, values in figures.items():
        row = _table_row(text, FILTER_LABELS[name])
        cells = [with_interval(Interval(values[m], *values["ci95"][m]), sign=(m == "mean_error_m"))
                 for m in ("mean_error_m", "mean_abs_error_m", "rmse_m", "max_abs_error_m")]
        missed = "-" if name == "dead_reckoning" else f"{100 * values['missed_fraction']:.1f} %"
        assert row == " ".join([FILTER_LABELS[name], *cells, missed]
                               + ([f"{study['paper_table1_cm'][name]:+.5g}"] if name in study["paper_table1_cm"]
                                  else [])), name
    assert "-3.1809" in text and "-0.60322" in text


def _block(text: str, start: str, end: str) -> list[str]:
    """The lines of ``text`` between the first ``start`` and the next ``end``."""
    assert start in text, start
    block = text.split(start, 1)[1]
    assert end in block, end
    return block.split(end, 1)[0].splitlines()


def _row(lines: list[str], label: str) -> str:
    """The one line that starts with ``label`` and then a number."""
    rows = [line for line in lines if re.match(re.escape(label) + r" [-+0-9]", line)]
    assert len(rows) == 1, (label, lines)
    return rows[0]


def _same_side_ratio(a: Interval, b: Interval) -> str:
    """a / b where both intervals lie on the same side of zero, else "-" (as the table's caption says)."""
    same = (a.high < 0 and b.high < 0) or (a.low > 0 and b.low > 0)
    return f"{a.mean / b.mean:.2f}" if same else "-"


def test_the_noise_level_tables_equal_ikf_simulate_noise_scale(pages):
    from ikf import api
    from ikf.reports.content import NOISE_SCALES

    text = "\n".join(pages)
    table = _block(text, "The Table 1 analog by noise level: error", "The same runs with the gate off")
    no_gate = _block(text, "The same runs with the gate off", SECTIONS[5])
    model = api.load_model()
    for scale in NOISE_SCALES:
        study = api.simulate(model, runs=int(RUNS), seed=int(SEED), noise_scale=scale)
        f = study.filters
        conv, prop = f["conventional"].interval("mean_error_m"), f["proposed"].interval("mean_error_m")
        std_mv = 1000 * scale * model.table.std_v
        expected = [f"x{scale:g}", f"{std_mv.min():.0f}-{std_mv.max():.0f}", with_interval(conv, sign=True),
                    with_interval(prop, sign=True), _same_side_ratio(conv, prop),
                    with_interval(f["conventional"].interval("rmse_m")), with_interval(f["proposed"].interval("rmse_m"))]
        assert _row(table, f"x{scale:g}") == " ".join(expected), scale
        gated = [f[n].counts["rejected_by_gate"] / (f[n].counts["rejected_by_gate"] + f[n].counts["readings_used"])
                 for n in ("conventional", "proposed")]
        expected = [f"x{scale:g}", with_interval(f["conventional_no_gate"].interval("mean_error_m"), sign=True),
                    with_interval(f["proposed_no_gate"].interval("mean_error_m"), sign=True)] + \
            [f"{100 * g:.1f} %" for g in gated]
        assert _row(no_gate, f"x{scale:g}") == " ".join(expected), scale
    paper = next(line for line in table if line.startswith("paper "))
    assert paper.split()[1:] == ["-", "-3.1809", "-0.60322", f"{-3.1809 / -0.60322:.2f}", "-", "-"]
    assert "The Table 1 analog against the noise level" in text


def test_the_robot_section_equals_ikf_simulate_scenario_robot(pages):
    from ikf import api
    from ikf.reports.content import ROBOT_RUNS
    from ikf.reports.document import ROBOT_TABLE_FILTERS

    text = "\n".join(pages)
    runs = min(int(RUNS), ROBOT_RUNS)
    study = api.simulate(runs=runs, seed=int(SEED), scenario="robot")
    summaries = dict(study.filters, best_constant=study.best_constant)
    errors = _block(text, "The robot scenario: error = estimate - truth", "The proposed filter with its gate against")
    for name in ROBOT_TABLE_FILTERS:
        s = summaries[name]
        cells = [with_interval(s.interval(m), sign=(m == "mean_error_m"))
                 for m in ("mean_error_m", "mean_abs_error_m", "rmse_m", "max_abs_error_m")]
        assert _row(errors, FILTER_LABELS[name]) == " ".join(
            [FILTER_LABELS[name], *cells,
             "-" if name == "dead_reckoning" else f"{100 * s.interval('missed_fraction').mean:.1f} %"]), name
    paired = _block(text, "The proposed filter with its gate against", "Tuned as a user would")
    for other in ("dead_reckoning", "conventional", "best_constant", "oracle", "proposed_no_gate"):
        d = study.paired_difference("rmse_m", "proposed", other)
        ratio = summaries["proposed"].interval("rmse_m").mean / summaries[other].interval("rmse_m").mean
        row = _row(paired, f"proposed - {FILTER_LABELS[other]}")
        assert row.startswith(f"proposed - {FILTER_LABELS[other]} {with_interval(d, sign=True)} {ratio:.3f} "), row
    screened = _block(text, "How each filter screened", "Run 0 of the robot scenario")
    for name in ROBOT_TABLE_FILTERS:
        c = summaries[name].counts
        if c is None:  # dead reckoning and the best constant R have no screening of their own
            continue
        cells = [f"{c[k] / runs:,.1f}" for k in ("readings_used", "rejected_by_gate", "not_observable_by_prediction",
                                                  "foldback_resolved", "off_branch_outliers")]
        assert _row(screened, FILTER_LABELS[name]) == " ".join([FILTER_LABELS[name], *cells, f"{c['mean_nis']:.3f}"])
    assert f"{runs} Monte Carlo runs" in text.split(SECTIONS[5], 2)[-1]
    # tuned as a user would: the process model fitted on the runs' readings, the scale-error state
    tuned = api.simulate(runs=runs, seed=int(SEED), scenario="robot", tune=True, error_model="scale")
    assert f"{tuned.q_source}; every filter" in " ".join(text.split())
    block = _block(text, "Tuned, with the scale-error state", "Tuned: With its gate")
    for other in ("dead_reckoning", "conventional", "best_constant", "oracle", "proposed_no_gate"):
        d = tuned.paired_difference("rmse_m", "proposed", other)
        row = _row(block, f"proposed - {FILTER_LABELS[other]}")
        assert row.startswith(f"proposed - {FILTER_LABELS[other]} {with_interval(d, sign=True)} "), row


def test_table2_numbers_equal_ikf_run_json(pages, log_csv, capsys):
    code, out, _ = run_cli(["run", str(log_csv), "--time", "t_s", "--velocity", "v_odo", "--voltage", "ir_v",
                            "--truth", "x_enc", "--json"], capsys)
    assert code == 0
    replayed = json.loads(out)
    text = "\n".join(pages).split("Table 2 analog: error", 1)[1]
    for name, values in replayed["filters"].items():
        expected = f"{100 * values['rmse_m']:.3f}"
        row = next(line for line in text.splitlines() if re.match(re.escape(FILTER_LABELS[name]) + r" [-+0-9]", line))
        assert expected in row.split(), (name, row)
    assert "-3.4359" in text and "-1.6644" in text


def test_every_page_renders_and_none_is_blank(report, tmp_path):
    pdftoppm = shutil.which("pdftoppm")
    assert pdftoppm, "pdftoppm is missing: install Debian's poppler-utils"
    from matplotlib import image

    subprocess.run([pdftoppm, "-r", "40", "-png", str(report), str(tmp_path / "page")], check=True)
    pngs = sorted(tmp_path.glob("page-*.png"))
    assert len(pngs) == len(pypdf.PdfReader(str(report)).pages)
    for png in pngs:
        pixels = image.imread(png)[..., :3].mean(axis=2)
        assert pixels.std() > 0.02, png.name
    # A figure page has much more ink than a page of text alone.
    ink = [float((image.imread(p)[..., :3].mean(axis=2) < 0.9).mean()) for p in pngs]
    assert max(ink) > 3 * min(ink)


def test_fonts_are_embedded_truetype(report):
    reader = pypdf.PdfReader(str(report))
    fonts = {}
    for page in reader.pages:
        for font in page["/Resources"]["/Font"].values():
            font = font.get_object()
            fonts[font["/BaseFont"]] = font
    assert fonts
    for name, font in fonts.items():
        assert font["/Subtype"] in ("/TrueType", "/Type0"), name
        descriptor = font["/FontDescriptor"] if "/FontDescriptor" in font else \
            font["/DescendantFonts"][0].get_object()["/FontDescriptor"]
        assert "/FontFile2" in descriptor.get_object(), name


def test_same_inputs_and_seed_give_identical_bytes(report, log_csv, tmp_path):
    # (That the seed is used at all: the Table 1 test holds the report's figures to `ikf simulate --seed`.)
    again = make_report(tmp_path / "again.pdf", *report_log_args(log_csv))
    assert again.read_bytes() == report.read_bytes()


def test_default_output_is_ikf_report_pdf_in_the_current_folder(report_run):
    folder, run = report_run
    assert run.code == 0 and run.out.strip() == "ikf-report.pdf"
    assert sorted(p.name for p in folder.iterdir()) == ["ikf-report.pdf"]
    assert (folder / "ikf-report.pdf").read_bytes().startswith(b"%PDF")


def test_the_report_makes_no_file_outside_its_output(report_run):
    """Its FMUs are built and unpacked in a scratch folder that is gone when it ends (TMPDIR watched)."""
    _, run = report_run
    assert run.code == 0 and not run.seen, (run.err, run.seen)


def _bad(capsys, folder, *args):
    code, out, err = run_cli(["report", "--quick", "--quiet", "--seeds", "2", *args], capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1
    assert not [p for p in folder.iterdir() if p.suffix in (".pdf", ".tmp")], list(folder.iterdir())
    return err


def test_an_unreadable_log_is_one_clear_line_and_no_file(tmp_path, capsys):
    out = str(tmp_path / "r.pdf")
    err = _bad(capsys, tmp_path, "-o", out, "--log", str(tmp_path / "missing.csv"), "--time", "t",
               "--velocity", "v", "--voltage", "u")
    assert "missing.csv: no such file" in err


def test_a_log_without_the_named_column_lists_the_columns(tmp_path, log_csv, capsys):
    err = _bad(capsys, tmp_path, "-o", str(tmp_path / "r.pdf"), "--log", str(log_csv), "--time", "time",
               "--velocity", "v_odo", "--voltage", "ir_v")
    assert "no column 'time'" in err and "'t_s'" in err


@pytest.mark.parametrize("args, message", [
    (["--log", "x.csv", "--time", "t"], "--log needs --velocity, --voltage"),
    (["--time", "t"], "give the log with --log"),
])
def test_log_options_must_come_together(tmp_path, capsys, args, message):
    assert message in _bad(capsys, tmp_path, "-o", str(tmp_path / "r.pdf"), *args)


def test_a_table_that_does_not_match_the_sensor_is_refused(tmp_path, sensor, capsys):
    edges = np.linspace(2.6, 3.4, 5)  # above the branch's highest voltage
    misfit = NoiseTable(edges, 0.5 * (edges[:-1] + edges[1:]), np.full(4, 0.01), np.full(4, 100))
    model = tmp_path / "model.json"
    model.write_text(model_to_json(sensor, misfit))
    err = _bad(capsys, tmp_path, "-o", str(tmp_path / "r.pdf"), "--table", str(model))
    assert "model.json" in err and "does not match the sensor" in err


def test_a_table_file_that_is_not_json_is_refused(tmp_path, capsys):
    model = tmp_path / "model.json"
    model.write_text("{not json")
    assert "not valid JSON" in _bad(capsys, tmp_path, "-o", str(tmp_path / "r.pdf"), "--table", str(model))


def test_an_output_path_that_cannot_be_written_is_refused(tmp_path, capsys):
    assert "does not exist" in _bad(capsys, tmp_path, "-o", str(tmp_path / "no" / "r.pdf"))
    assert "is a folder" in _bad(capsys, tmp_path, "-o", str(tmp_path))


def test_a_malformed_source_date_epoch_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "yesterday")
    assert "SOURCE_DATE_EPOCH" in _bad(capsys, tmp_path, "-o", str(tmp_path / "r.pdf"))


def test_report_date_comes_from_source_date_epoch_or_the_inputs(tmp_path):
    f = tmp_path / "input.csv"
    f.write_text("x\n")
    date, source = report_date([f], environ={"SOURCE_DATE_EPOCH": EPOCH})
    assert int(date.timestamp()) == int(EPOCH) and source == "SOURCE_DATE_EPOCH"
    date, source = report_date([f], environ={})
    assert int(date.timestamp()) == int(f.stat().st_mtime) and "modification" in source


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_the_progress_bar_shows_only_on_a_terminal_and_not_when_quiet():
    piped = io.StringIO()
    bar = progress_for(3, quiet=False, stream=piped)
    bar("step")
    bar.close()
    assert piped.getvalue() == ""
    quiet = _Terminal()
    progress_for(3, quiet=True, stream=quiet)("step")
    assert quiet.getvalue() == ""
    terminal = _Terminal()
    bar = Progress(2, enabled=True, stream=terminal)
    bar("Monte Carlo study")
    bar.close()
    assert "Monte Carlo study" in terminal.getvalue() and re.search(r"\[\s*\] 0/2", terminal.getvalue())



def test_a_failing_cosimulation_fails_the_report_with_its_message(tmp_path, monkeypatch):
    """The co-simulation stage is never quietly left out: a refused FMU parameter fails it."""
    import dataclasses

    import ikf.cosim.setups as master

    real = master.paper_system

    def with_a_bad_estimator_parameter(*args, **kwargs):
        system = real(*args, **kwargs)
        fmus = tuple(f._replace(parameters={**f.parameters, "noise_mode": 7}) if f.name == "proposed"
                     else f for f in system.fmus)
        return dataclasses.replace(system, fmus=fmus)

    monkeypatch.setattr(master, "paper_system", with_a_bad_estimator_parameter)
    monkeypatch.setenv("SOURCE_DATE_EPOCH", EPOCH)
    out = tmp_path / "r.pdf"
    code = run_in_fork(_report_status, ["report", "--quick", "--quiet", "--seeds", "2", "-o", str(out)])
    status, err = code
    assert status == 2 and not out.exists()
    assert re.search(r"co-simulation section failed: .*proposed.*noise_mode", err), err
    assert len(err.strip().splitlines()) == 1


def _report_status(args):
    """``main(args)`` with its stderr captured: ``(status, stderr)``."""
    import contextlib

    stream = io.StringIO()
    with contextlib.redirect_stderr(stream):
        status = main(args)
    return status, stream.getvalue()


# -- section 10: several sensors in one filter ---------------------------------------------
def _flat(text: str) -> str:
    """``text`` with every run of whitespace one space (a paragraph's line breaks are spaces)."""
    return " ".join(text.split())


def _section_text(pages, index: int) -> str:
    """The pages of section ``index`` (from its heading to the next section's), joined."""
    start = next(i for i, p in enumerate(pages) if f"{SECTIONS[index]}\n" in p and "Contents" not in p)
    end = next(i for i, p in enumerate(pages) if i > start and f"{SECTIONS[index + 1]}\n" in p)
    return "\n".join(pages[start:end])


def _assert_filter_rows(rows, study):
    """Each filter's row of a fused study's table: RMSE, max error, paired difference, verdict."""
    from ikf.reports.fusion_pages import filter_label

    names = ["proposed", "conventional", "best_constant", "oracle", *(f"alone:{c.name}" for c in study.channels),
             "dead_reckoning"]
    assert set(names) == set(study.filters)
    for name in names:
        s = study.filters[name]
        cells = [with_interval(s.interval("rmse_m")), with_interval(s.interval("max_abs_error_m"))]
        if name == "proposed":
            cells.append("-")
        else:
            d = study.paired_difference("rmse_m", "proposed", name)
            cells.append(with_interval(d, sign=True))
            cells.append("lower (significant)" if d.high < 0 else "higher (significant)" if d.low > 0
                         else "not significantly different")
        assert _row(rows, filter_label(name)) == " ".join([filter_label(name), *cells]), name


@pytest.fixture(scope="module")
def fused_study():
    from ikf import api
    from ikf.reports.content import FUSED_RUNS

    return api.simulate_fused(runs=min(int(RUNS), FUSED_RUNS), seed=int(SEED))


def test_the_fused_section_equals_ikf_simulate_sensor_default(pages, fused_study):

    text = _section_text(pages, 9)
    study = fused_study
    assert f"{study.log.v_odo_mps.shape[1]} Monte Carlo runs" in text
    rows = _block(text, "The multi-sensor course: error = estimate - truth", "The fused proposed filter reaches")
    _assert_filter_rows(rows, study)
    # Per span: steps, each sensor's share of the information and its rejections (the same runs' counts).
    spans = study.estimates["proposed"].contributions()["spans"]
    lines = _block(text, "Which sensor is useful where", "The largest share per span")
    for span in spans:
        cells = [f"{100 * span['from_m']:.0f}-{100 * span['to_m']:.0f}", f"{span['steps']:,}"]
        for c in study.channels:
            s = span["sensors"][c.name]
            seen = s["used"] + s["rejected"]
            cells += ([f"{100 * s['information_share']:.1f}", f"{s['rejected']:,}",
                       f"({100 * s['rejected'] / seen:.0f}", "%)"] if seen else ["-", "-"])
        assert " ".join(cells) in lines, cells
    assert "Run 0 of the multi-sensor course" in text


def test_the_fused_gains_equal_span_gains_and_the_closed_form(pages, fused_study):
    from ikf.estimation import fusion

    text = _section_text(pages, 9)
    lines = _block(text, "Steady state per distance span", "Lags from the log alone")
    gains = fusion.span_gains(fused_study.channels, fused_study.q_m2)
    assert f"{fused_study.q_m2:.3e} m^2 per step" in _flat("\n".join(lines))
    names = [c.name for c in fused_study.channels]
    for g in gains:
        # the random walk's steady state in closed form: P- = (Q + sqrt(Q^2 + 4 Q R)) / 2, K = P- / (P- + R)
        q, r = fused_study.q_m2, 1.0 / sum(1.0 / v for v in g.r_m2.values() if np.isfinite(v))
        prior = 0.5 * (q + np.sqrt(q * q + 4 * q * r))
        gain = prior / (prior + r)
        assert g.gain == pytest.approx(gain, rel=1e-9)
        cells = [f"{100 * g.from_m:.0f}-{100 * g.to_m:.0f}", f"{100 * np.sqrt(r):.3f}",
                 f"{100 * np.sqrt(gain * r):.3f}", f"{gain:.4f}"]
        cells += [f"{g.sensor_gain[n]:.3g}" if n in g.sensor_gain else "-" for n in names]
        assert _row(lines, cells[0]) == " ".join(cells), cells


def test_the_lag_paragraph_equals_tune_and_replay_through_the_api(pages, fused_study):
    from ikf import api
    from ikf.estimation import fusion
    from ikf.estimation.tuning import tune_fused

    text = _flat(_section_text(pages, 9).split("Lags from the log alone", 1)[1])
    log = fused_study.log
    one = fusion.FusedLog(log.time_s, log.v_odo_mps[:, 0], {k: v[:, 0] for k, v in log.readings.items()},
                          log.x_ref_m[:, 0])
    sensors = [api.FusedSensor(c.name, c.name, api.SensorModel(c.sensor, c.table)) for c in fused_study.channels]
    default = api.replay_fused(one, sensors, search=False)  # `ikf run --sensor ...`: no lags, the default start
    plain = default.channels
    x0, p0, _ = fusion.fused_start(one, plain, fusion.prepare(one, plain))
    fit = tune_fused(one, plain, x0, p0, fit="lag")
    tuned = api.replay_fused(one, sensors, search=False, tuned=fit)
    true_lag = {name: lag for name, _, lag in fusion.DEFAULT_SENSOR_SET}
    assert f"finds a drive lag of {fit.drive_lag_s:.2f} s (simulated {fusion.course_scenario().lag_s:g} s)" in text
    assert f"the sonar's {fit.lag_s['sonar']:.2f} s (simulated {true_lag['sonar']:g} s)" in text
    assert (f"falls from {100 * default.filters['proposed'].metrics.rmse_m:.2f} cm with every lag 0 to "
            f"{100 * tuned.filters['proposed'].metrics.rmse_m:.2f} cm with the fitted lags") in text
    assert (f"conventional {100 * default.filters['conventional'].metrics.rmse_m:.2f} -> "
            f"{100 * tuned.filters['conventional'].metrics.rmse_m:.2f} cm") in text
    assert f"from {fit.default_neg_log_likelihood:.0f} to {fit.neg_log_likelihood:.0f}" in text


def test_the_tuned_fused_table_equals_ikf_simulate_sensor_default_tune(pages):
    from ikf import api
    from ikf.reports.content import FUSED_RUNS

    study = api.simulate_fused(runs=min(int(RUNS), FUSED_RUNS), seed=int(SEED), tuned=True)
    text = _section_text(pages, 9)
    assert f"a drive lag of {study.tuned.drive_lag_s:.2f} s" in _flat(text)
    rows = _block(text, "The multi-sensor course as a user runs it", "The fused proposed filter reaches")
    _assert_filter_rows(rows, study)
