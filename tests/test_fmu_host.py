"""An ikf FMU in somebody else's Python: a host whose ``sys.path`` holds its own packages
named ``ikf``, ``models`` and ``estimation`` runs every Python FMU correctly, and the FMU
never touches the host's packages (it carries its code under a private name)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from fmu_helpers import built_fmus

HOST = textwrap.dedent("""
    import os, sys
    import ikf, models, estimation  # the host's own packages
    assert ikf.HOST and models.HOST and estimation.HOST
    from fmpy import simulate_fmu
    result = simulate_fmu({path!r}, stop_time=0.05, output_interval=0.01, start_values={start!r})
    mine = [name for name in ("ikf", "models", "estimation") if not getattr(sys.modules[name], "HOST", False)]
    foreign = sorted(m for m in sys.modules if m.split(".")[0] in ("ikf", "models", "estimation") and "." in m)
    print(len(result), {output!r}, float(result[{output!r}][-1]), mine, foreign)
    sys.stdout.flush()
    os._exit(0)  # no interpreter finalisation after a Python FMU ran (PythonFMU issue #228)
""")


@pytest.fixture(scope="module")
def host_path(tmp_path_factory):
    folder = tmp_path_factory.mktemp("host")
    for name in ("ikf", "models", "estimation"):
        (folder / name).mkdir()
        # Anything the FMU imported from here would fail: only the flag exists.
        (folder / name / "__init__.py").write_text("HOST = True\n")
        (folder / name / "core.py").write_text("raise ImportError('the host package was imported by an FMU')\n")
    return folder


@pytest.mark.parametrize("kind, start, output", [
    ("estimator", {"ir_voltage": 1.0, "v_odo": 0.05}, "x_hat"),
    ("sensor", {"distance": 0.6}, "voltage"),
    ("odometry", {"v_true": 0.1}, "v_odo"),
    ("rig", {}, "x"),
])
def test_every_python_fmu_runs_beside_the_hosts_own_ikf_models_and_estimation(
        tmp_path_factory, host_path, kind, start, output):
    path = str(built_fmus(tmp_path_factory)[kind])
    script = HOST.format(path=path, start=start, output=output)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                          cwd=host_path, env={"PYTHONPATH": str(host_path), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr[-2000:]
    steps, name, last, rest = done.stdout.split(" ", 3)
    mine, foreign = rest.strip().split("] [")
    mine, foreign = mine + "]", "[" + foreign
    assert int(steps) == 6 and name == output
    assert float(last) == float(last)  # a number, not NaN
    assert mine.strip() + " " + foreign.strip() == "[] []", done.stdout
