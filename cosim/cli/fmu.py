"""`quadmpc fmu build|validate|replay`: the plant FMU built from fmu_src/, validated, and replayed by fmpy."""

from __future__ import annotations

from pathlib import Path

from cosim.cli.common import Failure, UsageError, fmu_file, regular_output, tolerance, writable_dir


def _cmd_fmu_build(args) -> int:
    from cosim import fmu

    out = regular_output(Path(args.output), "--output")
    writable_dir(out.parent, "--output")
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

    path = fmu_file(args.path, "validate", fmi_version=args.fmi_version)
    problems = fmu.validate(path)
    for p in problems:
        print(f"problem: {p}")
    print(f"{path}: {'no problems found' if not problems else f'{len(problems)} problem(s)'}")
    return 1 if problems else 0


def _cmd_fmu_replay(args) -> int:
    from cosim.compare import CompareError, replay_with_fmpy

    run = Path(args.run_csv)
    if not run.is_file():
        raise UsageError(f"{run}: no such result CSV")
    tolerance(args.atol, "--atol")
    fmu_path = fmu_file(args.fmu)
    work = writable_dir(Path(args.work), "--work")
    try:
        worst = replay_with_fmpy(run, fmu_path, work)
    except CompareError as exc:
        raise UsageError(str(exc)) from None
    ok = worst <= args.atol
    print(
        f"fmpy simulate replay of {run}: largest state difference {worst:.3g} "
        f"({'within' if ok else 'beyond'} {args.atol:g})"
    )
    return 0 if ok else 1


def add_parser(sub) -> None:
    f = sub.add_parser(
        "fmu",
        help="build or validate the quadrotor plant FMU",
        description="Build the plant FMU from fmu_src/ or validate an FMU.",
    )
    fsub = f.add_subparsers(dest="fmu_command", metavar="ACTION", required=True)
    b = fsub.add_parser(
        "build",
        help="compile fmu_src/ into Quadrotor.fmu (binary and sources)",
        description="Generate the variable files from fmu_src/variables.py, compile the C "
        "plant with -std=c99 -O2 -Wall -Wextra -Werror against fmpy's FMI headers "
        "and write a co-simulation + model-exchange FMU (FMI 2.0 or 3.0) that "
        "carries its sources.",
    )
    b.add_argument("--output", "-o", default="Quadrotor.fmu", help="where to write the FMU (default: %(default)s)")
    b.add_argument(
        "--fmi-version",
        type=int,
        choices=(2, 3),
        help="FMI 2.0 or 3.0, co-simulation and model exchange (default: 2, read by the most tools)",
    )
    b.set_defaults(func=_cmd_fmu_build)
    v = fsub.add_parser(
        "validate",
        help="fmpy validation plus a short hover simulation",
        description="Run fmpy's model-description validation and a 2 s hover; exit 1 on any problem, "
        "2 if PATH is not an FMU at all.",
    )
    v.add_argument("path", nargs="?", help="the FMU (default: the cached build of the installed sources)")
    v.add_argument(
        "--fmi-version",
        type=int,
        choices=(2, 3),
        help="which cached build to validate when no path is given (default: 2)",
    )
    v.set_defaults(func=_cmd_fmu_validate)
    rp = fsub.add_parser(
        "replay",
        help="replay a run's rotor commands through `fmpy simulate` and compare states",
        description="Write RUN_CSV's commands as an fmpy input file, simulate the FMU with the "
        "fmpy command line (another master) and compare the 12 states with the run's.",
    )
    rp.add_argument("run_csv", help="full.csv or parametrized.csv written by quadmpc run")
    rp.add_argument("--fmu", help="the FMU (default: the cached build of fmu_src/)")
    rp.add_argument("--work", default="replay", help="directory for the input and output files (default: %(default)s)")
    rp.add_argument("--atol", type=float, default=1e-9, help="allowed state difference (default: %(default)g)")
    rp.set_defaults(func=_cmd_fmu_replay)
