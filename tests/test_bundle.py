"""What a Python FMU carries (ikf.cosim.bundle): the closure of the slave's imports, copied
under a private name with every ikf import rewritten, whatever the import's layout."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from ikf.core.errors import CosimError
from ikf.cosim.bundle import PRIVATE_PREFIX, module_closure, rewrite_imports, stage_bundle

SLAVE = textwrap.dedent('''\
    """A slave: 'from ikf.core import nothing' in a docstring stays as it is."""
    import math
    from ikf.core import kalman, errors
    import ikf.core.noise as noise_module
    from ikf.core.sensor import (
        SensorCurve,
    )
    from  ikf.core.checks  import check_scalar; from ikf.core.cart import \\
        cart_matrices
    FORMFEED
    # from ikf.models import rig  (a comment, not an import)
    TEXT = "import ikf.models"

    def run():
        from ikf.core.scenarios import PaperScenario
        return (kalman.step(0.0, 1.0, 0.5, 1.0, 0.1)[0], errors.IkfError.__name__, noise_module.__name__,
                SensorCurve.__name__, check_scalar("x", 2.0), cart_matrices(0.5)[1][0][0],
                PaperScenario().start_m, TEXT, math.pi)
''').replace("FORMFEED", "\f")


def test_the_closure_follows_every_import(tmp_path):
    script = tmp_path / "slave.py"
    script.write_text(SLAVE, encoding="utf-8")
    modules = module_closure(script)
    assert {"ikf.core.kalman", "ikf.core.errors", "ikf.core.noise", "ikf.core.sensor", "ikf.core.checks",
            "ikf.core.cart", "ikf.core.scenarios", "ikf.core.noise_table"} <= set(modules)
    assert all(m.startswith("ikf.core.") for m in modules)


def test_the_staged_copy_runs_without_ikf_and_says_the_same(tmp_path):
    script = tmp_path / "slave.py"
    script.write_text(SLAVE, encoding="utf-8")
    bundle = stage_bundle(script, tmp_path / "stage")
    assert bundle.name.startswith(PRIVATE_PREFIX) and bundle.package.is_dir()
    staged = bundle.script.read_text(encoding="utf-8")
    assert "'from ikf.core import nothing'" in staged and '"import ikf.models"' in staged
    assert "# from ikf.models import rig" in staged
    check = textwrap.dedent(f"""
        import sys
        sys.path[:0] = [{str(bundle.script.parent)!r}, {str(tmp_path)!r}]
        import importlib
        staged = importlib.import_module({bundle.script.stem!r}).run()
        assert not [m for m in sys.modules if m == "ikf" or m.startswith("ikf.")], sorted(sys.modules)
        import slave  # the original, through the real ikf
        original = slave.run()
        print(staged[:2] + staged[3:] == original[:2] + original[3:], staged[2])
    """)
    done = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    equal, noise_name = done.stdout.split()
    assert equal == "True" and noise_name == f"{bundle.name}.core.noise"


@pytest.mark.parametrize("line, message", [
    ("import ikf.core.kalman", r"line 1: 'import ikf.core.kalman' cannot be bundled"),
    ("from ikf.models import rig", r"line 1: imports ikf.models.rig, which an FMU cannot carry"),
    ("from .kalman import step", r"line 1: a module bundled into an FMU must use absolute imports"),
    ("from ikf.core import (", r"line 1: not valid Python"),
])
def test_what_cannot_be_bundled_is_a_build_error_naming_the_line(tmp_path, line, message):
    script = tmp_path / "slave.py"
    script.write_text(line + "\n", encoding="utf-8")
    with pytest.raises(CosimError, match=message):
        stage_bundle(script, tmp_path / "stage")


def test_rewriting_touches_only_module_names():
    source = "from ikf.core.kalman import step as ikf\nimport numpy as np, ikf.core.errors as e\nx = 'ikf.core'\n"
    assert rewrite_imports(source, "s.py", "_p") == (
        "from _p.core.kalman import step as ikf\nimport numpy as np, _p.core.errors as e\nx = 'ikf.core'\n")
