"""quadmpc: build and validate the plant FMU, run scenarios, plot, compare and benchmark."""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import traceback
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


class Failure(Exception):
    """The command could not do its job for a reason outside the user's input (no C compiler,
    say): printed as one clear line, exit status 1."""


def _fmu_file(arg: str | None, option: str = "--fmu", fmi_version: int | None = None) -> Path:
    """The FMU named on the command line, checked to be the quadrotor plant (or the cached build
    of that FMI version)."""
    import zipfile

    from cosim import fmu

    if arg is None:
        try:
            return fmu.ensure_fmu(fmi_version=fmi_version or fmu.DEFAULT_FMI_VERSION)
        except fmu.FMUBuildError as exc:
            raise Failure(f"cannot build the plant FMU: {str(exc).splitlines()[0]}") from None
    p = Path(arg)
    if not p.is_file():
        raise UsageError(f"{option} {p}: {'is a directory, not an FMU' if p.is_dir() else 'no such file'}")
    if not zipfile.is_zipfile(p):
        raise UsageError(f"{option} {p}: not an FMU (an FMU is a zip archive)")
    try:
        from fmpy import read_model_description

        causality = {v.name: v.causality for v in read_model_description(str(p)).modelVariables}
    except Exception as exc:  # fmpy raises several kinds for a broken archive or XML
        raise UsageError(f"{option} {p}: not a usable FMU ({type(exc).__name__}: {str(exc)[:120]})") from None
    missing = [n for n in (*fmu.STATE_NAMES, *fmu.INPUT_NAMES) if n not in causality]
    if missing:
        raise UsageError(f"{option} {p}: not the quadrotor plant FMU (it has no variable {missing[0]!r})")
    # the controller FMU has the same names the other way round: states in, rotor speeds out
    wrong = [n for n in (*fmu.STATE_NAMES, *fmu.INPUT_NAMES)
             if causality[n] != ("input" if n in fmu.INPUT_NAMES else "output")]
    if wrong:
        raise UsageError(f"{option} {p}: not the quadrotor plant FMU ({wrong[0]!r} is an {causality[wrong[0]]}; "
                         "the plant takes omega1..4 in and gives the states out)")
    return p


def _writable_dir(path: Path, option: str) -> Path:
    """Create `path` and prove a file can be written there, before anything long runs."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"{option} {path}: is a file, not a directory")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{option} {path}: {parent} is a file, not a directory")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".quadmpc-probe-"):
            pass
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot write there ({exc.strerror or exc})") from None
    return path


def _cmd_fmu_build(args) -> int:
    from cosim import fmu

    out = Path(args.output)
    _writable_dir(out.parent, "--output")
    if out.is_dir():
        raise UsageError(f"--output {out}: is a directory, give the FMU's file name")
    try:
        version = args.fmi_version or fmu.DEFAULT_FMI_VERSION
        print(f"wrote {fmu.build_fmu(out, fmi_version=version)} (FMI {version}.0)")
    except fmu.FMUBuildError as exc:  # the compiler's own output follows the first line
        raise Failure(str(exc)) from None
    except OSError as exc:  # CC names no program, or the FMU cannot be written
        raise Failure(f"building {out} failed: {exc}") from None
    return 0


def _cmd_fmu_validate(args) -> int:
    from cosim import fmu

    path = _fmu_file(args.path, "validate", fmi_version=args.fmi_version)
    problems = fmu.validate(path)
    for p in problems:
        print(f"problem: {p}")
    print(f"{path}: {'no problems found' if not problems else f'{len(problems)} problem(s)'}")
    return 1 if problems else 0


class Timing:
    """--timing: where `quadmpc run`'s wall time went, one line on stderr (seconds since the
    command started; the interpreter's start and the CLI's own import come before it)."""

    def __init__(self, enabled: bool):
        self.enabled, self.t0, self.last = enabled, time.perf_counter(), time.perf_counter()
        self.parts: list[tuple[str, float]] = []

    def mark(self, label: str) -> None:
        now = time.perf_counter()
        self.parts.append((label, now - self.last))
        self.last = now

    def report(self, loops: dict[str, float], processes: int) -> None:
        if not self.enabled:
            return
        parts = [*self.parts, *((f"{k} loop", v) for k, v in loops.items()), ("total", time.perf_counter() - self.t0)]
        print(f"timing [s, {processes} process{'es' if processes > 1 else ''}]: "
              + ", ".join(f"{k} {v:.3f}" for k, v in parts), file=sys.stderr)


class Progress:
    """A one-line progress bar on stderr (silent when stderr is not a terminal, unless forced)."""

    def __init__(self, label: str, enabled: bool = True):
        self.label, self.enabled = label, enabled
        self.t0 = time.perf_counter()
        self.open = False  # a bar is drawn and its line not yet ended

    def end_line(self) -> None:
        """End a bar cut short (a stopped or interrupted run), so the next message starts a line."""
        if self.open:
            sys.stderr.write("\n")
            self.open = False

    def __call__(self, k: int, n: int) -> None:
        if not self.enabled:
            return
        frac = k / max(n, 1)
        bar = "#" * int(30 * frac)
        el = time.perf_counter() - self.t0
        end = "\n" if k >= n else ""
        self.open = not end
        sys.stderr.write(f"\r{self.label:<14} [{bar:<30}] {100 * frac:5.1f} %  {el:6.1f} s{end}")
        sys.stderr.flush()


def _fly_each(sc, fmu_path: Path, kinds: list[str], args, writer, side=None) -> bool:
    """Fly the controllers in turn, each result on disk (via `writer`) before the next is set up.
    Returns True if a run failed or stopped; a signal (even one the master absorbed to keep its
    partial run) is raised again as KeyboardInterrupt once the results so far are written. With
    `side` (a Sidecar) the last controller is flown by the forked child meanwhile: its result is
    collected in the same order, so the files are those of the runs one after the other."""
    from cosim import interrupts
    from cosim.build import run_scenario
    from cosim.sidecar import SidecarError, SidecarInterrupted

    for kind in kinds:
        progress = Progress(kind, enabled=not args.quiet and sys.stderr.isatty())
        try:
            if side is not None and len(kinds) == 2 and kind == kinds[-1]:
                res = side.result()
            elif kind == "fmu":
                res = _run_controller_fmu(fmu_path, sc, args.controller_fmu, progress)
            else:
                res = run_scenario(fmu_path, sc, kind, solver=args.solver, progress=progress)
        except SidecarInterrupted as exc:   # a signal reached the child too: keep its partial run
            if exc.args and exc.args[0] is not None:
                writer.add(exc.args[0])
            raise KeyboardInterrupt from None
        except (KeyboardInterrupt, UsageError):
            progress.end_line()
            raise
        except Exception as exc:  # outside the loop (building the controller): keep the cause
            forked = isinstance(exc, SidecarError)          # the child's text already names the type
            what = str(exc) if forked else f"{type(exc).__name__}: {exc}"
            log = writer.add_error(kind, f"{kind}: {what}\n\n{exc.log if forked else traceback.format_exc()}")
            print(f"quadmpc: {kind} run failed before its first step: {what} (traceback in {log})", file=sys.stderr)
            return True
        progress.end_line()
        writer.add(res)
        if interrupts.received() is not None:
            raise KeyboardInterrupt
        if not res.completed:
            print(f"quadmpc: {kind} run stopped at t = {res.stop_time:g} s: {res.stop_reason}", file=sys.stderr)
            if res.traceback:
                print(f"quadmpc: traceback in {writer.error_log(kind)}", file=sys.stderr)
            return True
    return False


DEFAULT_BENCH_SOLVERS = "daqp,native,qpoases,osqp"


def _native_available() -> None:
    """solver = "native" compiles its library on first use: without a compiler, say so before any work."""
    from controller.native import NativeUnavailable, ensure_library

    try:
        ensure_library()
    except NativeUnavailable as exc:
        raise UsageError(str(exc)) from None


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _idle_cores() -> float:
    """Cores this process may use that other processes leave idle, by the 1-minute load average."""
    try:
        return _usable_cores() - os.getloadavg()[0]
    except (AttributeError, OSError):
        return 0.0


def _start_sidecar(sc, fmu_path: Path, kinds: list[str], args, figures: bool):
    """Fork (--jobs 2; by default when figures are drawn and a second core is idle) a child that
    flies the second of two controllers, or none of one, while loading matplotlib, and then draws
    the figures; None: everything one after the other in this process. On a busy host the two
    processes only share the cores the others leave (paper, load 2.5-3 on 2 cores: 3.8 s against
    2.8 s one after the other), hence the load average in the default."""
    jobs = args.jobs if args.jobs is not None else (2 if figures and _usable_cores() >= 2 and _idle_cores() >= 1
                                                    else 1)
    if jobs < 2 or "fmu" in kinds or not hasattr(os, "fork") or (len(kinds) == 1 and not figures):
        return None
    from cosim.build import run_scenario
    from cosim.sidecar import Sidecar

    def prepare():
        import cosim.figures  # noqa: F401  (matplotlib: about 0.4 s, hidden behind the other run)

    def draw(**job):
        from cosim.figures import plot_results

        plot_results(**job)

    fly = (lambda: run_scenario(fmu_path, sc, kinds[-1], solver=args.solver)) if len(kinds) == 2 else None
    return Sidecar(fly, prepare if figures else None, draw if figures else None)


def _cmd_run(args) -> int:
    clock = Timing(args.timing)
    from cosim.results import ResultWriter
    from cosim.scenario import ScenarioError, check_physics, load_scenario

    clock.mark("imports")
    try:
        sc = load_scenario(args.scenario)
        if args.solver:
            from controller.solvers import SOLVERS

            if args.solver not in (*SOLVERS, "auto"):   # auto: MPCConfig's default (controller.mpc.AUTO_SOLVER)
                raise UsageError(f"--solver {args.solver!r} is not known (choose one of: auto, {', '.join(SOLVERS)})")
        if args.fmu and args.fmi_version is not None:
            raise UsageError("--fmi-version chooses the cached build; with --fmu the FMU's own version is used")
        fmu_path = _fmu_file(args.fmu, fmi_version=args.fmi_version)
        check_physics(sc, fmu_path)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    out = _writable_dir(Path(args.out) if args.out else Path("out") / sc.name, "--out")
    kinds = ["full", "parametrized"] if args.controller == "both" else [args.controller]
    try:
        native = "native" in {sc.mpc_config(k, args.solver).solver for k in kinds if k != "fmu"}   # auto resolved
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    if native:
        _native_available()
    if args.controller_fmu and args.controller != "fmu":
        raise UsageError("--controller-fmu needs --controller fmu")
    if args.controller_fmu and not Path(args.controller_fmu).is_file():
        raise UsageError(f"--controller-fmu: {args.controller_fmu}: no such file")
    if args.jobs is not None and not 1 <= args.jobs <= 2:
        raise UsageError(f"--jobs {args.jobs}: allowed 1 (one controller after the other) or 2")
    writer = ResultWriter(out, fmu_path)
    clock.mark("scenario + FMU check")
    side = _start_sidecar(sc, fmu_path, kinds, args, figures=not args.no_figures)
    try:
        failed = _fly_each(sc, fmu_path, kinds, args, writer, side)
        clock.mark("flights + files")
        out, summary, results = writer.out, writer.summary, writer.results
        if not args.no_figures and any(len(r) and r.controller in ("full", "parametrized") for r in results):
            job = dict(out=out, angle_limit_deg=results[0].config["angle_limit_deg"],
                       omega_max=results[0].config["u_max"])
            if side is None or not side.draw(**job):  # drawn here if the child could not: its error shows
                from cosim.figures import plot_results  # matplotlib only when figures are drawn

                try:
                    plot_results(**job)
                except OSError as exc:
                    failed = True
                    print(f"quadmpc: figures not written: {exc}", file=sys.stderr)
            clock.mark("figures")
    except KeyboardInterrupt:
        if writer.results:
            writer.flush()
            print(f"quadmpc: interrupted; results so far in {writer.out}/", file=sys.stderr)
        raise
    finally:
        if side is not None:
            side.close()
        if writer.fallback_reason:
            print(f"quadmpc: {writer.fallback_reason}; results written to {writer.out}/ instead", file=sys.stderr)
    clock.report(loops={r.controller: r.wall_time for r in results}, processes=1 if side is None else 2)
    for kind, s in summary.get("controllers", {}).items():
        if s.get("steps", 0) == 0:
            continue
        st = s["step_time_s"]
        print(f"{kind:>13}: max |phi| {s['max_abs_phi_deg']:.4f} deg, max |theta| {s['max_abs_theta_deg']:.4f} deg, "
              f"rotors {s['min_rotor_speed']:.1f}..{s['max_rotor_speed']:.1f} rad/s, step time median "
              f"{st['median'] * 1e6:.1f} us, p99 {st['p99'] * 1e6:.1f} us, max {st['max'] * 1e6:.1f} us")
    print(f"wrote {out}/ ({', '.join(sorted(p.name for p in out.iterdir() if not p.name.startswith('.')))})")
    return 1 if failed or writer.fallback_reason else 0


def _run_controller_fmu(fmu_path, sc, controller_fmu, bar):
    """The parametrized MPC as its own FMU in the loop (exported into the cache unless given)."""
    from cosim.controller_fmu import run_scenario_fmu
    from cosim.controller_fmu import ControllerFMUError
    from cosim.export import ExportError

    try:
        return run_scenario_fmu(fmu_path, sc, controller_fmu=controller_fmu, progress=bar)
    except (ExportError, ControllerFMUError) as exc:
        raise UsageError(f"--controller fmu: {exc}") from None


def _load_for_export(args):
    """The scenario, the plant FMU and the output file, each checked before anything is built."""
    from cosim.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.output)
    if out.is_dir():
        raise UsageError(f"--output {out}: is a directory, give the file's name")
    _writable_dir(out.parent, "--output")
    return sc, _fmu_file(args.fmu)


def _cmd_export_controller(args) -> int:
    from cosim.export import ExportError, export_controller

    sc, plant = _load_for_export(args)
    try:
        out = export_controller(sc, args.controller, plant, args.output, use_reference_table=args.reference_table,
                                predict_one_sample=args.predict_one_sample)
    except ExportError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {out}")
    return 0


def _cmd_export_system(args) -> int:
    from cosim.export import ExportError, export_system

    sc, plant = _load_for_export(args)
    try:
        out = export_system(sc, plant, args.output, kind=args.controller)
    except ExportError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {out}")
    return 0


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


def _tolerance(value: float, option: str) -> float:
    """A tolerance given on the command line: finite and >= 0."""
    if not (value >= 0 and value < float("inf")):
        raise UsageError(f"{option} = {value!r} is out of range [0, inf)")
    return value


def _figure_file(arg: str) -> Path:
    """--figure: its folder must exist and be writable, its suffix an image format matplotlib writes."""
    from matplotlib.backend_bases import FigureCanvasBase

    p = Path(arg)
    formats = FigureCanvasBase.get_supported_filetypes()
    if p.suffix.lstrip(".").lower() not in formats:
        raise UsageError(f"--figure {p}: unknown image format {p.suffix!r} (allowed: {', '.join(sorted(formats))})")
    folder = p.parent
    if not folder.is_dir():
        raise UsageError(f"--figure {p}: {folder} is not a directory")
    if p.is_dir():
        raise UsageError(f"--figure {p}: is a directory")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UsageError(f"--figure {p}: {folder} is not writable")
    return p


def _cmd_compare(args) -> int:
    from cosim.compare import CompareError, compare_runs, compare_summaries, is_sweep_table, overlay_figure
    from cosim.compare import update_baseline

    a, b = Path(args.a), Path(args.b)
    if not args.update_baseline and is_sweep_table(a) and is_sweep_table(b):
        _tolerance(args.atol, "--atol")
        _tolerance(args.rtol, "--rtol")
        if args.tol or args.figure:
            raise UsageError("--tol and --figure apply to runs, not to sweep tables (use --atol, --rtol)")
        return _compare_sweep_tables(a, b, args)
    if args.update_baseline:
        if not a.is_dir():
            raise UsageError(f"--update-baseline: {a} must be a result directory (from quadmpc run)")
        _writable_dir(b, "--update-baseline")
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
            per[name] = _tolerance(float(val), f"--tol {name}")
        except ValueError:
            raise UsageError(f"--tol {item!r}: expected SIGNAL=VALUE, e.g. x=1e-6") from None
    _tolerance(args.atol, "--atol")
    _tolerance(args.rtol, "--rtol")
    figure = _figure_file(args.figure) if args.figure else None
    try:
        diffs = compare_runs(a, b, atol=args.atol, rtol=args.rtol, per_signal=per)
        metrics = compare_summaries(a, b) if a.is_dir() and b.is_dir() else {}
    except CompareError as exc:
        print(f"quadmpc compare: unusable input: {exc}", file=sys.stderr)
        return 2
    bad = [d for d in diffs if not d.ok]
    shown = diffs if args.verbose else (bad or sorted(diffs, key=lambda d: -d.max_abs)[:8])
    print(f"{'run':<13} {'signal':<12} {'max |A-B|':>12} {'at t [s]':>9} {'tolerance':>10}")
    for d in shown:
        print(f"{d.run:<13} {d.signal:<12} {d.max_abs:>12.3g} {d.at_time:>9.2f} {d.tolerance:>10.3g}"
              f"{'  DIFFERS' if not d.ok else ''}")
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
    print("A and B agree within tolerance" if not bad else
          f"A and B differ: {len(bad)} signal(s) beyond tolerance, first {bad[0].signal} in {bad[0].run} "
          f"by {bad[0].max_abs:.3g} at t = {bad[0].at_time:.2f} s")
    return 1 if bad else 0


def _cmd_sweep(args) -> int:
    import shlex

    from cosim.interrupts import EXIT_STATUS, received
    from cosim.sweep import Progress, check_same_plant, run_many, write_plan
    from cosim.sweepfile import SweepError, load_sweep
    from cosim.sweeptable import TableError, check_table, finished_ids, read_rows

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be at least 1")
    if args.timeout is not None and not args.timeout > 0:
        raise UsageError(f"--timeout {args.timeout}: must be > 0 s")
    from cosim.sweeptable import STATUS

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
    fmu_path = _fmu_file(args.fmu)   # built or checked once, here: workers get its path
    out = _writable_dir(Path(args.out) if args.out else Path("out") / "sweeps" / sw.name, "--out")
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
    from cosim.bench import run_bench, table, write_report

    solvers = tuple(s.strip() for s in (args.solvers or DEFAULT_BENCH_SOLVERS).split(","))
    from controller.solvers import SOLVERS

    for s in solvers:
        if s not in SOLVERS:
            raise UsageError(f"--solvers: {s!r} is not known (choose from {', '.join(SOLVERS)})")
    if "daqp" not in solvers:
        raise UsageError("--solvers must include daqp: it is the reference the ratios are taken against")
    if args.repeats is not None and args.repeats < 1:
        raise UsageError(f"--repeats {args.repeats}: at least 1")
    if "native" in solvers and args.solvers is None:   # by default: left out, with a warning, where it cannot build
        from controller import native

        why = native.available()
        if why is not None:
            native.fall_back("quadmpc bench: the native solver's rows are left out", why)
            solvers = tuple(s for s in solvers if s != "native")
    if "native" in solvers:
        _native_available()
    fmu_path = _fmu_file(args.fmu)
    out = _writable_dir(Path(args.out), "--out")  # checked before the long part
    log = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr))
    if args.sweep_only:
        import json

        from cosim.bench import machine, sweep_lines, sweep_throughput

        report = {"sweep": sweep_throughput(fmu_path, quick=args.quick, log=log), "machine": machine()}
        print("\n".join(sweep_lines(report)[1:]))
        (out / "sweep_throughput.json").write_text(json.dumps(report, indent=2))
        print(f"wrote {out / 'sweep_throughput.json'}")
        return 0
    if args.wall_only:
        import json

        from cosim.bench import build_time_row, machine, run_wall_lines, run_wall_row
        from cosim.build import build_controller
        from cosim.scenario import load_scenario

        log("build: full MPC at N = 200 ...")
        lin = build_controller(load_scenario("paper"), "parametrized", fmu_path).lin
        build = build_time_row(lin)
        log("quadmpc run paper: wall time of the command (--jobs 2 and 1) ...")
        wall = run_wall_row(fmu_path, repeats=args.repeats or (1 if args.quick else 3))
        print(f"{build['case']}: wall {build['build_wall_s']:.3f} s, CPU {build['build_cpu_s']:.3f} s")
        print("\n".join(run_wall_lines(wall)))
        (out / "wall.json").write_text(json.dumps({"rows": [build, wall], "machine": machine()}, indent=2))
        print(f"wrote {out / 'wall.json'}")
        return 0
    report = run_bench(fmu_path, quick=args.quick, solvers=solvers, repeats=args.repeats,
                       agreement=args.agreement, log=log)
    if not args.no_sweep:
        from cosim.bench import sweep_throughput

        report["sweep"] = sweep_throughput(fmu_path, quick=args.quick, log=log)
    print(table(report))
    for p in write_report(report, out):
        print(f"wrote {p}")
    if not all(a["agree"] for a in report.get("osqp_agreement", {}).values()):
        print("quadmpc bench: OSQP and DAQP disagree beyond 1e-3 rad/s", file=sys.stderr)
        return 1
    return 0


MAX_FLIGHTS = 100_000


def _cmd_robustness(args) -> int:
    import json

    from cosim import fmu
    from cosim.robustness import format_counts, run_flights

    if not 1 <= args.flights <= MAX_FLIGHTS:  # outcomes are kept in memory; larger campaigns: quadmpc sweep
        raise UsageError(f"--flights = {args.flights}: must be in [1, {MAX_FLIGHTS}] (larger campaigns: quadmpc sweep)")
    if not (2.0 < args.duration <= 600.0) or abs(args.duration / 0.05 - round(args.duration / 0.05)) > 1e-9:
        raise UsageError(f"--duration = {args.duration}: must be in (2, 600] s and a multiple of 0.05 s")
    rep = run_flights(fmu.ensure_fmu(args.fmu), n=args.flights, duration=args.duration, seed=args.seed,
                      progress=Progress("flights", enabled=not args.quiet and sys.stderr.isatty()))
    counts = rep.counts()
    print(format_counts(counts))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"counts": counts, "flights": [vars(f) for f in rep.flights]}, indent=2,
                                  default=lambda v: None))
        print(f"wrote {out}")
    return 1 if counts["exceptions"] or counts["nan"] or counts["losses_of_control_unreported"] else 0


def _cmd_fmu_replay(args) -> int:
    from cosim.compare import CompareError, replay_with_fmpy

    run = Path(args.run_csv)
    if not run.is_file():
        raise UsageError(f"{run}: no such result CSV")
    _tolerance(args.atol, "--atol")
    fmu_path = _fmu_file(args.fmu)
    work = _writable_dir(Path(args.work), "--work")
    try:
        worst = replay_with_fmpy(run, fmu_path, work)
    except CompareError as exc:
        raise UsageError(str(exc)) from None
    ok = worst <= args.atol
    print(f"fmpy simulate replay of {run}: largest state difference {worst:.3g} "
          f"({'within' if ok else 'beyond'} {args.atol:g})")
    return 0 if ok else 1


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error form: one line on stderr, exit 2 (the usage is in --help)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="quadmpc", description=__doc__)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    f = sub.add_parser("fmu", help="build or validate the quadrotor plant FMU",
                       description="Build the plant FMU from fmu_src/ or validate an FMU.")
    fsub = f.add_subparsers(dest="fmu_command", metavar="ACTION", required=True)
    b = fsub.add_parser("build", help="compile fmu_src/ into Quadrotor.fmu (binary and sources)",
                        description="Generate the variable files from fmu_src/variables.py, compile the C "
                                    "plant with -std=c99 -O2 -Wall -Wextra -Werror against fmpy's FMI headers "
                                    "and write a co-simulation + model-exchange FMU (FMI 2.0 or 3.0) that "
                                    "carries its sources.")
    b.add_argument("--output", "-o", default="Quadrotor.fmu", help="where to write the FMU (default: %(default)s)")
    b.add_argument("--fmi-version", type=int, choices=(2, 3),
                   help="FMI 2.0 or 3.0, co-simulation and model exchange (default: 2, read by the most tools)")
    b.set_defaults(func=_cmd_fmu_build)
    v = fsub.add_parser("validate", help="fmpy validation plus a short hover simulation",
                        description="Run fmpy's model-description validation and a 2 s hover; exit 1 on any problem, "
                                    "2 if PATH is not an FMU at all.")
    v.add_argument("path", nargs="?", help="the FMU (default: the cached build of the installed sources)")
    v.add_argument("--fmi-version", type=int, choices=(2, 3),
                   help="which cached build to validate when no path is given (default: 2)")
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
    r.add_argument("--controller", choices=("full", "parametrized", "both", "fmu"), default="both",
                   help="which MPC to run; fmu: the parametrized MPC exported as its own FMU, in the loop "
                        "with the plant FMU (default: %(default)s)")
    r.add_argument("--controller-fmu", help="with --controller fmu: this exported controller FMU "
                   "(default: export the scenario's into the cache)")
    r.add_argument("--solver", help="QP back-end, overriding the scenario: auto (native for the parametrized MPC, "
                   "daqp for the full), daqp, native, osqp, qpoases, qpoases_cold")
    r.add_argument("--out", help="result directory (default: out/<scenario name>)")
    r.add_argument("--fmu", help="plant FMU to use (default: the cached build of fmu_src/)")
    r.add_argument("--fmi-version", type=int, choices=(2, 3), default=None,
                   help="FMI version of the cached plant build (default: 2)")
    r.add_argument("--no-figures", action="store_true", help="write the CSV and JSON files only")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    r.add_argument("--jobs", "-j", type=int, help="2: a forked process flies the second controller meanwhile "
                   "(with one controller: loads matplotlib meanwhile) and then draws the figures; 1: all one "
                   "after the other, so no run's step times share the machine (default: 2 when figures are "
                   "drawn and, by the load average, a second core is idle; else 1)")
    r.add_argument("--timing", action="store_true", help="print where the wall time went (imports, setup, "
                   "flights and files, figures, each loop) on stderr")
    r.set_defaults(func=_cmd_run)

    ec = sub.add_parser("export-controller", help="export the scenario's MPC as an FMI 2.0 co-simulation FMU",
                        description="Generate C data from the configured MPC (its QP, first-move rows, limits) and "
                                    "compile ctrl_src/ (a dual active-set QP solver, the MPC step, an FMI 2.0 layer) "
                                    "into a co-simulation FMU with sources. Inputs: the 12 plant states and "
                                    "x_ref, y_ref, z_ref, psi_ref; outputs: omega1..4, status, iterations, slack.")
    ec.add_argument("scenario", help="packaged scenario name (e.g. paper) or path to a .toml file")
    ec.add_argument("--output", "-o", default="QuadMPC.fmu", help="where to write the FMU (default: %(default)s)")
    ec.add_argument("--controller", choices=("parametrized", "full"), default="parametrized",
                    help="which MPC of the scenario (default: %(default)s)")
    ec.add_argument("--fmu", help="plant FMU whose parameters the MPC uses (default: the cached build of fmu_src/)")
    ec.add_argument("--reference-table", action="store_true",
                    help="follow the scenario's references (embedded, sampled at tau_s) instead of the reference inputs")
    ec.add_argument("--predict-one-sample", action="store_true",
                    help="plan from the state predicted one sample ahead: for engines that apply each output one "
                         "sample later (parallel/Jacobi stepping)")
    ec.set_defaults(func=_cmd_export_controller)
    es = sub.add_parser("export-system", help="write plant FMU + controller FMU as an SSP 1.0 closed loop",
                        description="Write System.ssp: SystemStructure.ssd connecting the plant's 12 states to the "
                                    "controller and its 4 commands to the plant, both FMUs under resources/. The "
                                    "controller follows the scenario's references and compensates the one-sample "
                                    "delay of parallel stepping; run it at step tau_s.")
    es.add_argument("scenario", help="packaged scenario name (e.g. paper) or path to a .toml file")
    es.add_argument("--output", "-o", default="System.ssp", help="where to write the SSP (default: %(default)s)")
    es.add_argument("--controller", choices=("parametrized", "full"), default="parametrized",
                    help="which MPC of the scenario (default: %(default)s)")
    es.add_argument("--fmu", help="the plant FMU to package (default: the cached build of fmu_src/)")
    es.set_defaults(func=_cmd_export_system)

    pl = sub.add_parser("plot", help="redraw the figures of a result directory",
                        description="Redraw Figs. 2a, 2b, 3, 4 and 5 from the CSV files in DIR; exit 2 if DIR "
                                    "holds no readable result CSV or cannot take the figures.")
    pl.add_argument("dir", help="a directory written by quadmpc run")
    pl.set_defaults(func=_cmd_plot)

    c = sub.add_parser("compare", help="compare two result directories, CSVs or sweep tables "
                       "(exit 0 agree, 1 differ, 2 unusable)",
                       description="Per signal the largest |A - B| and when it occurs, the differences of the "
                                   "summary metrics, optionally a figure overlaying both. Two sweep tables "
                                   "(sweep.csv or their directories) are matched point by point by id: changed "
                                   "status or metrics. Timing columns are not compared. Exit status: 0 within "
                                   "tolerance, 1 differ, 2 unusable input.")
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
    sw.add_argument("--retry", metavar="STATUS,...", help="fly again the points whose last row has one of these "
                    "statuses (timeout, error, stopped; crashed points are always tried again)")
    sw.add_argument("--fmu", help="plant FMU to use (default: the cached build of fmu_src/)")
    sw.add_argument("--no-figures", action="store_true", help="write the table only")
    sw.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    sw.set_defaults(func=_cmd_sweep)

    be = sub.add_parser("bench", help="benchmark full vs parametrized MPC x back-ends against the paper",
                        description="Closed-loop per-iteration controller time (median, p99, max, mean, first) on "
                                    "the paper scenario for full and parametrized MPC with each back-end, qpOASES "
                                    "cold-started, CVXPY (optional extra 'bench'), the paper's figures and ratios.")
    be.add_argument("--quick", action="store_true", help="a short run (first 14 s of the scenario, few replays)")
    be.add_argument("--solvers", help=f"back-ends to run (default: {DEFAULT_BENCH_SOLVERS}; native left out "
                    "with a warning where it cannot be built)")
    be.add_argument("--out", default="out/bench", help="where bench.json and bench.csv go (default: %(default)s)")
    be.add_argument("--fmu", help="the FMU (default: the cached build of fmu_src/)")
    be.add_argument("--repeats", type=int, help="repeats of the step-vs-bare-solver replay (default: 3, quick 1)")
    be.add_argument("--agreement", action="store_true",
                    help="also re-solve all 200 closed-loop QPs with OSQP and DAQP (full and parametrized, "
                         "a few minutes) and check they agree within 1e-3 rad/s (exit 1 if not)")
    be.add_argument("--quiet", "-q", action="store_true", help="no progress messages")
    be.add_argument("--no-sweep", action="store_true", help="leave out the sweep throughput (points per minute with "
                    "1 and 2 local workers and a 2-worker Dask LocalCluster)")
    be.add_argument("--wall-only", action="store_true", help="only the full MPC's build at N = 200 and the wall "
                    "time of `quadmpc run paper` (subprocesses, --jobs 2 and 1 interleaved, --repeats each; "
                    "writes OUT/wall.json)")
    be.add_argument("--sweep-only", action="store_true", help="only the sweep throughput (writes "
                    "OUT/sweep_throughput.json)")
    be.set_defaults(func=_cmd_bench)

    ro = sub.add_parser("robustness", help="random closed-loop flights: exceptions, NaN, losses of control, violations",
                        description="Fly random flights (steps within +-20 m, forces <= 1 N, torques <= 0.01 N m, mass "
                                    "and inertia +-30 %%), alternating the parametrized and full MPC with the default "
                                    "offset-free loop, and print the counts. Exit 1 on an exception, a NaN or an "
                                    "unreported loss of control.")
    ro.add_argument("--flights", type=int, default=200, help="number of flights, 1 to 100000 (default: %(default)s)")
    ro.add_argument("--duration", type=float, default=20.0, help="seconds per flight (default: %(default)s)")
    ro.add_argument("--seed", type=int, default=1, help="random seed (default: %(default)s)")
    ro.add_argument("--out", help="also write the per-flight outcomes as JSON here")
    ro.add_argument("--fmu", help="the FMU (default: the cached build of fmu_src/)")
    ro.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    ro.set_defaults(func=_cmd_robustness)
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
    print(f"quadmpc: internal error: {type(exc).__name__}: {str(exc)[:200]} ({where}; please report it)",
          file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 success, 1 a failed run or check (differ, problems), 2 unusable input,
    130 / 143 interrupted by SIGINT / SIGTERM (results so far kept)."""
    from cosim.interrupts import SignalGuard

    one_blas_thread()
    import warnings

    warnings.formatwarning = lambda message, category, *args, **kwargs: f"quadmpc: warning: {message}\n"
    parser = build_parser()
    args = parser.parse_args(argv)
    with SignalGuard() as guard:
        try:
            return int(args.func(args) or 0)
        except UsageError as exc:
            print(f"quadmpc: error: {exc}", file=sys.stderr)
            return 2
        except Failure as exc:
            print(f"quadmpc: {exc}", file=sys.stderr)
            return 1
        except OSError as exc:  # a path the user gave that the system refuses (too long, no access, ...)
            if exc.filename is None:
                return _internal_error(exc)
            name = str(exc.filename)
            print(f"quadmpc: error: {name if len(name) <= 80 else name[:60] + '...'}: {exc.strerror or exc}",
                  file=sys.stderr)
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
    import gc

    gc.freeze()
    sys.exit(status)


if __name__ == "__main__":
    command()
