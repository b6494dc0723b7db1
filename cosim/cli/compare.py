"""`quadmpc compare`: two runs, CSVs or sweep tables, signal by signal or point by point."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from cosim.cli.common import UsageError, tolerance, writable_dir


def _figure_file(arg: str) -> Path:
    """--figure: its folder must exist and be writable, its suffix an image format matplotlib writes."""
    from matplotlib.backend_bases import FigureCanvasBase

    p = Path(arg)
    if p.is_dir():
        raise UsageError(f"--figure {p}: is a directory (give the image's file name, e.g. {p / 'overlay.png'})")
    formats = FigureCanvasBase.get_supported_filetypes()
    if p.suffix.lstrip(".").lower() not in formats:
        raise UsageError(f"--figure {p}: unknown image format {p.suffix!r} (allowed: {', '.join(sorted(formats))})")
    folder = p.parent
    if not folder.is_dir():
        raise UsageError(f"--figure {p}: {folder} is not a directory")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UsageError(f"--figure {p}: {folder} is not writable")
    return p


def _cmd_compare(args) -> int:
    from cosim.compare import (
        CompareError,
        compare_runs,
        compare_summaries,
        is_sweep_table,
        overlay_figure,
        update_baseline,
    )

    a, b = Path(args.a), Path(args.b)
    if not args.update_baseline and is_sweep_table(a) and is_sweep_table(b):
        tolerance(args.atol, "--atol")
        tolerance(args.rtol, "--rtol")
        if args.tol or args.figure:
            raise UsageError("--tol and --figure apply to runs, not to sweep tables (use --atol, --rtol)")
        return _compare_sweep_tables(a, b, args)
    if args.update_baseline:
        if not a.is_dir():
            raise UsageError(f"--update-baseline: {a} must be a result directory (from quadmpc run)")
        writable_dir(b, "--update-baseline")
        try:
            written = update_baseline(a, b)
        except CompareError as exc:
            raise UsageError(f"--update-baseline: {exc}") from None
        for p in written:
            print(f"baseline written: {p}")
        return 0
    per = {}
    for item in args.tol or []:
        name, _, val = item.partition("=")
        try:
            if not name.strip():
                raise ValueError
            per[name] = tolerance(float(val), f"--tol {name}")
        except ValueError:
            raise UsageError(f"--tol {item!r}: expected SIGNAL=VALUE, e.g. x=1e-6") from None
    tolerance(args.atol, "--atol")
    tolerance(args.rtol, "--rtol")
    figure = _figure_file(args.figure) if args.figure else None
    try:
        diffs = compare_runs(a, b, atol=args.atol, rtol=args.rtol, per_signal=per)
        metrics = compare_summaries(a, b) if a.is_dir() and b.is_dir() else {}
    except CompareError as exc:
        print(f"quadmpc compare: unusable input: {exc}", file=sys.stderr)
        return 2
    unknown = sorted(set(per) - {d.signal for d in diffs})
    if unknown:  # a misspelt signal would silently keep the default tolerance
        raise UsageError(
            f"--tol {unknown[0]}: no such signal in A and B (signals: {', '.join(sorted({d.signal for d in diffs}))})"
        )
    bad = [d for d in diffs if not d.ok]
    shown = diffs if args.verbose else (bad or sorted(diffs, key=lambda d: -d.max_abs)[:8])
    print(f"{'run':<13} {'signal':<12} {'max |A-B|':>12} {'at t [s]':>9} {'tolerance':>10}")
    for d in shown:
        print(
            f"{d.run:<13} {d.signal:<12} {d.max_abs:>12.3g} {d.at_time:>9.2f} {d.tolerance:>10.3g}"
            f"{'  DIFFERS' if not d.ok else ''}"
        )
    changed = {k: v for k, v in metrics.items() if abs(v[2]) > 0 and "time" not in k and "versions" not in k}
    if changed:
        print(f"summary metrics that differ ({len(changed)}):")
        for k, (va, vb, dv) in list(changed.items())[: (None if args.verbose else 12)]:
            print(f"  {k}: {va:.6g} vs {vb:.6g} (A - B = {dv:.3g})")
    if figure:
        try:
            print(f"figure: {overlay_figure(a, b, figure)}")
        except OSError as exc:
            print(f"quadmpc compare: cannot write --figure {figure}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    print(
        "A and B agree within tolerance"
        if not bad
        else f"A and B differ: {len(bad)} signal(s) beyond tolerance, first {bad[0].signal} in {bad[0].run} "
        f"by {bad[0].max_abs:.3g} at t = {bad[0].at_time:.2f} s"
    )
    return 1 if bad else 0


def _compare_sweep_tables(a: Path, b: Path, args) -> int:
    """`quadmpc compare` on two sweep tables: which points changed and by how much."""
    from cosim.compare import CompareError, compare_sweeps

    try:
        changes, only_a, only_b = compare_sweeps(a, b, atol=args.atol, rtol=args.rtol)
    except CompareError as exc:
        print(f"quadmpc compare: unusable input: {exc}", file=sys.stderr)
        return 2
    for c in changes[: None if args.verbose else 20]:
        status = "" if c.status[0] == c.status[1] else f" status {c.status[0]} -> {c.status[1]};"
        print(f"point {c.id} ({c.settings}):{status}")
        for name, va, vb, d in c.metrics[: None if args.verbose else 6]:
            print(f"    {name}: {va:.6g} vs {vb:.6g} (A - B = {d:.3g})")
    if len(changes) > 20 and not args.verbose:
        print(f"... {len(changes) - 20} more changed points (--verbose lists all)")
    for side, ids in (("A", only_a), ("B", only_b)):
        if ids:
            print(f"{len(ids)} point(s) only in {side}: {', '.join(ids[:8])}{' ...' if len(ids) > 8 else ''}")
    if not changes and not only_a and not only_b:
        print("A and B agree within tolerance on every point")
        return 0
    print(f"A and B differ: {len(changes)} changed point(s), {len(only_a)} only in A, {len(only_b)} only in B")
    return 1


def add_parser(sub) -> None:
    c = sub.add_parser(
        "compare",
        help="compare two result directories, CSVs or sweep tables (exit 0 agree, 1 differ, 2 unusable)",
        description="Per signal the largest |A - B| and when it occurs, the differences of the "
        "summary metrics, optionally a figure overlaying both. Two sweep tables "
        "(sweep.csv or their directories) are matched point by point by id: changed "
        "status or metrics. Timing columns are not compared. Exit status: 0 within "
        "tolerance, 1 differ, 2 unusable input.",
    )
    c.add_argument("a", help="result directory or CSV (A)")
    c.add_argument("b", help="result directory or CSV (B); with --update-baseline, the baseline directory")
    c.add_argument("--atol", type=float, default=1e-9, help="absolute tolerance (default: %(default)g)")
    c.add_argument("--rtol", type=float, default=0.0, help="relative tolerance, times max |B| (default: %(default)g)")
    c.add_argument(
        "--tol",
        action="append",
        metavar="SIGNAL=VALUE",
        help="absolute tolerance for one signal (repeatable), e.g. --tol omega1=1e-6",
    )
    c.add_argument("--figure", help="write a PNG overlaying A and B")
    c.add_argument("--verbose", "-v", action="store_true", help="list every signal and metric")
    c.add_argument(
        "--update-baseline",
        action="store_true",
        help="store run A's physical signals as the baseline B (e.g. tests/baselines/paper)",
    )
    c.set_defaults(func=_cmd_compare)
