"""quadmpc: build and validate the plant FMU, run scenarios, plot, compare and benchmark."""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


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


DEFAULT_POINT_TIMEOUT = 600.0  # s: a sweep point that runs longer is cut (a 60 s paper run takes about 1 s)


class UsageError(Exception):
    """Bad input from the user: printed as one clear line, exit status 2."""


def _cmd_fmu_build(args) -> int:
    from cosim import fmu

    out = fmu.build_fmu(args.output)
    print(f"wrote {out}")
    return 0


def _cmd_fmu_validate(args) -> int:
    from cosim import fmu

    path = Path(args.path) if args.path else fmu.ensure_fmu()
    if not path.is_file():
        raise UsageError(f"FMU not found: {path}")
    problems = fmu.validate(path)
    for p in problems:
        print(f"problem: {p}")
    print(f"{path}: {'no problems found' if not problems else f'{len(problems)} problem(s)'}")
    return 1 if problems else 0


class Progress:
    """A one-line progress bar on stderr (silent when stderr is not a terminal, unless forced)."""

    def __init__(self, label: str, enabled: bool = True):
        self.label, self.enabled = label, enabled
        self.t0 = time.perf_counter()

    def __call__(self, k: int, n: int) -> None:
        if not self.enabled:
            return
        frac = k / max(n, 1)
        bar = "#" * int(30 * frac)
        el = time.perf_counter() - self.t0
        end = "\n" if k >= n else ""
        sys.stderr.write(f"\r{self.label:<14} [{bar:<30}] {100 * frac:5.1f} %  {el:6.1f} s{end}")
        sys.stderr.flush()


def _cmd_run(args) -> int:
    from cosim import fmu
    from cosim.build import run_scenario
    from cosim.results import write_results
    from cosim.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(args.scenario)
        if args.solver:
            from controller.solvers import SOLVERS

            if args.solver not in SOLVERS:
                raise UsageError(f"--solver {args.solver!r} is not known (choose one of: {', '.join(SOLVERS)})")
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    fmu_path = fmu.ensure_fmu(args.fmu)
    out = Path(args.out) if args.out else Path("out") / sc.name
    kinds = ["full", "parametrized"] if args.controller == "both" else [args.controller]
    results, failed = [], False
    for kind in kinds:
        res = run_scenario(fmu_path, sc, kind, solver=args.solver,
                           progress=Progress(kind, enabled=not args.quiet and sys.stderr.isatty()))
        results.append(res)
        if not res.completed:
            failed = True
            print(f"quadmpc: {kind} run stopped at t = {res.stop_time:g} s: {res.stop_reason}", file=sys.stderr)
            break
    summary = write_results(results, out, fmu_path)
    if not args.no_figures and any(len(r) for r in results):
        from cosim.figures import plot_results  # matplotlib only when figures are drawn

        plot_results(out, angle_limit_deg=results[0].config["angle_limit_deg"], omega_max=results[0].config["u_max"])
    for kind, s in summary["controllers"].items():
        if s.get("steps", 0) == 0:
            continue
        st = s["step_time_s"]
        print(f"{kind:>13}: max |phi| {s['max_abs_phi_deg']:.4f} deg, max |theta| {s['max_abs_theta_deg']:.4f} deg, "
              f"rotors {s['min_rotor_speed']:.1f}..{s['max_rotor_speed']:.1f} rad/s, step time median "
              f"{st['median'] * 1e6:.1f} us, p99 {st['p99'] * 1e6:.1f} us, max {st['max'] * 1e6:.1f} us")
    print(f"wrote {out}/ ({', '.join(sorted(p.name for p in out.iterdir()))})")
    return 1 if failed else 0


def _cmd_plot(args) -> int:
    from cosim.figures import plot_results

    out = Path(args.dir)
    if not out.is_dir():
        raise UsageError(f"{out}: no such result directory")
    try:
        files = plot_results(out)
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    print("wrote " + ", ".join(str(f) for f in files))
    return 0


def _cmd_compare(args) -> int:
    from cosim.compare import CompareError, compare_runs, compare_summaries, is_sweep_table, overlay_figure
    from cosim.compare import update_baseline

    a, b = Path(args.a), Path(args.b)
    if not args.update_baseline and is_sweep_table(a) and is_sweep_table(b):
        return _compare_sweep_tables(a, b, args)
    if args.update_baseline:
        if not a.is_dir():
            raise UsageError(f"--update-baseline: {a} must be a result directory (from quadmpc run)")
        for p in update_baseline(a, b):
            print(f"baseline written: {p}")
        return 0
    per = {}
    for item in args.tol or []:
        name, _, val = item.partition("=")
        try:
            per[name] = float(val)
        except ValueError:
            raise UsageError(f"--tol {item!r}: expected SIGNAL=VALUE, e.g. x=1e-6") from None
    try:
        diffs = compare_runs(a, b, atol=args.atol, rtol=args.rtol, per_signal=per)
    except CompareError as exc:
        print(f"quadmpc compare: unusable input: {exc}", file=sys.stderr)
        return 2
    bad = [d for d in diffs if not d.ok]
    shown = diffs if args.verbose else (bad or sorted(diffs, key=lambda d: -d.max_abs)[:8])
    print(f"{'run':<13} {'signal':<12} {'max |A-B|':>12} {'at t [s]':>9} {'tolerance':>10}")
    for d in shown:
        print(f"{d.run:<13} {d.signal:<12} {d.max_abs:>12.3g} {d.at_time:>9.2f} {d.tolerance:>10.3g}"
              f"{'  DIFFERS' if not d.ok else ''}")
    if a.is_dir() and b.is_dir():
        metrics = compare_summaries(a, b)
        changed = {k: v for k, v in metrics.items() if abs(v[2]) > 0 and "time" not in k and "versions" not in k}
        if changed:
            print(f"summary metrics that differ ({len(changed)}):")
            for k, (va, vb, dv) in list(changed.items())[: (None if args.verbose else 12)]:
                print(f"  {k}: {va:.6g} vs {vb:.6g} (A - B = {dv:.3g})")
    if args.figure:
        print(f"figure: {overlay_figure(a, b, Path(args.figure))}")
    print("A and B agree within tolerance" if not bad else
          f"A and B differ: {len(bad)} signal(s) beyond tolerance, first {bad[0].signal} in {bad[0].run} "
          f"by {bad[0].max_abs:.3g} at t = {bad[0].at_time:.2f} s")
    return 1 if bad else 0


def _cmd_sweep(args) -> int:
    import os
    import shlex

    from cosim import fmu
    from cosim.sweep import Progress, run_many, write_plan
    from cosim.sweepfile import SweepError, load_sweep
    from cosim.sweeptable import TableError, check_table, finished_ids, read_rows

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be at least 1")
    if args.timeout is not None and not args.timeout > 0:
        raise UsageError(f"--timeout {args.timeout}: must be > 0 s")
    try:
        sw = load_sweep(args.file)
    except SweepError as exc:
        raise UsageError(str(exc)) from None
    if args.dask and args.dask != "local" and ":" not in args.dask:
        raise UsageError(f"--dask {args.dask!r}: give 'local' or a scheduler address such as tcp://10.0.0.5:8786")
    workers = args.workers or (2 if args.dask == "local" else min(os.cpu_count() or 1, len(sw.points)))
    fmu_path = fmu.ensure_fmu(args.fmu)   # built once, here: workers get its path
    out = Path(args.out) if args.out else Path("out") / "sweeps" / sw.name
    table = out / "sweep.csv"
    timeout = args.timeout or sw.timeout or DEFAULT_POINT_TIMEOUT
    try:
        check_table(table, sw.axis_keys)
    except TableError as exc:
        raise UsageError(str(exc)) from None
    write_plan(sw, out, fmu_path)
    quiet = args.quiet or not sys.stderr.isatty()
    try:
        already = len(finished_ids(table) & {p.id for p in sw.points})
        bar = Progress(len(sw.points), not quiet, already)
        stats = run_many(sw.points, fmu_path, out, sw.axis_keys, workers=workers, dask=args.dask, timeout=timeout,
                         keep_runs=args.keep_runs, progress=bar)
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
                          ("--fmu", args.fmu)):
            again += [flag, str(val)] if val is not None else []
        cmd = shlex.join(again + (["--keep-runs"] if args.keep_runs else []))
        print(f"quadmpc sweep: interrupted: {len(rows)} of {stats.total} points are in {table}; "
              f"resume with: {cmd}", file=sys.stderr)
        return 130
    figs = []
    if not args.no_figures and rows:
        from cosim.sweepfigures import plot_sweep

        figs = plot_sweep(out)
    print(f"{sw.name}: {len(rows)} of {stats.total} points in {table} ("
          + ", ".join(f"{v} {k}" for k, v in sorted(by.items())) + ")")
    for r in rows:
        if r["status"] != "completed":
            print(f"  point {r['index']} ({r['id']}): {r['status']}: {r['stop_reason']}")
    if figs:
        print("figures: " + ", ".join(str(f) for f in figs))
    return 0 if by.get("completed", 0) == len(rows) == stats.total else 1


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


def _cmd_bench(args) -> int:
    from cosim import fmu
    from cosim.bench import run_bench, table, write_report

    solvers = tuple(s.strip() for s in args.solvers.split(","))
    from controller.solvers import SOLVERS

    for s in solvers:
        if s not in SOLVERS:
            raise UsageError(f"--solvers: {s!r} is not known (choose from {', '.join(SOLVERS)})")
    if "daqp" not in solvers:
        raise UsageError("--solvers must include daqp: it is the reference the ratios are taken against")
    if args.repeats is not None and args.repeats < 1:
        raise UsageError(f"--repeats {args.repeats}: at least 1")
    log = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr))
    if args.sweep_only:
        import json

        from cosim.bench import machine, sweep_lines, sweep_throughput

        report = {"sweep": sweep_throughput(fmu.ensure_fmu(args.fmu), quick=args.quick, log=log), "machine": machine()}
        print("\n".join(sweep_lines(report)[1:]))
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep_throughput.json").write_text(json.dumps(report, indent=2))
        print(f"wrote {out / 'sweep_throughput.json'}")
        return 0
    report = run_bench(fmu.ensure_fmu(args.fmu), quick=args.quick, solvers=solvers, repeats=args.repeats,
                       agreement=args.agreement, log=log)
    if not args.no_sweep:
        from cosim.bench import sweep_throughput

        report["sweep"] = sweep_throughput(fmu.ensure_fmu(args.fmu), quick=args.quick, log=log)
    print(table(report))
    out = Path(args.out)
    for p in write_report(report, out):
        print(f"wrote {p}")
    if not all(a["agree"] for a in report.get("osqp_agreement", {}).values()):
        print("quadmpc bench: OSQP and DAQP disagree beyond 1e-3 rad/s", file=sys.stderr)
        return 1
    return 0


def _cmd_fmu_replay(args) -> int:
    from cosim import fmu
    from cosim.compare import CompareError, replay_with_fmpy

    run = Path(args.run_csv)
    if not run.is_file():
        raise UsageError(f"{run}: no such result CSV")
    try:
        worst = replay_with_fmpy(run, fmu.ensure_fmu(args.fmu), Path(args.work))
    except CompareError as exc:
        raise UsageError(str(exc)) from None
    ok = worst <= args.atol
    print(f"fmpy simulate replay of {run}: largest state difference {worst:.3g} "
          f"({'within' if ok else 'beyond'} {args.atol:g})")
    return 0 if ok else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="quadmpc", description=__doc__)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    f = sub.add_parser("fmu", help="build or validate the quadrotor plant FMU",
                       description="Build the plant FMU from fmu_src/ or validate an FMU.")
    fsub = f.add_subparsers(dest="fmu_command", metavar="ACTION", required=True)
    b = fsub.add_parser("build", help="compile fmu_src/ into Quadrotor.fmu (binary and sources)",
                        description="Compile the C plant with -std=c99 -O2 -Wall -Wextra -Werror against "
                                    "fmpy's FMI 2.0 headers and write a co-simulation + model-exchange FMU "
                                    "that carries its sources.")
    b.add_argument("--output", "-o", default="Quadrotor.fmu", help="where to write the FMU (default: %(default)s)")
    b.set_defaults(func=_cmd_fmu_build)
    v = fsub.add_parser("validate", help="fmpy validation plus a short hover simulation",
                        description="Run fmpy's model-description validation and a 2 s hover; exit 1 on any problem.")
    v.add_argument("path", nargs="?", help="the FMU (default: the cached build of the installed sources)")
    v.set_defaults(func=_cmd_fmu_validate)
    rp = fsub.add_parser("replay", help="replay a run's rotor commands through `fmpy simulate` and compare states",
                         description="Write RUN_CSV's commands as an fmpy input file, simulate the FMU with the "
                                     "fmpy command line (another master) and compare the 12 states with the run's.")
    rp.add_argument("run_csv", help="full.csv or parametrized.csv written by quadmpc run")
    rp.add_argument("--fmu", help="the FMU (default: the cached build of fmu_src/)")
    rp.add_argument("--work", default="replay", help="directory for the input and output files (default: %(default)s)")
    rp.add_argument("--atol", type=float, default=1e-9, help="allowed state difference (default: %(default)g)")
    rp.set_defaults(func=_cmd_fmu_replay)

    r = sub.add_parser("run", help="co-simulate a scenario with the full and/or parametrized MPC",
                       description="Run a scenario (a packaged name such as 'paper', or a TOML file) on the "
                                   "plant FMU and write <controller>.csv, summary.json and the paper's figures.")
    r.add_argument("scenario", help="packaged scenario name (e.g. paper) or path to a .toml file")
    r.add_argument("--controller", choices=("full", "parametrized", "both"), default="both",
                   help="which MPC to run (default: %(default)s)")
    r.add_argument("--solver", help="QP back-end, overriding the scenario: daqp, osqp, qpoases, qpoases_cold")
    r.add_argument("--out", help="result directory (default: out/<scenario name>)")
    r.add_argument("--fmu", help="plant FMU to use (default: the cached build of fmu_src/)")
    r.add_argument("--no-figures", action="store_true", help="write the CSV and JSON files only")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_run)

    pl = sub.add_parser("plot", help="redraw the figures of a result directory",
                        description="Redraw Figs. 2a, 2b, 3, 4 and 5 from the CSV files in DIR.")
    pl.add_argument("dir", help="a directory written by quadmpc run")
    pl.set_defaults(func=_cmd_plot)

    c = sub.add_parser("compare", help="compare two result directories, CSVs or sweep tables (exit 0 agree, 1 differ, 2 unusable)",
                       description="Per signal the largest |A - B| and when it occurs, the differences of the "
                                   "summary metrics, optionally a figure overlaying both. Two sweep tables "
                                   "(sweep.csv or their directories) are matched point by point by id: changed "
                                   "status or metrics. Timing columns are not compared. Exit status: 0 within tolerance, 1 differ, 2 unusable input.")
    c.add_argument("a", help="result directory or CSV (A)")
    c.add_argument("b", help="result directory or CSV (B); with --update-baseline, the baseline directory")
    c.add_argument("--atol", type=float, default=1e-9, help="absolute tolerance (default: %(default)g)")
    c.add_argument("--rtol", type=float, default=0.0, help="relative tolerance, times max |B| (default: %(default)g)")
    c.add_argument("--tol", action="append", metavar="SIGNAL=VALUE", help="absolute tolerance for one signal "
                   "(repeatable), e.g. --tol omega1=1e-6")
    c.add_argument("--figure", help="write a PNG overlaying A and B")
    c.add_argument("--verbose", "-v", action="store_true", help="list every signal and metric")
    c.add_argument("--update-baseline", action="store_true",
                   help="store run A's physical signals as the baseline B (e.g. tests/baselines/paper)")
    c.set_defaults(func=_cmd_compare)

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
    sw.add_argument("--fmu", help="plant FMU to use (default: the cached build of fmu_src/)")
    sw.add_argument("--no-figures", action="store_true", help="write the table only")
    sw.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    sw.set_defaults(func=_cmd_sweep)

    be = sub.add_parser("bench", help="benchmark full vs parametrized MPC x back-ends against the paper",
                        description="Closed-loop per-iteration controller time (median, p99, max, mean, first) on "
                                    "the paper scenario for full and parametrized MPC with each back-end, qpOASES "
                                    "cold-started, CVXPY (optional extra 'bench'), the paper's figures and ratios.")
    be.add_argument("--quick", action="store_true", help="a short run (first 14 s of the scenario, few replays)")
    be.add_argument("--solvers", default="daqp,qpoases,osqp", help="back-ends to run (default: %(default)s)")
    be.add_argument("--out", default="out/bench", help="where bench.json and bench.csv go (default: %(default)s)")
    be.add_argument("--fmu", help="the FMU (default: the cached build of fmu_src/)")
    be.add_argument("--repeats", type=int, help="repeats of the step-vs-bare-solver replay (default: 3, quick 1)")
    be.add_argument("--agreement", action="store_true",
                    help="also re-solve all 200 closed-loop QPs with OSQP and DAQP (full and parametrized, "
                         "a few minutes) and check they agree within 1e-3 rad/s (exit 1 if not)")
    be.add_argument("--quiet", "-q", action="store_true", help="no progress messages")
    be.add_argument("--no-sweep", action="store_true", help="leave out the sweep throughput (points per minute with "
                    "1 and 2 local workers and a 2-worker Dask LocalCluster)")
    be.add_argument("--sweep-only", action="store_true", help="only the sweep throughput (writes "
                    "OUT/sweep_throughput.json)")
    be.set_defaults(func=_cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    one_blas_thread()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"quadmpc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("quadmpc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
