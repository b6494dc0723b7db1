"""`quadmpc sweep`: every point of a sweep file on a local pool or a Dask cluster, into one table."""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from pathlib import Path

from cosim.cli.common import UsageError, fmu_file, writable_dir
from cosim.results import VERDICTS

DEFAULT_POINT_TIMEOUT = 600.0  # s: a sweep point that runs longer is cut (a 60 s paper run takes about 1 s)


def _cmd_sweep(args) -> int:
    from cosim.sweep.file import SweepError, load_sweep
    from cosim.sweep.lock import OutBusy, OutLock
    from cosim.sweep.table import STATUS
    from cosim.sweep.tasks import MAX_TIMEOUT

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be at least 1")
    if args.timeout is not None and not 0 < args.timeout <= MAX_TIMEOUT:
        raise UsageError(f"--timeout {args.timeout:g}: allowed (0, {MAX_TIMEOUT:g}] s")
    if args.dask_wait is not None and not 0 <= args.dask_wait <= MAX_TIMEOUT:
        raise UsageError(f"--dask-wait {args.dask_wait:g}: allowed [0, {MAX_TIMEOUT:g}] s")
    retry = tuple(s.strip() for s in args.retry.split(",")) if args.retry else ()
    for s in retry:
        if s not in STATUS or s == "completed":
            raise UsageError(f"--retry {s!r}: allowed {', '.join(x for x in STATUS if x != 'completed')}")
    if args.dask and args.dask != "local" and ":" not in args.dask:
        raise UsageError(f"--dask {args.dask!r}: give 'local' or a scheduler address such as tcp://10.0.0.5:8786")
    if args.dask_wait is not None and not args.dask:
        raise UsageError("--dask-wait: goes with --dask (the local pool's workers need no wait)")
    try:
        sw = load_sweep(args.file)
    except SweepError as exc:
        raise UsageError(str(exc)) from None
    fmu_path = fmu_file(args.fmu)  # built or checked once, here: workers get its path
    out = writable_dir(Path(args.out) if args.out else Path("out") / "sweeps" / sw.name, "--out")
    try:
        lock = OutLock(out).__enter__()  # before anything in OUT is read or written
    except OutBusy as exc:
        raise UsageError(f"--out {exc}") from None
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    try:
        return _sweep(args, sw, fmu_path, out, retry)
    finally:
        lock.__exit__(None, None, None)


def _resume_command(args, out: Path) -> str:
    """The command line that resumes this sweep (the same options, the same --out)."""
    import shlex

    again = ["quadmpc", "sweep", args.file, "--out", str(out)]
    for flag, val in (
        ("--workers", args.workers),
        ("--dask", args.dask),
        ("--timeout", args.timeout),
        ("--dask-wait", args.dask_wait),
        ("--fmu", args.fmu),
        ("--retry", args.retry),
    ):
        again += [flag, f"{val:g}" if isinstance(val, float) else str(val)] if val is not None else []
    return shlex.join(again + (["--keep-runs"] if args.keep_runs else []))


def _sweep(args, sw, fmu_path: Path, out: Path, retry: tuple[str, ...]) -> int:
    """The sweep itself, with OUT locked by this process."""
    from cosim.interrupts import EXIT_STATUS, received
    from cosim.sweep import Progress, check_same_plant, run_many, write_plan
    from cosim.sweep.table import TableError, check_table, finished_ids, read_rows
    from cosim.sweep.tasks import SweepStopped

    table = out / "sweep.csv"
    workers = args.workers or (2 if args.dask == "local" else min(os.cpu_count() or 1, len(sw.points)))
    timeout = args.timeout or sw.timeout or DEFAULT_POINT_TIMEOUT
    try:
        check_table(table, sw.axis_keys)
        check_same_plant(out, fmu_path)
        already = len(finished_ids(table, retry) & {p.id for p in sw.points})
    except (TableError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    write_plan(sw, out, fmu_path)
    quiet = args.quiet or not sys.stderr.isatty()
    bar = Progress(len(sw.points), not quiet, already)
    mine = {p.id for p in sw.points}

    def in_table() -> list[dict]:
        try:
            _, rows = read_rows(table) if table.is_file() else ([], [])
        except TableError:
            return []
        return [r for r in rows if r["id"] in mine]

    try:
        with _logs_off_the_bar(bar, bool(args.dask)):
            stats = run_many(
                sw.points,
                fmu_path,
                out,
                sw.axis_keys,
                workers=workers,
                dask=args.dask,
                timeout=timeout,
                keep_runs=args.keep_runs,
                progress=bar,
                retry=retry,
                dask_wait=args.dask_wait,
                log=None if args.quiet else bar.note,
            )
    except TableError as exc:
        raise UsageError(str(exc)) from None
    except SweepStopped as exc:
        bar.close()
        print(
            f"quadmpc sweep: {exc}; {len(in_table())} of {len(sw.points)} points are in {table}; "
            f"resume with: {_resume_command(args, out)}",
            file=sys.stderr,
        )
        return 1
    except RuntimeError as exc:
        bar.close()
        print(f"quadmpc sweep: {exc}", file=sys.stderr)
        return 2
    finally:
        bar.close()
    if stats.skipped and not args.quiet:
        print(f"skipped {stats.skipped} of {stats.total} points already in {table}")
    rows = in_table()
    by = {}
    for r in rows:
        by[r["status"]] = by.get(r["status"], 0) + 1
    if stats.interrupted:
        print(
            f"quadmpc sweep: interrupted: {len(rows)} of {stats.total} points are in {table}; "
            f"resume with: {_resume_command(args, out)}",
            file=sys.stderr,
        )
        return EXIT_STATUS.get(received(), 130)
    figs = []
    if not args.no_figures and rows:
        from cosim.sweep.figures import plot_sweep

        figs = plot_sweep(out)
    print(
        f"{sw.name}: {len(rows)} of {stats.total} points in {table} ("
        + ", ".join(f"{v} {k}" for k, v in sorted(by.items()))
        + ")"
    )
    verdicts = {}
    for r in rows:
        if r.get("verdict"):
            verdicts[r["verdict"]] = verdicts.get(r["verdict"], 0) + 1
    if verdicts:
        print("verdicts: " + ", ".join(f"{verdicts[v]} {v}" for v in VERDICTS if v in verdicts))
    for r in rows:
        if r["status"] != "completed":
            reason = r["stop_reason"].removeprefix(f"{r['status']}: ")  # "timeout: still running ..." once
            print(f"  point {r['index']} ({r['id']}): {r['status']}: {reason}")
    if figs:
        print("figures: " + ", ".join(str(f) for f in figs))
    return 0 if by.get("completed", 0) == len(rows) == stats.total else 1


@contextmanager
def _logs_off_the_bar(bar, dask: bool):
    """Dask's log lines (a worker lost, a reconnect) each on a line of their own, never on the
    progress bar's: its stderr handlers write through a stream that first ends the bar's line."""
    if not (bar.enabled and dask):
        yield
        return
    import logging

    try:
        import distributed  # noqa: F401  (configures its loggers' handlers on import)
    except ImportError:
        yield
        return

    class _OffTheBar:
        def write(self, text: str) -> int:
            bar.end_line()
            return sys.stderr.write(text)

        def flush(self) -> None:
            sys.stderr.flush()

    swapped = []
    for name in ("distributed", "dask", ""):
        for h in logging.getLogger(name).handlers:
            if isinstance(h, logging.StreamHandler) and h.stream in (sys.stderr, sys.__stderr__):
                swapped.append((h, h.setStream(_OffTheBar())))
    try:
        yield
    finally:
        for h, stream in swapped:
            h.setStream(stream)


def add_parser(sub) -> None:
    sw = sub.add_parser(
        "sweep",
        help="run a parameter study: many scenario variants in parallel",
        description="Run every point of a sweep file (a base scenario and axes over any scenario "
        "key) on a local process pool or a Dask cluster. Each finished point is appended "
        "to OUT/sweep.csv at once; rerunning the same command skips finished points. "
        "Exit status: 0 all points completed, 1 some did not (or the sweep "
        "stopped: the Dask scheduler lost, no worker, the disk full; the resume command "
        "is printed), 2 bad input, 130 / 143 interrupted (the table keeps every "
        "finished point).",
    )
    sw.add_argument("file", help="sweep file (.toml) or a packaged example name (e.g. mass_wind)")
    sw.add_argument(
        "--workers", "-j", type=int, help="worker processes (default: the number of cores; with --dask local: 2)"
    )
    sw.add_argument(
        "--dask",
        metavar="ADDRESS|local",
        help="run on a Dask cluster: 'local' starts a LocalCluster "
        "on 127.0.0.1, an address (tcp://host:8786) joins a running scheduler (extra 'dask')",
    )
    sw.add_argument("--out", help="result directory (default: out/sweeps/<sweep name>)")
    sw.add_argument(
        "--keep-runs", action="store_true", help="also write each point's CSV and summary.json under OUT/runs/<id>/"
    )
    sw.add_argument(
        "--timeout",
        type=float,
        metavar="S",
        help="seconds per point before it is cut, at most 1e6 "
        f"(default: the sweep file's sweep.timeout, else {DEFAULT_POINT_TIMEOUT:g})",
    )
    sw.add_argument(
        "--dask-wait",
        type=float,
        metavar="S",
        help="with --dask: seconds to wait for a Dask worker "
        "when the scheduler has none, at the start or after all left, before the sweep ends with the "
        "command that resumes it (default 60)",
    )
    sw.add_argument(
        "--retry",
        metavar="STATUS,...",
        help="fly again the points whose last row has one of these "
        "statuses (timeout, error, stopped; crashed points are always tried again)",
    )
    sw.add_argument("--fmu", help="plant FMU to use (default: the cached build of fmu_src/)")
    sw.add_argument("--no-figures", action="store_true", help="write the table only")
    sw.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    sw.set_defaults(func=_cmd_sweep)
