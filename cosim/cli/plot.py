"""`quadmpc plot`: redraw the figures of a result directory."""

from __future__ import annotations

from pathlib import Path

from cosim.cli.common import UsageError


def _cmd_plot(args) -> int:
    from cosim.figures import plot_results
    from cosim.results import ResultFileError

    out = Path(args.dir)
    if not out.is_dir():
        raise UsageError(f"{out}: no such result directory")
    try:
        files = plot_results(out)
    except (FileNotFoundError, ResultFileError) as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"{out}: cannot write the figures ({exc.strerror or exc})") from None
    print("wrote " + ", ".join(str(f) for f in files))
    return 0


def add_parser(sub) -> None:
    pl = sub.add_parser(
        "plot",
        help="redraw the figures of a result directory",
        description="Redraw Figs. 2a, 2b, 3, 4 and 5 from the CSV files in DIR; exit 2 if DIR "
        "holds no readable result CSV or cannot take the figures.",
    )
    pl.add_argument("dir", help="a directory written by quadmpc run")
    pl.set_defaults(func=_cmd_plot)
