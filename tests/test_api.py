"""The Python API (``import ikf``): the README's script runs, and every entry point gives
what its command gives for the same inputs."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ikf
from ikf.cli.main import main
from ikf.io import write_columns
from ikf.models.rig import simulate as simulate_rig
from ikf.core.scenarios import PaperScenario

README = Path(__file__).resolve().parent.parent / "README.md"


def _python_block(section: str) -> str:
    text = README.read_text(encoding="utf-8").split(f"## {section}", 1)[1]
    return re.search(r"```python\n(.*?)```", text, re.S).group(1)


def test_the_readme_from_python_script_runs_and_plots(tmp_path):
    (tmp_path / "script.py").write_text(_python_block("From Python"), encoding="utf-8")
    done = subprocess.run([sys.executable, "script.py"], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    assert done.returncode == 0, done.stderr[-3000:]
    figure = tmp_path / "gains-and-study.png"
    assert figure.stat().st_size > 10_000 and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name in ("proposed", "conventional", "oracle", "best_constant"):
        assert re.search(rf"^{name}\s+\d+\.\d+$", done.stdout, re.M), done.stdout
    assert "gain_conventional" in done.stdout


def test_public_names_are_documented_and_importable():
    for name in ikf.__all__:
        assert getattr(ikf, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        ikf.nonsense  # noqa: B018
    assert issubclass(ikf.IkfError, Exception) and issubclass(ikf.ModelError, ValueError)


def test_simulate_equals_the_command(capsys):
    assert main(["simulate", "--seeds", "3", "--seed", "2", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert ikf.simulate(runs=3, seed=2).to_json() == printed


def test_gain_table_equals_the_command(capsys):
    assert main(["gains", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    table = ikf.gain_table().to_json()
    assert printed["bins"] == table["bins"]
    assert ikf.default_gain_q(ikf.load_model(), 0.01).q_m2 == printed["q"]


def test_replay_from_a_file_equals_the_command_and_to_pandas(tmp_path, capsys, rig):
    log = simulate_rig(PaperScenario(), rig, seed=4)
    path = tmp_path / "run.csv"
    write_columns(path, {"t": log.time_s, "v": log.v_odo_mps, "ir": log.voltage_v, "x": log.x_ref_m})
    assert main(["run", str(path), "--time", "t", "--velocity", "v", "--voltage", "ir", "--truth", "x",
                 "--json", "-o", str(tmp_path / "out.csv")]) == 0
    printed = json.loads(capsys.readouterr().out)
    result = ikf.replay(path, time="t", velocity="v", voltage="ir", truth="x")
    assert result.to_json() == printed
    frame = result.to_pandas()
    assert frame.index.name == "time_s" and len(frame) == log.n_steps
    written = np.genfromtxt(tmp_path / "out.csv", delimiter=",", names=True)
    np.testing.assert_array_equal(written["x_hat_proposed_m"], frame["x_hat_proposed_m"].to_numpy())
    with pytest.raises(ikf.InputTypeError, match="column names .* go with a file"):
        ikf.replay(log, time="t")


def test_calibrate_save_and_load_round_trip(tmp_path, sensor):
    rng = np.random.default_rng(7)
    distance = np.repeat(np.linspace(0.2, 1.45, 250), 12)
    voltage = sensor.voltage(distance) + rng.normal(0.0, 0.012, distance.size)
    found = ikf.calibrate({"distance": distance, "voltage": voltage})
    saved = ikf.save_model(tmp_path / "m.json", found)
    model = ikf.load_model(saved)
    np.testing.assert_array_equal(model.table.std_v, found.table.std_v)
    assert model.path == str(saved)
    frame = found.to_pandas()
    assert list(frame["count"]) == list(found.table.count)
    with pytest.raises(ikf.InputTypeError, match="name both columns"):
        ikf.calibrate(tmp_path / "m.json")
    with pytest.raises(ikf.InputTypeError, match="model must be a SensorModel"):
        ikf.simulate(42)


def test_a_linear_rangers_model_runs_through_the_filters(tmp_path):
    """An ultrasonic ranger (reading rising with distance) calibrates and filters like an IR sensor."""
    from ikf.models.sweeps import sweep

    sw = sweep("ultrasonic", np.random.default_rng(3))
    found = ikf.calibrate({"distance": sw.distance_m, "voltage": sw.reading})
    assert found.sensor.rising and found.sensor.form == "linear"
    path = ikf.save_model(tmp_path / "sonar.json", found)
    figures = ikf.simulate(path, runs=3, seed=1).to_json()["filters"]
    assert figures["proposed"]["rmse_m"] < figures["dead_reckoning"]["rmse_m"]
    assert figures["proposed"]["rmse_m"] <= 1.05 * figures["oracle"]["rmse_m"]
