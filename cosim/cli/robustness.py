"""`quadmpc robustness`: random closed-loop flights and their outcome counts."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from cosim.cli.common import Progress, UsageError, fmu_file, regular_output, writable_dir

MAX_FLIGHTS = 100_000
MAX_SEED = 2**63 - 1


def _out_file(arg: str) -> Path:
    """--out: a file (not a directory) in a folder that exists or can be made, and takes files."""
    out = regular_output(Path(arg), "--out")
    if out.is_dir():
        raise UsageError(f"--out {out}: is a directory (give a file name, e.g. {out / 'robustness.json'})")
    writable_dir(out.parent, f"--out {out}: its folder")
    return out


def _cmd_robustness(args) -> int:
    import json

    from cosim.bench.robustness import format_counts, run_flights
    from cosim.results import _atomic

    if not 1 <= args.flights <= MAX_FLIGHTS:  # outcomes are kept in memory; larger campaigns: quadmpc sweep
        raise UsageError(f"--flights = {args.flights}: must be in [1, {MAX_FLIGHTS}] (larger campaigns: quadmpc sweep)")
    if not (2.0 < args.duration <= 600.0) or abs(args.duration / 0.05 - round(args.duration / 0.05)) > 1e-9:
        raise UsageError(f"--duration = {args.duration}: must be in (2, 600] s and a multiple of 0.05 s")
    if not 0 <= args.seed <= MAX_SEED:
        raise UsageError(f"--seed = {args.seed}: must be an integer in [0, 2^63 - 1]")
    out = _out_file(args.out) if args.out else None  # before any flight: their outcomes go there
    fmu_path = fmu_file(args.fmu)  # the plant FMU (or the cached build), checked
    rep = run_flights(
        fmu_path,
        n=args.flights,
        duration=args.duration,
        seed=args.seed,
        progress=Progress("flights", enabled=not args.quiet and sys.stderr.isatty()),
        airframes=not args.no_airframes,
    )
    counts = rep.counts()
    print(format_counts(counts))
    failed = bool(counts["exceptions"] or counts["nan"] or counts["losses_of_control_unreported"])
    if out is not None:
        text = json.dumps(
            {"counts": counts, "flights": [vars(fl) for fl in rep.flights]}, indent=2, default=lambda v: None
        )
        try:
            with _atomic(out) as f:
                f.write(text)
        except OSError as exc:  # the flights are done: keep their outcomes somewhere
            import tempfile

            fd, spare = tempfile.mkstemp(prefix="quadmpc-robustness-", suffix=".json")
            with os.fdopen(fd, "w") as f:
                f.write(text)
            print(
                f"quadmpc: cannot write --out {out} ({exc.strerror or exc}); the outcomes are in {spare}",
                file=sys.stderr,
            )
            return 1
        print(f"wrote {out}")
    return 1 if failed else 0


def add_parser(sub) -> None:
    ro = sub.add_parser(
        "robustness",
        help="random closed-loop flights: exceptions, NaN, losses of control, violations",
        description="Fly random flights (steps within +-20 m, forces <= 1 N, torques <= 0.01 N m, mass "
        "and inertia +-30 %%), alternating the parametrized and full MPC with the default "
        "offset-free loop, then six fixed airframes off the model (mass and inertia +-30 "
        "%%, lighter and heavier, issue 17's flight) with both, and print each run's "
        "verdict (completed, completed with violations, lost, stopped) per group and "
        "controller. Exit 1 on an exception, a NaN or an unreported loss of control.",
    )
    ro.add_argument("--flights", type=int, default=200, help="number of flights, 1 to 100000 (default: %(default)s)")
    ro.add_argument("--duration", type=float, default=20.0, help="seconds per flight (default: %(default)s)")
    ro.add_argument("--seed", type=int, default=1, help="random seed, 0 to 2^63 - 1 (default: %(default)s)")
    ro.add_argument("--out", help="also write the per-flight outcomes as JSON here")
    ro.add_argument(
        "--no-airframes",
        action="store_true",
        help="the random flights only (no fixed airframes, which fly 20 s each whatever --duration says)",
    )
    ro.add_argument("--fmu", help="the FMU (default: the cached build of fmu_src/)")
    ro.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    ro.set_defaults(func=_cmd_robustness)
