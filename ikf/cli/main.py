"""Entry point of the ``ikf`` command.

Each command group lives in its own module with a ``register(subparsers)`` function;
modules import their heavy dependencies inside their handlers, so ``ikf simulate`` does
not pay for CasADi, FMPy or matplotlib. Any :class:`~ikf.errors.IkfError` (and a file
the system refuses) becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from ikf import __version__
from ikf.errors import IkfError

#: Command modules, in the order their commands are listed by ``ikf --help``.
COMMAND_MODULES = ("ikf.cli.study", "ikf.cli.gains", "ikf.cli.report", "ikf.cli.cosim")

EXIT_USAGE = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ikf",
        description="Indirect Kalman filtering for a low-cost range sensor plus odometry: "
                    "the paper's study, sensor calibration, log replay, gain analysis, FMUs and reports.",
    )
    parser.add_argument("--version", action="version", version=f"ikf {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "handler", None) is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return int(args.handler(args) or 0)
    except BrokenPipeError:  # e.g. `ikf simulate | head`: the reader left, nothing to report
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except IkfError as exc:
        print(f"ikf {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"ikf {args.command}: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"ikf {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
