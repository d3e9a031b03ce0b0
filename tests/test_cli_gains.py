"""``ikf gains``: the table, its JSON and CSV, and one-line errors with exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from ikf.estimation.steady_state import gain_table
from ikf.estimation.study import default_q
from ikf.cli.main import main
from ikf.io import model_to_json
from ikf.core.noise_table import NoiseTable
from ikf.models.rig import RigParams
from ikf.core.scenarios import PaperScenario

REQUIRED = ("v_low", "v_high", "sigma_v", "r", "p_prior", "p_post", "gain", "pole", "tau_steps",
            "settle_steps_1pct", "dgain_dr", "dgain_dq")


def _json(capsys, *argv):
    assert main(["gains", "--json", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_json_is_the_api_with_the_study_default_q(capsys, sensor, table):
    doc = _json(capsys)
    q = default_q(RigParams(sensor, table), PaperScenario())
    assert doc["model"] == "random-walk" and doc["q"] == pytest.approx(q, rel=1e-15) and doc["dt"] == 0.01
    api = gain_table(sensor, table, q).to_json()
    assert len(doc["bins"]) == table.n_bins
    for got, want in zip(doc["bins"], api["bins"]):
        for key in REQUIRED:
            assert got[key] == pytest.approx(want[key], rel=1e-12)
        assert got["v_low"] < got["v_high"]


def test_drift_json_has_position_components_and_matrices(capsys):
    doc = _json(capsys, "--model", "drift", "--q", "4e-8", "--q-bias", "2e-8", "--dt", "0.02")
    assert (doc["model"], doc["q"], doc["q_bias"], doc["dt"]) == ("drift", 4e-8, 2e-8, 0.02)
    for b in doc["bins"]:
        assert b["gain"] == b["gain_vector"][0] and len(b["gain_vector"]) == 2
        assert b["p_prior"] == b["p_prior_matrix"][0][0] and np.shape(b["p_post_matrix"]) == (2, 2)
        assert len(b["poles"]) == 2


def test_terminal_table_and_csv(tmp_path, capsys, sensor, table):
    out = tmp_path / "gains.csv"
    assert main(["gains", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "tau steps / s" in text and "Switching transients" in text and f"wrote {out}" in text
    header, *rows = out.read_text().splitlines()
    names = header.split(",")
    assert len(rows) == table.n_bins and "gain" in names and "settle_steps_1pct" in names
    data = np.array([[float(x) for x in row.split(",")] for row in rows])
    q = default_q(RigParams(sensor, table), PaperScenario())
    np.testing.assert_allclose(data[:, names.index("gain")], gain_table(sensor, table, q).column("gain"), rtol=1e-15)


def _error(capsys, *argv):
    assert main(["gains", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ikf gains: error: ")
    return err


@pytest.mark.parametrize("q", ["0", "-1e-8", "nan"])
def test_bad_q(capsys, q):
    assert "Q must be finite and > 0 m^2" in _error(capsys, f"--q={q}")


def test_bad_r(capsys):
    assert "conventional filter's R must be finite and > 0 m^2" in _error(capsys, "--r=0")


def test_unstabilisable_drift(capsys):
    assert "not stabilisable" in _error(capsys, "--model", "drift", "--q-bias", "0")


@pytest.mark.parametrize("model", ["random-walk", "drift"])
@pytest.mark.parametrize("dt", ["0", "-0.01", "nan", "inf"])
@pytest.mark.parametrize("q", [[], ["--q", "4e-8"]])
def test_bad_dt_has_one_message(capsys, dt, model, q):
    """Zero, negative and non-finite dt: the same message naming dt (also for the drift
    model, which dt = 0 would make undetectable), with the default Q or a given one."""
    want = f"ikf gains: error: dt must be finite and > 0 s, got {float(dt)!r}\n"
    assert _error(capsys, f"--dt={dt}", "--model", model, *q) == want


def test_table_with_an_empty_bin(tmp_path, capsys, sensor, table):
    count = table.count.copy()
    count[0] = 0
    path = tmp_path / "holed.json"
    path.write_text(model_to_json(sensor, NoiseTable(table.edges_v, table.mean_v, table.std_v, count)))
    assert "bin 0 (0.560-0.748 V) of the noise table has no samples" in _error(capsys, "--table", str(path))


def test_the_installed_command(tmp_path):
    """The real entry point, as a user runs it (no CasADi traceback on bad input either)."""
    ok = subprocess.run([sys.executable, "-m", "ikf.cli.main", "gains", "--json", "--model", "drift"],
                        capture_output=True, text=True)
    assert ok.returncode == 0 and json.loads(ok.stdout)["model"] == "drift"
    bad = subprocess.run([sys.executable, "-m", "ikf.cli.main", "gains", "--q", "0"], capture_output=True, text=True)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and bad.stderr.count("\n") == 1


def test_q_bias_needs_the_drift_model(capsys):
    err = _error(capsys, "--q-bias", "1e-8")
    assert err == "ikf gains: error: --q-bias 1e-08 is a parameter of the drift model; add --model drift\n"


# -- extreme parameters (issue 13, item 4): bounded work, one-line reasons ----------------
def _default_r() -> tuple[str, str]:
    """The pooled and bin 0's R of the built-in model, as the messages print them."""
    from ikf.core.noise import bin_r, pooled_r
    from ikf.models.defaults import default_noise_table, default_sensor

    sensor, table = default_sensor(), default_noise_table()
    return f"{pooled_r(sensor, table):.4g}", f"{bin_r(sensor, table)[0]:.4g}"


POOLED, BIN0 = _default_r()


@pytest.mark.parametrize("argv, reason", [
    # too slow a filter: once 31 PiB, 9.75 GiB and 1.6 TiB of switching transients
    (["--q", "1e-30"], f"the process noise is too small against the measurement noise (R = {POOLED} m^2, "
                       "Q = 1e-30 m^2): the filter would take "),
    (["--dt", "1e-9"], f"bin 0: the process noise is too small against the measurement noise (R = {BIN0} m^2, "
                       "Q = 4.003e-22 m^2): the filter would take "),
    # too fast a filter: once "math domain error" and LinAlgError
    (["--q", "1e30"], "the conventional filter: the process noise is too large against the measurement noise"),
    (["--dt", "1e9"], f"the process noise is too large against the measurement noise (R = {POOLED} m^2, "
                      "Q = 4.003e+14 m^2)"),
    # once LinAlgError: magnitudes whose products leave double precision
    (["--q", "1e308"], "Q = 1e+308 m^2 is out of range: the gain analysis takes variances and sampling times "
                       "between 1e-150 and 1e+150 (SI units), so that their products stay within double precision"),
    (["--r", "1e300"], "the conventional filter's R = 1e+300 m^2 is out of range: the gain analysis takes "
                       "variances and sampling times between 1e-150 and 1e+150"),
    # once blamed a bias mode "driven by no process noise"
    (["--model", "drift", "--q", "1e30"], "the conventional filter: the process noise is too large against the "
                                          f"measurement noise (R = {POOLED} m^2, Q = 1e+30 m^2, Q_b = 1e-08"),
    (["--model", "drift", "--q-bias", "1e-300"], "Q_b = 1e-300 (m/s)^2 is out of range"),
    (["--model", "drift", "--dt", "1e-12"], "too small against the measurement noise"),
    (["--dt", "1e-300"], "dt = 1e-300 s is out of range: the odometry model's error growth per step, the default "
                         "Q, comes out as 0.0 m^2"),
])
def test_parameters_out_of_range(capsys, argv, reason):
    err = _error(capsys, *argv)
    assert reason in err and "stabilisable" not in err


def test_out_of_range_with_the_default_q_says_where_q_came_from(capsys):
    err = _error(capsys, "--dt", "1e9")
    assert err.endswith("(Q = 4.003e+14 m^2 is the odometry model's error growth per step of dt = 1e+09 s "
                        "(set it with --q))\n")
    err = _error(capsys, "--model", "drift", "--dt", "1e-12")
    assert "(set it with --q); Q_b is the default 1e-6 (m/s)^2/s * dt (set it with --q-bias))" in err
    assert "set it with" not in _error(capsys, "--q", "1e30")


@pytest.mark.parametrize("argv", [["--q", "1e-16"], ["--model", "drift", "--q", "1e-30"],
                                  ["--model", "drift", "--dt", "1e-9"]])
def test_slow_filters_inside_the_range_are_computed_in_closed_form(capsys, argv):
    """Once allocations of GiB (switching transients by iteration); now closed forms,
    whatever the step counts."""
    doc = _json(capsys, *argv)
    assert len(doc["bins"]) == 10 and all(0 < b["pole"] < 1 for b in doc["bins"])
    assert main(["gains", *argv]) == 0
    out = capsys.readouterr().out
    assert "Switching transients" in out


def test_extreme_values_through_the_installed_command():
    """No traceback and one line on stderr through the real entry point."""
    for argv in (["--q", "1e-30"], ["--q", "1e308"], ["--r", "1e300"], ["--model", "drift", "--q", "1e30"]):
        run = subprocess.run([sys.executable, "-m", "ikf.cli.main", "gains", *argv], capture_output=True, text=True)
        assert run.returncode == 2 and "Traceback" not in run.stderr and run.stderr.count("\n") == 1, argv


def test_bias_is_run_and_tunes_name_for_the_drift_model(capsys):
    """``ikf run --model bias`` is the drift model's filter: ``ikf gains --model bias`` analyses it."""
    argv = ("--q", "4e-8", "--q-bias", "2e-8", "--dt", "0.02")
    drift, bias = _json(capsys, "--model", "drift", *argv), _json(capsys, "--model", "bias", *argv)
    assert bias == drift and bias["model"] == "drift"


def test_scale_model_is_refused_with_the_reason(capsys):
    err = _error(capsys, "--model", "scale")
    assert "steady state changes with the velocity" in err and "--model bias" in err
