"""`quadmpc bench`: the benchmarks (cosim.bench) from the command line."""

from __future__ import annotations

import sys
from pathlib import Path

from cosim.cli.common import UsageError, fmu_file, native_available, writable_dir

DEFAULT_BENCH_SOLVERS = "daqp,native,qpoases,osqp"
MAX_REPEATS = 1000  # a repeat is seconds per solver: more is hours, not a benchmark


def _cmd_bench(args) -> int:
    from cosim.bench import run_bench, table, write_report

    solvers = tuple(s.strip() for s in (args.solvers or DEFAULT_BENCH_SOLVERS).split(","))
    from controller.solvers import SOLVERS

    for s in solvers:
        if s not in SOLVERS:
            raise UsageError(f"--solvers: {s!r} is not known (choose from {', '.join(SOLVERS)})")
    if "daqp" not in solvers:
        raise UsageError("--solvers must include daqp: it is the reference the ratios are taken against")
    if args.repeats is not None and not 1 <= args.repeats <= MAX_REPEATS:
        raise UsageError(
            f"--repeats {args.repeats}: must be in [1, {MAX_REPEATS}] (each repeat replays the "
            "paper scenario's steps for every solver)"
        )
    if "native" in solvers and args.solvers is None:  # by default: left out, with a warning, where it cannot build
        from controller import native

        why = native.available()
        if why is not None:
            native.fall_back("quadmpc bench: the native solver's rows are left out", why)
            solvers = tuple(s for s in solvers if s != "native")
    if "native" in solvers:
        native_available()
    fmu_path = fmu_file(args.fmu)
    out = writable_dir(Path(args.out), "--out")  # checked before the long part
    log = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr))
    if args.sweep_only:
        import json

        from cosim.bench import machine, sweep_lines, sweep_throughput

        report = {"sweep": sweep_throughput(fmu_path, quick=args.quick, log=log), "machine": machine()}
        print("\n".join(sweep_lines(report)[1:]))
        (out / "sweep_throughput.json").write_text(json.dumps(report, indent=2))
        print(f"wrote {out / 'sweep_throughput.json'}")
        return 0
    if args.ltv_only:
        import json

        from cosim.bench import machine, table
        from cosim.bench.ltv import ltv_rows
        from cosim.scenario import load_scenario

        rows, ratios = ltv_rows(fmu_path, load_scenario("paper"), quick=args.quick, log=log)
        report = {"paper": [], "rows": rows, "ratios": ratios, "machine": machine()}
        print(table(report))
        (out / "ltv.json").write_text(json.dumps(report, indent=2))
        print(f"wrote {out / 'ltv.json'}")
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
    report = run_bench(
        fmu_path,
        quick=args.quick,
        solvers=solvers,
        repeats=args.repeats,
        agreement=args.agreement,
        log=log,
        ltv=not args.no_ltv,
    )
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


def add_parser(sub) -> None:
    be = sub.add_parser(
        "bench",
        help="benchmark full vs parametrized MPC x back-ends against the paper",
        description="Closed-loop per-iteration controller time (median, p99, max, mean, first) on "
        "the paper scenario for full and parametrized MPC with each back-end, qpOASES "
        "cold-started, CVXPY (optional extra 'bench'), the paper's figures and ratios.",
    )
    be.add_argument("--quick", action="store_true", help="a short run (first 14 s of the scenario, few replays)")
    be.add_argument(
        "--solvers",
        help=f"back-ends to run (default: {DEFAULT_BENCH_SOLVERS}; native left out "
        "with a warning where it cannot be built)",
    )
    be.add_argument("--out", default="out/bench", help="where bench.json and bench.csv go (default: %(default)s)")
    be.add_argument("--fmu", help="the FMU (default: the cached build of fmu_src/)")
    be.add_argument(
        "--repeats", type=int, help="repeats of the step-vs-bare-solver replay, 1 to 1000 (default: 3, quick 1)"
    )
    be.add_argument(
        "--agreement",
        action="store_true",
        help="also re-solve all 200 closed-loop QPs with OSQP and DAQP (full and parametrized, "
        "a few minutes) and check they agree within 1e-3 rad/s (exit 1 if not)",
    )
    be.add_argument("--quiet", "-q", action="store_true", help="no progress messages")
    be.add_argument(
        "--no-sweep",
        action="store_true",
        help="leave out the sweep throughput (points per minute with "
        "1 and 2 local workers and a 2-worker Dask LocalCluster)",
    )
    be.add_argument(
        "--wall-only",
        action="store_true",
        help="only the full MPC's build at N = 200 and the wall "
        "time of `quadmpc run paper` (subprocesses, --jobs 2 and 1 interleaved, --repeats each; "
        "writes OUT/wall.json)",
    )
    be.add_argument(
        "--sweep-only", action="store_true", help="only the sweep throughput (writes OUT/sweep_throughput.json)"
    )
    be.add_argument("--no-ltv", action="store_true", help='leave out the rows of prediction = "ltv"')
    be.add_argument(
        "--ltv-only",
        action="store_true",
        help='only the rows of prediction = "ltv" beside "hover" '
        "(paper scenario and the figure-eight, both controllers; the LTV step's CPU time; one IPOPT "
        "solve beside one real-time iteration; writes OUT/ltv.json)",
    )
    be.set_defaults(func=_cmd_bench)
