"""quadmpc: build and validate the plant FMU, run scenarios, plot, compare and benchmark."""
from __future__ import annotations

import argparse
import sys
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
