"""The estimator, sensor, odometry and rig FMUs run in a host Python without SciPy,
python-control, CasADi, matplotlib, Numba or pandas: each is loaded in a fresh interpreter where importing those
fails, and stepped through FMPy."""

import subprocess
import sys
import textwrap

import pytest

from fmu_helpers import built_fmus

BLOCKED = ("control", "casadi", "matplotlib", "numba", "scipy", "pandas")

SCRIPT = textwrap.dedent("""
    import sys
    for name in {blocked!r}:
        sys.modules[name] = None  # any import of it raises ImportError
    from fmpy import simulate_fmu
    result = simulate_fmu({path!r}, stop_time=0.05, output_interval=0.01, start_values={start!r})
    loaded = sorted(m for m in {blocked!r} if sys.modules.get(m) is not None)
    print(len(result), loaded)
    sys.stdout.flush()
    import os
    os._exit(0)  # no interpreter finalisation after a Python FMU ran (PythonFMU issue #228)
""")


@pytest.mark.parametrize("kind, start", [
    ("estimator", {"ir_voltage": 1.0, "v_odo": 0.05}),
    ("sensor", {"distance": 0.6}),
    ("odometry", {"v_true": 0.1}),
    ("rig", {"drive": 0.1}),
])
def test_fmu_needs_numpy_at_most(tmp_path_factory, kind, start):
    path = str(built_fmus(tmp_path_factory)[kind])
    from fmpy import read_model_description

    inputs = {v.name for v in read_model_description(path).modelVariables if v.causality == "input"}
    start = {k: v for k, v in start.items() if k in inputs}
    assert start, f"the {kind} FMU has none of the inputs {sorted(start)}; it has {sorted(inputs)}"
    done = subprocess.run([sys.executable, "-c", SCRIPT.format(blocked=BLOCKED, path=path, start=start)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split()[0] == "6" and done.stdout.strip().endswith("[]")
