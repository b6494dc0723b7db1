"""`quadmpc sweep`: every point of a sweep file on a local pool or a Dask cluster, into one table."""
from __future__ import annotations

import os
import sys
from pathlib import Path

from cosim.cli.common import UsageError, fmu_file, writable_dir
from cosim.results import VERDICTS

DEFAULT_POINT_TIMEOUT = 600.0  # s: a sweep point that runs longer is cut (a 60 s paper run takes about 1 s)


def _cmd_sweep(args) -> int:
    import shlex

    from cosim.interrupts import EXIT_STATUS, received
    from cosim.sweep import Progress, check_same_plant, run_many, write_plan
    from cosim.sweep.file import SweepError, load_sweep
    from cosim.sweep.table import TableError, check_table, finished_ids, read_rows

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be at least 1")
    if args.timeout is not None and not args.timeout > 0:
        raise UsageError(f"--timeout {args.timeout}: must be > 0 s")
    from cosim.sweep.table import STATUS

    retry = tuple(s.strip() for s in args.retry.split(",")) if args.retry else ()
    for s in retry:
        if s not in STATUS or s == "completed":
            raise UsageError(f"--retry {s!r}: allowed {', '.join(x for x in STATUS if x != 'completed')}")
    try:
        sw = load_sweep(args.file)
    except SweepError as exc:
        raise UsageError(str(exc)) from None
    if args.dask and args.dask != "local" and ":" not in args.dask:
        raise UsageError(f"--dask {args.dask!r}: give 'local' or a scheduler address such as tcp://10.0.0.5:8786")
    workers = args.workers or (2 if args.dask == "local" else min(os.cpu_count() or 1, len(sw.points)))
    fmu_path = fmu_file(args.fmu)   # built or checked once, here: workers get its path
    out = writable_dir(Path(args.out) if args.out else Path("out") / "sweeps" / sw.name, "--out")
    table = out / "sweep.csv"
    timeout = args.timeout or sw.timeout or DEFAULT_POINT_TIMEOUT
    try:
        check_table(table, sw.axis_keys)
        check_same_plant(out, fmu_path)
    except (TableError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    write_plan(sw, out, fmu_path)
    quiet = args.quiet or not sys.stderr.isatty()
    try:
        already = len(finished_ids(table, retry) & {p.id for p in sw.points})
        bar = Progress(len(sw.points), not quiet, already)
        stats = run_many(sw.points, fmu_path, out, sw.axis_keys, workers=workers, dask=args.dask, timeout=timeout,
                         keep_runs=args.keep_runs, progress=bar, retry=retry)
        bar.close()
    except TableError as exc:
        raise UsageError(str(exc)) from None
    except RuntimeError as exc:
        print(f"quadmpc sweep: {exc}", file=sys.stderr)
        return 2
    if stats.skipped and not args.quiet:
        print(f"skipped {stats.skipped} of {stats.total} points already in {table}")
    _, rows = read_rows(table) if table.is_file() else ([], [])
    mine = {p.id for p in sw.points}
    rows = [r for r in rows if r["id"] in mine]
    by = {}
    for r in rows:
        by[r["status"]] = by.get(r["status"], 0) + 1
    if stats.interrupted:
        again = ["quadmpc", "sweep", args.file, "--out", str(out)]
        for flag, val in (("--workers", args.workers), ("--dask", args.dask), ("--timeout", args.timeout),
                          ("--fmu", args.fmu), ("--retry", args.retry)):
            again += [flag, str(val)] if val is not None else []
        cmd = shlex.join(again + (["--keep-runs"] if args.keep_runs else []))
        print(f"quadmpc sweep: interrupted: {len(rows)} of {stats.total} points are in {table}; "
              f"resume with: {cmd}", file=sys.stderr)
        return EXIT_STATUS.get(received(), 130)
    figs = []
    if not args.no_figures and rows:
        from cosim.sweep.figures import plot_sweep

        figs = plot_sweep(out)
    print(f"{sw.name}: {len(rows)} of {stats.total} points in {table} ("
          + ", ".join(f"{v} {k}" for k, v in sorted(by.items())) + ")")
    verdicts = {}
    for r in rows:
        if r.get("verdict"):
            verdicts[r["verdict"]] = verdicts.get(r["verdict"], 0) + 1
    if verdicts:
        print("verdicts: " + ", ".join(f"{verdicts[v]} {v}" for v in VERDICTS if v in verdicts))
    for r in rows:
        if r["status"] != "completed":
            print(f"  point {r['index']} ({r['id']}): {r['status']}: {r['stop_reason']}")
    if figs:
        print("figures: " + ", ".join(str(f) for f in figs))
    return 0 if by.get("completed", 0) == len(rows) == stats.total else 1


def add_parser(sub) -> None:
    sw = sub.add_parser("sweep", help="run a parameter study: many scenario variants in parallel",
                        description="Run every point of a sweep file (a base scenario and axes over any scenario "
                                    "key) on a local process pool or a Dask cluster. Each finished point is appended "
                                    "to OUT/sweep.csv at once; rerunning the same command skips finished points. "
                                    "Exit status: 0 all points completed, 1 some did not, 2 bad input, 130 "
                                    "interrupted (the table keeps every finished point).")
    sw.add_argument("file", help="sweep file (.toml) or a packaged example name (e.g. mass_wind)")
    sw.add_argument("--workers", "-j", type=int, help="worker processes (default: the number of cores; "
                    "with --dask local: 2)")
    sw.add_argument("--dask", metavar="ADDRESS|local", help="run on a Dask cluster: 'local' starts a LocalCluster "
                    "on 127.0.0.1, an address (tcp://host:8786) joins a running scheduler (extra 'dask')")
    sw.add_argument("--out", help="result directory (default: out/sweeps/<sweep name>)")
    sw.add_argument("--keep-runs", action="store_true", help="also write each point's CSV and summary.json "
                    "under OUT/runs/<id>/")
    sw.add_argument("--timeout", type=float, metavar="S", help="seconds per point before it is cut "
                    f"(default: the sweep file's sweep.timeout, else {DEFAULT_POINT_TIMEOUT:g})")
    sw.add_argument("--retry", metavar="STATUS,...", help="fly again the points whose last row has one of these "
                    "statuses (timeout, error, stopped; crashed points are always tried again)")
    sw.add_argument("--fmu", help="plant FMU to use (default: the cached build of fmu_src/)")
    sw.add_argument("--no-figures", action="store_true", help="write the table only")
    sw.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    sw.set_defaults(func=_cmd_sweep)
