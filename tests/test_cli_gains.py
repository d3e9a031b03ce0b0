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
