"""The `quadmpc` command: main.py wires the parser; one module per command (fmu, run, export, plot,
compare, sweep, bench, robustness), common.py what they share."""

from cosim.cli.main import build_parser, command, main, one_blas_thread

__all__ = ["build_parser", "command", "main", "one_blas_thread"]
