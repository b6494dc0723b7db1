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
    from cosim.master import MasterAlgorithm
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
        master = MasterAlgorithm(fmu_path, sc, kind, solver=args.solver,
                                 progress=Progress(kind, enabled=not args.quiet and sys.stderr.isatty()))
        res = master.run()
        results.append(res)
        if not res.completed:
            failed = True
            print(f"quadmpc: {kind} run stopped at t = {res.stop_time:g} s: {res.stop_reason}", file=sys.stderr)
            break
    summary = write_results(results, out, fmu_path)
    files = []
    if not args.no_figures and any(len(r) for r in results):
        files = plot_results(out, angle_limit_deg=results[0].config["angle_limit_deg"],
                             omega_max=results[0].config["u_max"])
    for kind, s in summary["controllers"].items():
        if s.get("steps", 0) == 0:
            continue
        st = s["step_time_s"]
        print(f"{kind:>13}: max |phi| {s['max_abs_phi_deg']:.4f} deg, max |theta| {s['max_abs_theta_deg']:.4f} deg, "
              f"rotors {s['min_rotor_speed']:.1f}..{s['max_rotor_speed']:.1f} rad/s, step time median "
              f"{st['median'] * 1e6:.1f} us, p99 {st['p99'] * 1e6:.1f} us, max {st['max'] * 1e6:.1f} us")
    print(f"wrote {out}/ ({', '.join(sorted(p.name for p in out.iterdir()))})")
    del files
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

    r = sub.add_parser("run", help="co-simulate a scenario with the full and/or parametrized MPC",
                       description="Run a scenario (a packaged name such as 'paper', or a TOML file) on the "
                                   "plant FMU and write <controller>.csv, summary.json and the paper's figures.")
    r.add_argument("scenario", help="packaged scenario name (e.g. paper) or path to a .toml file")
    r.add_argument("--controller", choices=("full", "parametrized", "both"), default="both",
                   help="which MPC to run (default: %(default)s)")
    r.add_argument("--solver", help="QP back-end, overriding the scenario: daqp, osqp, qpoases, qpoases_cold, "
                                    "hpipm, proxqp, highs")
    r.add_argument("--out", help="result directory (default: out/<scenario name>)")
    r.add_argument("--fmu", help="plant FMU to use (default: the cached build of fmu_src/)")
    r.add_argument("--no-figures", action="store_true", help="write the CSV and JSON files only")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_run)

    pl = sub.add_parser("plot", help="redraw the figures of a result directory",
                        description="Redraw Figs. 2a, 2b, 3, 4 and 5 from the CSV files in DIR.")
    pl.add_argument("dir", help="a directory written by quadmpc run")
    pl.set_defaults(func=_cmd_plot)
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
