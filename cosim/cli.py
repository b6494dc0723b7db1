"""quadmpc: build and validate the plant FMU, run scenarios, plot, compare and benchmark."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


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
    from cosim.figures import plot_results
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
    if args.controller_fmu and args.controller != "fmu":
        raise UsageError("--controller-fmu needs --controller fmu")
    if args.controller_fmu and not Path(args.controller_fmu).is_file():
        raise UsageError(f"--controller-fmu: {args.controller_fmu}: no such file")
    for kind in kinds:
        bar = Progress(kind, enabled=not args.quiet and sys.stderr.isatty())
        if kind == "fmu":
            res = _run_controller_fmu(fmu_path, sc, args.controller_fmu, bar)
        else:
            res = run_scenario(fmu_path, sc, kind, solver=args.solver, progress=bar)
        results.append(res)
        if not res.completed:
            failed = True
            print(f"quadmpc: {kind} run stopped at t = {res.stop_time:g} s: {res.stop_reason}", file=sys.stderr)
            break
    summary = write_results(results, out, fmu_path)
    if not args.no_figures and any(len(r) and r.controller in ("full", "parametrized") for r in results):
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


def _run_controller_fmu(fmu_path, sc, controller_fmu, bar):
    """The parametrized MPC as its own FMU in the loop (exported into the cache unless given)."""
    from cosim.build import run_scenario_fmu
    from cosim.export import ExportError

    try:
        return run_scenario_fmu(fmu_path, sc, controller_fmu=controller_fmu, progress=bar)
    except ExportError as exc:
        raise UsageError(f"--controller fmu: {exc}") from None


def _load_for_export(args):
    from cosim import fmu
    from cosim.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    return sc, fmu.ensure_fmu(args.fmu)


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
    from cosim.compare import CompareError, compare_runs, compare_summaries, overlay_figure, update_baseline

    a, b = Path(args.a), Path(args.b)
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
    report = run_bench(fmu.ensure_fmu(args.fmu), quick=args.quick, solvers=solvers,
                       log=(lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr)))
    print(table(report))
    out = Path(args.out)
    for p in write_report(report, out):
        print(f"wrote {p}")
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
    r.add_argument("--controller", choices=("full", "parametrized", "both", "fmu"), default="both",
                   help="which MPC to run; fmu: the parametrized MPC exported as its own FMU, in the loop "
                        "with the plant FMU (default: %(default)s)")
    r.add_argument("--controller-fmu", help="with --controller fmu: this exported controller FMU "
                   "(default: export the scenario's into the cache)")
    r.add_argument("--solver", help="QP back-end, overriding the scenario: daqp, osqp, qpoases, qpoases_cold")
    r.add_argument("--out", help="result directory (default: out/<scenario name>)")
    r.add_argument("--fmu", help="plant FMU to use (default: the cached build of fmu_src/)")
    r.add_argument("--no-figures", action="store_true", help="write the CSV and JSON files only")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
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
                        description="Redraw Figs. 2a, 2b, 3, 4 and 5 from the CSV files in DIR.")
    pl.add_argument("dir", help="a directory written by quadmpc run")
    pl.set_defaults(func=_cmd_plot)

    c = sub.add_parser("compare", help="compare two result directories or CSVs (exit 0 agree, 1 differ, 2 unusable)",
                       description="Per signal the largest |A - B| and when it occurs, the differences of the "
                                   "summary metrics, optionally a figure overlaying both. Timing columns are not "
                                   "compared. Exit status: 0 within tolerance, 1 differ, 2 unusable input.")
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

    be = sub.add_parser("bench", help="benchmark full vs parametrized MPC x back-ends against the paper",
                        description="Closed-loop per-iteration controller time (median, p99, max, mean, first) on "
                                    "the paper scenario for full and parametrized MPC with each back-end, qpOASES "
                                    "cold-started, CVXPY (optional extra 'bench'), the paper's figures and ratios.")
    be.add_argument("--quick", action="store_true", help="a short run (first 14 s of the scenario, few replays)")
    be.add_argument("--solvers", default="daqp,qpoases,osqp", help="back-ends to run (default: %(default)s)")
    be.add_argument("--out", default="out/bench", help="where bench.json and bench.csv go (default: %(default)s)")
    be.add_argument("--fmu", help="the FMU (default: the cached build of fmu_src/)")
    be.add_argument("--quiet", "-q", action="store_true", help="no progress messages")
    be.set_defaults(func=_cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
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
