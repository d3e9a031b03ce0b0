"""Entry point of the ``ikf`` command.

Each command group lives in its own module with a ``register(subparsers)`` function;
modules import their heavy dependencies inside their handlers, so ``ikf simulate`` does
not pay for CasADi or FMPy. Any :class:`~ikf.core.errors.IkfError` (and a file
the system refuses) becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys

from ikf.version import __version__
from ikf.core.errors import IkfError

#: Command modules, in the order their commands are listed by ``ikf --help``.
COMMAND_MODULES = ("ikf.cli.study", "ikf.cli.tune", "ikf.cli.gains", "ikf.cli.report", "ikf.cli.cosim",
                   "ikf.cli.example")

EXIT_USAGE = 2


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors, and negative numbers in any float notation as values."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # argparse takes "-1e-8" for an option; these are numbers (argparse's own hook).
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def _get_values(self, action, arg_strings):
        # argparse drops a value "--" (``--q=--``) and passes on an empty list as the value.
        if action.option_strings and action.nargs is None and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected a value, got '--'")
        return super()._get_values(action, arg_strings)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="ikf",
        description="Indirect Kalman filtering for a low-cost range sensor plus odometry: "
                    "the paper's study, sensor calibration, log replay, gain analysis, FMUs and reports.",
    )
    parser.add_argument("--version", action="version", version=f"ikf {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def one_line(message) -> str:
    """The message on one line: a name from the user's file may hold a line break."""
    return str(message).replace("\r", "\\r").replace("\n", "\\n")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # name the command whose options were mistyped, not the top level
        commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
        commands.get(args.command, parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    if getattr(args, "handler", None) is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return int(args.handler(args) or 0)
    except BrokenPipeError:  # e.g. `ikf simulate | head`: the reader left, nothing to report
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except IkfError as exc:
        print(f"ikf {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        where = exc.filename or ""
        print(f"ikf {args.command}: error: {one_line(f'{where}: {exc.strerror or exc}')}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"ikf {args.command}: interrupted", file=sys.stderr)
        return 130


def run() -> None:
    """The console entry point: :func:`main`, then exit with its status.

    A process that ran a Python FMU ends without finalising the interpreter: PythonFMU's
    embedded-interpreter library can corrupt the heap while the interpreter finalises
    after many FMU instances (PythonFMU issue #228, seen here as "corrupted double-linked
    list" at exit after correct results). Every output is written and flushed by then;
    the native FMUs planned for co-simulation remove the need for this.
    """
    status = main()
    if "pythonfmu" in sys.modules:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    sys.exit(status)


if __name__ == "__main__":
    run()
