"""``python -m ikf``: the ``ikf`` command."""

from ikf.cli.main import run

run()
