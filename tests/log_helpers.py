"""Logs written as a rig's logger writes them, and the command line run in-process on them
(`tests/test_run_real_logs.py`, `tests/test_tune_real_logs.py`)."""

from __future__ import annotations

import numpy as np

from ikf.cli.main import main


def run_cli(capsys, *args):
    """``ikf ARGS`` in-process: ``(exit status, stdout, stderr)``."""
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *patterns):
    """A refusal: exit status 2, one line on stderr, no traceback, every pattern in it."""
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    for pattern in patterns:
        assert pattern in err, err


def write_log(path, log, velocity=None, empty_column=False, time=None, truth=None, units_row=None):
    """The log as a logger writes it: t, v_odo, ir_v, x_enc (and an empty sensor column, ir2).

    ``velocity``, ``time``, ``truth``: columns written instead of the log's; ``units_row``: a
    row of units under the header (e.g. ``"s,m/s,V,cm"``).
    """
    velocity = log.v_odo_mps if velocity is None else velocity
    time = log.time_s if time is None else time
    truth = log.x_ref_m if truth is None else truth
    lines = ["t,v_odo,ir_v,x_enc" + (",ir2" if empty_column else "")]
    if units_row is not None:
        lines.append(units_row + ("," if empty_column else ""))
    for t, v, ir, x in zip(time, velocity, log.voltage_v, truth):
        reading = "" if np.isnan(ir) else repr(float(ir))
        lines.append(f"{float(t)!r},{float(v)!r},{reading},{float(x)!r}" + ("," if empty_column else ""))
    path.write_text("\n".join(lines) + "\n")
    return path
