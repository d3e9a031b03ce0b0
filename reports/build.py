"""One call from report inputs to the finished PDF's bytes: provenance, analyses, pages.

This is what ``ikf report`` runs; the command line only parses arguments, reads files
and writes the bytes it gets back (atomically).
"""

from __future__ import annotations

from importlib import resources

from ikf.estimation.fusion import DEFAULT_SENSOR_SET
from ikf.models.defaults import DATASHEET_FILE
from ikf.reports.content import CALIBRATION_STREAM, FUSED_RUNS, ROBOT_RUNS, STEPS, ReportInputs, build_content
from ikf.reports.progress import Progress
from ikf.reports.provenance import (Provenance, canonical_json_sha256, input_file, package_versions,
                                python_description, report_date)

#: Pages' progress steps: one per section and one for writing the file.
PAGE_STEPS = 12


def builtin_curve_path():
    """The datasheet points the built-in sensor is made from (an input of every default report)."""
    return resources.files("ikf.models").joinpath("data", DATASHEET_FILE)


def provenance(inputs: ReportInputs, command: str) -> Provenance:
    """What the report was made from: files with their SHA-256, seeds, software, date."""
    paths = []
    if inputs.table_path is None:
        path = builtin_curve_path()
        described = input_file("built-in sensor curve (datasheet points)", path)
        files = [described._replace(path=f"models/data/{DATASHEET_FILE} (package data)")]
        paths.append(path)
    else:
        files = [input_file("sensor model (--table)", inputs.table_path)]
        paths.append(inputs.table_path)
    if inputs.log is not None:
        files.append(input_file("recorded log (--log)", inputs.log.path))
        paths.append(inputs.log.path)
    date, date_source = report_date(paths)
    seeds = (
        ("Monte Carlo run i: odometry and IR noise",
         f"numpy SeedSequence({inputs.seed}, spawn_key=(i,)).spawn(2), i = 0..{inputs.runs - 1}"),
        ("section 5, noise level K, run i", f"the streams of Monte Carlo run i, i = 0..{inputs.runs - 1}; the IR "
                                            "noise's std times K"),
        ("section 6, robot run i: speed scale and IR noise, spikes, dropouts",
         f"numpy SeedSequence({inputs.seed}, spawn_key=(i,)).spawn(2), i = 0..{min(inputs.runs, ROBOT_RUNS) - 1}"),
        ("synthetic calibration samples", f"numpy SeedSequence([{inputs.seed}, {CALIBRATION_STREAM:#x}])"),
        ("co-simulation", f"run 0 of root seed {inputs.seed} (the same streams as Monte Carlo run 0)"),
        ("section 10, calibration sweep of sensor s",
         f"numpy default_rng([{inputs.seed}, s, 1]), s = 0..{len(DEFAULT_SENSOR_SET) - 1}"),
        ("section 10, course run i: speed scale; readings of sensor s",
         f"numpy default_rng([{inputs.seed}, i, 0]); default_rng([{inputs.seed}, i, 2 + s]), "
         f"i = 0..{min(inputs.runs, FUSED_RUNS) - 1}"),
    )
    digests = (("noise table (NoiseTable.to_dict)", canonical_json_sha256(inputs.table.to_dict())),
               ("sensor curve (SensorCurve.to_dict)", canonical_json_sha256(inputs.sensor.to_dict())))
    return Provenance(command, date, date_source, python_description(), package_versions(), seeds,
                      tuple(files), digests)


def make_report(inputs: ReportInputs, command: str, progress: Progress | None = None) -> bytes:
    """Run the whole study and lay it out: the PDF's bytes.

    Parameters
    ----------
    inputs : ReportInputs
    command : str
        The content-deciding command line, recorded in the provenance.
    progress : Progress, optional
        Told about each step (``len(STEPS) + PAGE_STEPS`` of them).
    """
    from ikf.reports.document import render

    tick = progress if progress is not None else (lambda label: None)
    content = build_content(inputs, provenance(inputs, command), tick)
    return render(content, tick)


#: Steps a :class:`Progress` for :func:`make_report` counts.
TOTAL_STEPS = len(STEPS) + PAGE_STEPS
