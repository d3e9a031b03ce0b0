"""The ``ikf`` command line: argument parsing, messages and exit codes, no logic of its own."""
