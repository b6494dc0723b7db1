"""quadmpc: build and validate the plant FMU, run scenarios, plot, compare and benchmark."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import tempfile
import traceback

from cosim.cli.common import Failure, UsageError

BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """One BLAS thread per quadmpc process (and the processes it starts), unless the user set
    one: the controller's products are small, and threads of 2 processes on 2 cores fight
    (QP build 0.035 s -> 0.3 s, 2 parallel runs 1.15x one instead of 1.9x). Only before numpy
    is loaded, i.e. from the command line; a program importing the library keeps its own."""
    if "numpy" in sys.modules:
        return
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")


COMMANDS = (
    "fmu",
    "run",
    "export",
    "plot",
    "compare",
    "sweep",
    "bench",
    "robustness",
)  # modules of cosim.cli, in --help order
CACHE_COMMANDS = ("run", "export", "sweep", "bench", "robustness")  # they build into QUADMPC_CACHE on first use


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error form: one line on stderr, exit 2 (the usage is in --help)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="quadmpc", description=__doc__)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:  # each command's module adds its own parser and handler
        importlib.import_module(f"cosim.cli.{name}").add_parser(sub)
    return p


def _internal_error(exc: Exception) -> int:
    """An exception no check foresaw: one line on stderr, the traceback in a log file, exit 1."""
    try:
        fd, log = tempfile.mkstemp(prefix="quadmpc-error-", suffix=".log")
        with os.fdopen(fd, "w") as f:
            f.write(traceback.format_exc())
        where = f"traceback in {log}"
    except OSError:
        where = "no traceback written"
    print(
        f"quadmpc: internal error: {type(exc).__name__}: {str(exc)[:200]} ({where}; please report it)", file=sys.stderr
    )
    return 1


def _quiet_broken_pipe() -> int:
    """The Python documentation's way out after EPIPE on stdout: point stdout at /dev/null so the
    flush at exit raises nothing, and exit 1 without a traceback."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 1


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 success, 1 a failed run or check (differ, problems; a run lost or stopped), 2
    unusable input, 3 `run`: every run completed but one with violations (cosim.cli.run.exit_status),
    130 / 143 interrupted by SIGINT / SIGTERM (results so far kept)."""
    from cosim.interrupts import SignalGuard

    one_blas_thread()
    import warnings

    warnings.formatwarning = lambda message, category, *args, **kwargs: f"quadmpc: warning: {message}\n"
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except BrokenPipeError:  # `quadmpc --help | head`
        return _quiet_broken_pipe()
    from controller.native import CacheError, usable_cache

    with SignalGuard() as guard:
        try:
            if args.command in CACHE_COMMANDS:
                usable_cache()  # an unusable QUADMPC_CACHE is said before any work, naming it
            return int(args.func(args) or 0)
        except UsageError as exc:
            print(f"quadmpc: error: {exc}", file=sys.stderr)
            return 2
        except CacheError as exc:
            print(f"quadmpc: error: {exc}", file=sys.stderr)
            return 2
        except BrokenPipeError:  # the reader of our output went away (`quadmpc ... | head`)
            return _quiet_broken_pipe()
        except Failure as exc:
            print(f"quadmpc: {exc}", file=sys.stderr)
            return 1
        except OSError as exc:  # a path the user gave that the system refuses (too long, no access, ...)
            if exc.filename is None:
                return _internal_error(exc)
            name = str(exc.filename)
            print(
                f"quadmpc: error: {name if len(name) <= 80 else name[:60] + '...'}: {exc.strerror or exc}",
                file=sys.stderr,
            )
            return 2
        except KeyboardInterrupt:
            print(f"quadmpc: interrupted{' (SIGTERM)' if guard.exit_status == 143 else ''}", file=sys.stderr)
            return guard.exit_status
        except Exception as exc:
            return _internal_error(exc)


def command() -> None:
    """The `quadmpc` program: main(), then exit without the interpreter's last garbage collection
    over every object loaded (30-110 ms of a 1.5 s run; what needs cleaning is closed by then)."""
    status = main()
    try:
        sys.stdout.flush()  # inside the guard: a reader gone at the last buffered line is EPIPE here
    except BrokenPipeError:
        status = _quiet_broken_pipe()
    import gc

    gc.freeze()
    sys.exit(status)


if __name__ == "__main__":
    command()
