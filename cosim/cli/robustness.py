"""`quadmpc robustness`: random closed-loop flights and their outcome counts."""
from __future__ import annotations

import sys
from pathlib import Path

from cosim.cli.common import Progress, UsageError

MAX_FLIGHTS = 100_000


def _cmd_robustness(args) -> int:
    import json

    from cosim import fmu
    from cosim.bench.robustness import format_counts, run_flights

    if not 1 <= args.flights <= MAX_FLIGHTS:  # outcomes are kept in memory; larger campaigns: quadmpc sweep
        raise UsageError(f"--flights = {args.flights}: must be in [1, {MAX_FLIGHTS}] (larger campaigns: quadmpc sweep)")
    if not (2.0 < args.duration <= 600.0) or abs(args.duration / 0.05 - round(args.duration / 0.05)) > 1e-9:
        raise UsageError(f"--duration = {args.duration}: must be in (2, 600] s and a multiple of 0.05 s")
    rep = run_flights(fmu.ensure_fmu(args.fmu), n=args.flights, duration=args.duration, seed=args.seed,
                      progress=Progress("flights", enabled=not args.quiet and sys.stderr.isatty()),
                      airframes=not args.no_airframes)
    counts = rep.counts()
    print(format_counts(counts))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"counts": counts, "flights": [vars(f) for f in rep.flights]}, indent=2,
                                  default=lambda v: None))
        print(f"wrote {out}")
    return 1 if counts["exceptions"] or counts["nan"] or counts["losses_of_control_unreported"] else 0


def add_parser(sub) -> None:
    ro = sub.add_parser("robustness", help="random closed-loop flights: exceptions, NaN, losses of control, violations",
                        description="Fly random flights (steps within +-20 m, forces <= 1 N, torques <= 0.01 N m, mass "
                                    "and inertia +-30 %%), alternating the parametrized and full MPC with the default "
                                    "offset-free loop, then six fixed airframes off the model (mass and inertia +-30 "
                                    "%%, lighter and heavier, issue 17's flight) with both, and print each run's "
                                    "verdict (completed, completed with violations, lost, stopped) per group and "
                                    "controller. Exit 1 on an exception, a NaN or an unreported loss of control.")
    ro.add_argument("--flights", type=int, default=200, help="number of flights, 1 to 100000 (default: %(default)s)")
    ro.add_argument("--duration", type=float, default=20.0, help="seconds per flight (default: %(default)s)")
    ro.add_argument("--seed", type=int, default=1, help="random seed (default: %(default)s)")
    ro.add_argument("--out", help="also write the per-flight outcomes as JSON here")
    ro.add_argument("--no-airframes", action="store_true", help="the random flights only (no fixed airframes, "
                    "which fly 20 s each whatever --duration says)")
    ro.add_argument("--fmu", help="the FMU (default: the cached build of fmu_src/)")
    ro.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    ro.set_defaults(func=_cmd_robustness)
