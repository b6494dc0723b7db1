"""`quadmpc run`: fly a scenario with the full and/or parametrized MPC (or the controller FMU),
write the CSVs, summary.json and the figures."""

from __future__ import annotations

import os
import sys
import time
import traceback
from pathlib import Path

from cosim.cli.common import (
    Progress,
    UsageError,
    fmu_file,
    native_available,
    writable_dir,
)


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
        print(
            f"timing [s, {processes} process{'es' if processes > 1 else ''}]: "
            + ", ".join(f"{k} {v:.3f}" for k, v in parts),
            file=sys.stderr,
        )


def _fly_each(sc, fmu_path: Path, kinds: list[str], args, writer, side=None) -> bool:
    """Fly the controllers in turn, each result on disk (via `writer`) before the next is set up;
    every controller is flown whatever became of the one before (lost, stopped, failed to build).
    Returns True if a run failed or stopped; a signal (even one the master absorbed to keep its
    partial run) is raised again as KeyboardInterrupt once the results so far are written. With
    `side` (a Sidecar) the last controller is flown by the forked child meanwhile: its result is
    collected in the same order, so the files are those of the runs one after the other."""
    import numpy as np

    from cosim import interrupts
    from cosim.build import run_scenario
    from cosim.scenario import ScenarioError
    from cosim.sidecar import SidecarError, SidecarInterrupted

    failed = False
    for kind in kinds:
        progress = Progress(kind, enabled=not args.quiet and sys.stderr.isatty())
        try:
            if side is not None and len(kinds) == 2 and kind == kinds[-1]:
                res = side.result()
            elif kind == "fmu":
                res = _run_controller_fmu(fmu_path, sc, args.controller_fmu, progress)
            else:
                res = run_scenario(fmu_path, sc, kind, solver=args.solver, progress=progress)
        except SidecarInterrupted as exc:  # a signal reached the child too: keep its partial run
            if exc.args and exc.args[0] is not None:
                writer.add(exc.args[0])
            raise KeyboardInterrupt from None
        except (KeyboardInterrupt, UsageError):
            progress.end_line()
            raise
        except Exception as exc:  # outside the loop (building the controller): keep the cause
            forked = isinstance(exc, SidecarError)  # the child's text already names the type
            if not forked and (
                isinstance(exc, ScenarioError) or (sc.model and isinstance(exc, (np.linalg.LinAlgError, ValueError)))
            ):
                progress.end_line()  # the scenario's own values, not a failure of the program: exit 2
                if isinstance(exc, ScenarioError):
                    raise UsageError(str(exc)) from None
                raise UsageError(
                    f"{sc.source}: {', '.join(f'model.{k}' for k in sc.model)}: the {kind} controller "
                    f"cannot be built on this model ({type(exc).__name__}: {exc})"
                ) from None
            what = str(exc) if forked else f"{type(exc).__name__}: {exc}"
            log = writer.add_error(kind, f"{kind}: {what}\n\n{exc.log if forked else traceback.format_exc()}")
            print(f"quadmpc: {kind} run failed before its first step: {what} (traceback in {log})", file=sys.stderr)
            failed = True
            continue
        progress.end_line()
        writer.add(res)
        if interrupts.received() is not None:
            raise KeyboardInterrupt
        if not res.completed:
            print(f"quadmpc: {kind} run stopped at t = {res.stop_time:g} s: {res.stop_reason}", file=sys.stderr)
            if res.traceback:
                print(f"quadmpc: traceback in {writer.error_log(kind)}", file=sys.stderr)
            failed = True
    return failed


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
    jobs = args.jobs if args.jobs is not None else (2 if figures and _usable_cores() >= 2 and _idle_cores() >= 1 else 1)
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

            if args.solver not in (*SOLVERS, "auto"):  # auto: MPCConfig's default (controller.mpc.AUTO_SOLVER)
                raise UsageError(f"--solver {args.solver!r} is not known (choose one of: auto, {', '.join(SOLVERS)})")
        if args.fmu and args.fmi_version is not None:
            raise UsageError("--fmi-version chooses the cached build; with --fmu the FMU's own version is used")
        fmu_path = fmu_file(args.fmu, fmi_version=args.fmi_version)
        check_physics(sc, fmu_path)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    out = writable_dir(Path(args.out) if args.out else Path("out") / sc.name, "--out")
    kinds = ["full", "parametrized"] if args.controller == "both" else [args.controller]
    try:
        native = "native" in {sc.mpc_config(k, args.solver).solver for k in kinds if k != "fmu"}  # auto resolved
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    if native:
        native_available()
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
            job = dict(
                out=out,
                angle_limit_deg=results[0].config["angle_limit_deg"],
                rotor_limits=results[0].config.get("rotor_limits"),
            )
            if side is None or not side.draw(**job):  # drawn here if the child could not: its error shows
                from cosim.figures import (
                    plot_results,  # matplotlib only when figures are drawn
                )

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
    from cosim.results import verdict_text

    verdicts = []
    for kind, s in summary.get("controllers", {}).items():
        verdicts.append(s.get("verdict"))
        print(
            verdict_text(f"{kind:>13}", s.get("verdict", "stopped"), s.get("violations", []), s.get("stop_reason", ""))
        )
        if s.get("steps", 0) == 0:
            continue
        st = s["step_time_s"]
        print(
            f"{'':>13}  max |phi| {s['max_abs_phi_deg']:.4f} deg, max |theta| {s['max_abs_theta_deg']:.4f} deg, "
            f"rotors {s['min_rotor_speed']:.1f}..{s['max_rotor_speed']:.1f} rad/s, step time median "
            f"{st['median'] * 1e6:.1f} us, p99 {st['p99'] * 1e6:.1f} us, max {st['max'] * 1e6:.1f} us"
        )
    print(f"wrote {out}/ ({', '.join(sorted(p.name for p in out.iterdir() if not p.name.startswith('.')))})")
    return exit_status(failed or bool(writer.fallback_reason), verdicts)


EXIT_VIOLATIONS = 3  # every run completed, but one went beyond its angle limit plus the tolerance


def exit_status(failed: bool, verdicts: list[str | None]) -> int:
    """`quadmpc run`'s exit status: 1 a run lost, stopped or failed (or the files went elsewhere), else
    EXIT_VIOLATIONS (3) when a run completed with violations, else 0 (2: unusable input, before any run)."""
    if failed or any(v in ("lost", "stopped") for v in verdicts):
        return 1
    return EXIT_VIOLATIONS if "completed with violations" in verdicts else 0


def _run_controller_fmu(fmu_path, sc, controller_fmu, bar):
    """The parametrized MPC as its own FMU in the loop (exported into the cache unless given)."""
    from cosim.export import ExportError
    from cosim.export.runtime import ControllerFMUError, run_scenario_fmu

    try:
        return run_scenario_fmu(fmu_path, sc, controller_fmu=controller_fmu, progress=bar)
    except (ExportError, ControllerFMUError) as exc:
        raise UsageError(f"--controller fmu: {exc}") from None


def add_parser(sub) -> None:
    r = sub.add_parser(
        "run",
        help="co-simulate a scenario with the full and/or parametrized MPC",
        description="Run a scenario (a packaged name such as 'paper', or a TOML file) on the "
        "plant FMU and write <controller>.csv, summary.json and the paper's figures. "
        "Each run's verdict: completed, completed with violations (an angle beyond its "
        "limit + 0.05 deg: how far and when), lost (a loss of control) or stopped. "
        "Exit status: 0 all completed within the limits, 3 all completed but with "
        "violations, 1 a run lost, stopped or failed, 2 unusable input.",
    )
    r.add_argument("scenario", help="packaged scenario name (e.g. paper) or path to a .toml file")
    r.add_argument(
        "--controller",
        choices=("full", "parametrized", "both", "fmu"),
        default="both",
        help="which MPC to run; fmu: the parametrized MPC exported as its own FMU, in the loop "
        "with the plant FMU (default: %(default)s)",
    )
    r.add_argument(
        "--controller-fmu",
        help="with --controller fmu: this exported controller FMU (default: export the scenario's into the cache)",
    )
    r.add_argument(
        "--solver",
        help="QP back-end, overriding the scenario: auto (native for the parametrized MPC, "
        "daqp for the full), daqp, native, osqp, qpoases, qpoases_cold",
    )
    r.add_argument("--out", help="result directory (default: out/<scenario name>)")
    r.add_argument("--fmu", help="plant FMU to use (default: the cached build of fmu_src/)")
    r.add_argument(
        "--fmi-version",
        type=int,
        choices=(2, 3),
        default=None,
        help="FMI version of the cached plant build (default: 2)",
    )
    r.add_argument("--no-figures", action="store_true", help="write the CSV and JSON files only")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    r.add_argument(
        "--jobs",
        "-j",
        type=int,
        help="2: a forked process flies the second controller meanwhile "
        "(with one controller: loads matplotlib meanwhile) and then draws the figures; 1: all one "
        "after the other, so no run's step times share the machine (default: 2 when figures are "
        "drawn and, by the load average, a second core is idle; else 1)",
    )
    r.add_argument(
        "--timing",
        action="store_true",
        help="print where the wall time went (imports, setup, flights and files, figures, each loop) on stderr",
    )
    r.set_defaults(func=_cmd_run)
