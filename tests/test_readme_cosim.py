"""The README's co-simulation example runs, as a user runs it: `ikf cosim` in a fresh
interpreter (where a Python FMU's bundled packages must not shadow the installed ones)."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

from fmu_helpers import built_fmus

README = Path(__file__).resolve().parent.parent / "README.md"


def test_the_readme_system_file_runs_in_a_fresh_process(tmp_path_factory, tmp_path):
    system = re.search(r"```toml\n(.*?)```", README.read_text(), re.S).group(1)
    (tmp_path / "system.toml").write_text(system)
    fmus = built_fmus(tmp_path_factory)
    for name in re.findall(r'path = "(\w+)\.fmu"', system):
        shutil.copy(fmus[name], tmp_path / f"{name}.fmu")
    done = subprocess.run([sys.executable, "-m", "ikf", "cosim", "system.toml", "--json",
                           "-o", "out.csv"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    metrics = json.loads(done.stdout)["filters"]["proposed"]
    assert 0 < metrics["rmse_m"] < 0.01  # within a centimetre on the paper's scenario
    assert (tmp_path / "out.csv").read_text().startswith("time_s,")
