"""Benchmark rows: per-iteration controller time of full and parametrized MPC x each back-end in
closed loop on the FMU, the step against a bare solve of the same QP, qpOASES cold-started (the
paper's setting), the full QP as a typical CVXPY user writes it, the controller FMU in a C host,
the estimator's cost, build and wall times, and the plant's own cost per step.

Timings are medians, p99 and max of many iterations; nothing here is a pass/fail test."""
from __future__ import annotations

import json
import os
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from controller import MPC
from controller.offset_free import from_virtual, to_virtual
from cosim.build import build_controller, run_scenario
from cosim.master import RunResult
from cosim.results import timing_stats
from cosim.scenario import Scenario


def _fmt(v, unit="s"):
    if v is None:
        return "-"
    if unit == "s":
        return f"{v * 1e6:.1f} us" if v < 1e-3 else (f"{v * 1e3:.2f} ms" if v < 1 else f"{v:.2f} s")
    return f"{v:.3g}"


def _stats(v: np.ndarray) -> dict:
    """results.timing_stats with an _s suffix, plus the first (cold) iteration and the count."""
    return {**{f"{k}_s": x for k, x in timing_stats(v).items()}, "first_s": float(v[0]), "n": int(len(v))}


def closed_loop_row(res: RunResult, case: str) -> dict:
    row = {"case": case, "controller": res.controller, "solver": res.solver, "mode": "closed loop",
           "n_variables": res.n_variables, **_stats(res.step_time),
           "solver_median_s": float(np.median(res.solve_time)), "iterations_mean": float(np.mean(res.iterations)),
           "iterations_max": int(np.max(res.iterations)), "wall_s": res.wall_time,
           "real_time_factor": float(len(res) * res.scenario.tau_s / res.wall_time),
           "plant_median_s": float(np.median(res.plant_time)),
           "controller_share": float(np.sum(res.step_time) / res.wall_time),
           "fallbacks": int(np.count_nonzero(res.fallback)), "completed": res.completed}
    return row


def replay_row(mpc: MPC, ref_run: RunResult, idx: np.ndarray, case: str, controller: str) -> dict:
    """Re-solve the QPs at states the reference run visited (for back-ends too slow to fly the
    whole scenario); also the largest |u0 - u0_reference|."""
    times, diffs, iters, fails = [], [], [], 0
    for k in idx:
        u = mpc.step(ref_run.x[k], ref_run.ref[k], u_prev=ref_run.u[k - 1] if k > 0 else mpc.lin.u_eq)
        times.append(mpc.last.step_time)
        iters.append(mpc.last.iterations)
        fails += not mpc.last.ok
        diffs.append(float(np.max(np.abs(u - ref_run.u[k]))))
    return {"case": case, "controller": controller, "solver": mpc.config.solver, "mode": f"{len(idx)} replayed QPs",
            "n_variables": mpc.n_variables, **_stats(np.array(times)), "iterations_mean": float(np.mean(iters)),
            "iterations_max": int(np.max(iters)), "fallbacks": fails, "max_u0_diff": float(np.max(diffs))}


class CvxpyFullMPC:
    """The full QP the way a typical Python user writes it: CVXPY with Parameters, states as
    variables, solved by OSQP, warm-started. Same cost and constraints (hard angles)."""

    def __init__(self, mpc: MPC):
        import cvxpy as cp

        lin, N = mpc.lin, mpc.N
        self.lin, self.mpc = lin, mpc
        self.x0 = cp.Parameter(12)
        self.yr = cp.Parameter(4)
        self.up = cp.Parameter(4)
        X = cp.Variable((N + 1, 12))
        V = cp.Variable((N, 4))
        Wy = np.diag(np.sqrt(mpc.config.Q_y))   # ||W e||^2 = e' Q e, and DPP-compliant
        Wu = np.diag(np.sqrt(mpc.config.Q_u))
        lim = np.radians(mpc.config.angle_limit_deg - mpc.config.angle_backoff_deg)
        cons = [X[0] == self.x0]
        cost = 0
        for i in range(N):
            cons.append(X[i + 1] == lin.A @ X[i] + lin.B @ V[i])
            cost += cp.sum_squares(Wy @ (X[i + 1][[0, 2, 4, 10]] - self.yr)) + cp.sum_squares(Wu @ V[i])
        cons += [cp.abs(X[1:, 6]) <= lim, cp.abs(X[1:, 8]) <= lim,
                 V >= mpc.u_min - lin.u_eq[0], V <= mpc.u_max - lin.u_eq[0],
                 V[0] - self.up <= mpc.delta_max, V[0] - self.up >= mpc.delta_min,
                 V[1:] - V[:-1] <= mpc.delta_max, V[1:] - V[:-1] >= mpc.delta_min]
        self.V = V
        self.prob = cp.Problem(cp.Minimize(cost), cons)
        self.cp = cp

    def step(self, xi, y_ref, u_prev) -> tuple[np.ndarray, float, bool]:
        t0 = time.perf_counter()
        self.x0.value = np.asarray(xi) - self.lin.x_eq
        self.yr.value = np.asarray(y_ref) - self.lin.x_eq[[0, 2, 4, 10]]
        self.up.value = np.asarray(u_prev) - self.lin.u_eq
        with warnings.catch_warnings():  # "solution may be inaccurate" is counted, not printed
            warnings.simplefilter("ignore")
            self.prob.solve(solver=self.cp.OSQP, warm_start=True)  # as a typical user calls it: defaults
        dt = time.perf_counter() - t0
        ok = self.prob.status == "optimal" and self.V.value is not None
        u = self.lin.u_eq + (self.V.value[0] if ok else 0.0)
        return u, dt, ok


def cvxpy_row(mpc: MPC, ref_run: RunResult, idx: np.ndarray) -> dict:
    try:
        import cvxpy  # noqa: F401
    except ImportError:
        return {"case": "CVXPY + OSQP, full QP (typical formulation)", "controller": "full", "solver": "cvxpy/osqp",
                "mode": "not run: pip install 'quadmpc[bench]'"}
    c = CvxpyFullMPC(mpc)
    h = getattr(mpc, "omega_h", None)   # a controller on the virtual input nu: the same QP in nu
    times, diffs, fails = [], [], 0
    for k in idx:
        up = ref_run.u[k - 1] if k > 0 else mpc.lin.u_eq
        u, dt, ok = c.step(ref_run.x[k], ref_run.ref[k], to_virtual(up, h) if h else up)
        u = from_virtual(u, h) if h else u
        times.append(dt)
        fails += not ok
        diffs.append(float(np.max(np.abs(u - ref_run.u[k]))))
    return {"case": "CVXPY + OSQP, full QP (typical formulation)", "controller": "full", "solver": "cvxpy/osqp",
            "mode": f"{len(idx)} replayed QPs", "n_variables": int(c.prob.size_metrics.num_scalar_variables),
            **_stats(np.array(times)), "fallbacks": fails, "max_u0_diff": float(np.max(diffs))}


def controller_fmu_row(fmu_path: Path, sc: Scenario, ref_run: RunResult, repeats: int = 5) -> dict:
    """The parametrized MPC exported as its own FMU, stepped by the C host (cosim/host/ctrl_host.c:
    dlopen + FMI 2 calls) on the states and references of the Python run: per-sample doStep time,
    and the largest difference of its commands from that run's."""
    import re
    import subprocess
    import tempfile

    from cosim.export import build_controller_host, cached_controller_fmu
    from cosim.fmu import FMUBuildError

    case = "ours: parametrized MPC as controller FMU, C host (doStep)"
    setup = build_controller(sc, "parametrized", fmu_path)
    try:
        ctrl = cached_controller_fmu(sc, "parametrized", fmu_path, setup)
        with tempfile.TemporaryDirectory() as tmp:
            exe, so, guid = build_controller_host(ctrl, tmp)
            inp, out = Path(tmp) / "in.bin", Path(tmp) / "out.bin"
            np.ascontiguousarray(np.hstack([ref_run.x, ref_run.ref])).tofile(inp)
            res = subprocess.run([str(exe), str(so), guid, str(inp), str(ref_run.x.shape[1] + 4), str(out),
                                  str(repeats)], capture_output=True, text=True, check=True)
            u = np.fromfile(out).reshape(-1, 4)
    except (FMUBuildError, subprocess.CalledProcessError) as exc:
        return {"case": case, "controller": "parametrized", "solver": "ctrl_src", "mode": f"not run: {exc}"}
    vals = dict(re.findall(r"(median|p99|max|mean|first) ([0-9.]+) us", res.stdout))
    row = {"case": case, "controller": "parametrized", "solver": "ctrl_src dual active set",
           "mode": f"C host, {len(u)} recorded samples x {repeats}", "n_variables": setup.mpc.n_variables,
           **{f"{k}_s": float(v) * 1e-6 for k, v in vals.items()}, "n": len(u) * repeats,
           "fallbacks": 0, "max_u0_diff": float(np.max(np.abs(u - ref_run.u)))}
    return row


# the full MPC's DAQP start before issue 13: DAQP's own warm start, the hard QP with all its rows
FULL_START_OFF = {"shifted_start": 0, "working_steps": 0}


def solver_limit_row(mpc: MPC, ref_run: RunResult, repeats: int = 3, step: Callable[[int], np.ndarray] | None = None,
                     step_run: RunResult | None = None, case: str | None = None, omega_h: float | None = None) -> dict:
    """The controller step against the solver's limit, side by side on the same states: a bare
    DAQP update + solve of the unreduced QP (all the paper's rows, vectors formed outside the
    timer) then `MPC.step`, interleaved over the closed loop's states, `repeats` times. Wall
    and CPU time (thread_time) of each; the ratio of medians and its spread over the repeats.
    `step(k)`, if given, is timed instead of `MPC.step` (a whole loop controller: estimator,
    wrapper and MPC) on the k-th step of `step_run`; its commands are compared with that run's.
    omega_h: the MPC works on the virtual input nu (to_virtual): the run's rotor speeds are
    turned into nu for u_prev and for the comparison."""
    import dataclasses as dc

    import daqp

    from controller.solvers.base import finite

    bare = MPC(mpc.lin, dc.replace(mpc.config, remove_redundant_rows=False)).qp
    K = len(ref_run)
    U = ref_run.u if omega_h is None else to_virtual(ref_run.u, omega_h)   # what the MPC takes and returns
    u_prev = np.vstack([mpc.lin.u_eq, U[:-1]])
    dx = ref_run.x - mpc.lin.x_eq
    F = (bare.Fd[:, :dx.shape[1]] @ dx.T + bare.Fd[:, dx.shape[1]:].reshape(bare.Fd.shape[0], mpc.N, -1).sum(1)
         @ ref_run.ref.T).T + bare.f_c
    Gw = (bare.G @ np.hstack([dx, u_prev - mpc.lin.u_eq]).T).T
    BU = np.hstack([np.tile(finite(bare.z_ub), (K, 1)), finite(bare.c_hi + Gw)])
    BL = np.hstack([np.tile(finite(bare.z_lb), (K, 1)), finite(bare.c_lo + Gw)])
    H, A = np.ascontiguousarray(bare.H), np.ascontiguousarray(bare.A)
    wall, cpu = time.perf_counter, time.thread_time
    reps = []
    own = step is None                       # MPC.step itself: its iterations are mpc.last's
    if own:
        def step(k):
            return mpc.step(ref_run.x[k], ref_run.ref[k], u_prev=u_prev[k])
    step_run = step_run or ref_run
    its = np.zeros(K, dtype=int)
    for _ in range(repeats):
        model = daqp.Model()
        model.setup(H, F[0].copy(), A, BU[0].copy(), BL[0].copy())
        mpc.reset()
        t = np.empty((4, K))
        du = 0.0
        for k in range(K):
            f, bu, bl = F[k], BU[k], BL[k]
            c0, w0 = cpu(), wall()
            model.update(f=f, bupper=bu, blower=bl)
            model.solve()
            t[0, k], t[1, k] = wall() - w0, cpu() - c0
            c0, w0 = cpu(), wall()
            u = step(k)
            t[2, k], t[3, k] = wall() - w0, cpu() - c0
            if own:
                its[k] = mpc.last.iterations
            du = max(du, float(np.max(np.abs(u - (U[k] if step_run is ref_run else step_run.u[k])))))
        reps.append((t, du))
    t = np.hstack([r[0] for r in reps])
    ratios = [float(np.median(r[0][2]) / np.median(r[0][0])) for r in reps]
    med = lambda v: float(np.median(v))  # noqa: E731
    kind = "full" if mpc.P is None else "parametrized"
    # the same steps repeat with the same iterations: each step's least CPU time over the repeats
    # keeps what the step costs and drops what the host added (a preempted cache, a busy sibling)
    least = np.min([r[0][3] for r in reps], axis=0)
    worst = int(np.argmax(t[3])) % K             # the step of the largest CPU time, over the repeats
    iters = ({"worst_cpu_step": worst, "worst_cpu_iterations": int(its[worst]), "iterations_mean": float(its.mean()),
              "iterations_max": int(its.max())} if own else {})
    return {"case": case or f"solver limit: {kind} MPC.step vs bare DAQP (unreduced QP)", "controller": kind,
            "solver": mpc.config.solver, "mode": f"{repeats} x {K} replayed steps", "n_variables": mpc.n_variables,
            "rows": int(mpc.qp.A.shape[0]), "rows_unreduced": int(bare.A.shape[0]),
            **_stats(t[2]), "bare_median_s": med(t[0]), "bare_p99_s": float(np.percentile(t[0], 99)),
            "bare_max_s": float(t[0].max()), "cpu_median_s": med(t[3]), "cpu_p99_s": float(np.percentile(t[3], 99)),
            "cpu_max_s": float(t[3].max()), "bare_cpu_median_s": med(t[1]),
            "cpu_least_median_s": med(least), "cpu_least_p99_s": float(np.percentile(least, 99)),
            "cpu_least_max_s": float(least.max()), "cpu_least_worst_step": int(np.argmax(least)),
            "ratio_to_bare": float(np.median(ratios)), "ratio_spread": [min(ratios), max(ratios)],
            "medians_over_repeats_s": [med(r[0][2]) for r in reps],
            "max_u0_diff": max(r[1] for r in reps), **iters}


def with_estimator(sc: Scenario) -> Scenario:
    """`sc` with [estimator] kind = "kalman": the Kalman filter, offset-free MPC and yaw frame
    that new scenarios get by default (the paper scenario flies on the exact state without them)."""
    from cosim.scenario import parse_scenario

    raw = json.loads(json.dumps(sc.raw))          # a deep copy of the parsed TOML
    raw.setdefault("estimator", {})["kind"] = "kalman"
    raw.setdefault("scenario", {})["name"] = f"{sc.name}+kalman"
    return parse_scenario(raw, f"{sc.source} with [estimator] kind = \"kalman\"")


def estimator_rows(fmu_path: Path, sc: Scenario, kind: str, plain: MPC, plain_run: RunResult,
                   repeats: int = 3, plain_omega_h: float | None = None, solver: str = "daqp") -> list[dict]:
    """The loop controller with the Kalman filter (estimator update + yaw frame + offset-free
    MPC, what the master times as one step): its closed loop, and its step replayed on that
    loop's measurements interleaved with a bare DAQP solve of the paper's unreduced QP (the
    same bare problem as the solver-limit rows, so the ratios compare). `solver`: the MPC's back-end."""
    sk = with_estimator(sc)
    res = run_scenario(fmu_path, sk, kind, solver=solver)
    loop = closed_loop_row(res, f"ours: {kind} MPC + Kalman estimator ({sk.name}), {solver}")
    setup = build_controller(sk, kind, fmu_path, solver)
    est, ctl, n = setup.estimator, setup.controller, setup.mpc.n

    def step(k: int) -> np.ndarray:
        if k == 0:
            ctl.reset()
            est.reset(res.x[0])
            xh = est.estimate
        else:
            xh = est.update(res.x[k], res.u[k - 1])
        return ctl.step(xh[:n], res.ref[k])

    lim = solver_limit_row(plain, plain_run, repeats=repeats, step=step, step_run=res, omega_h=plain_omega_h,
                           case=f"solver limit: {kind} estimator + MPC step ({solver}) vs bare DAQP (paper's unreduced QP)")
    lim["n_variables"], lim["rows"], lim["solver"] = setup.mpc.n_variables, int(setup.mpc.qp.A.shape[0]), solver
    return [loop, lim]


def build_time_row(lin, horizon: int = 200) -> dict:
    """Wall and CPU time to build the full MPC at a long horizon (QP and solver setup)."""
    from controller import MPCConfig

    c0, w0 = time.process_time(), time.perf_counter()
    m = MPC(lin, MPCConfig(horizon=horizon, parametrization=None))
    return {"case": f"build: full MPC at N = {horizon} (QP + DAQP setup)", "controller": "full", "solver": "daqp",
            "mode": "build", "n_variables": m.n_variables, "build_wall_s": time.perf_counter() - w0,
            "build_cpu_s": time.process_time() - c0}


def parse_timing(stderr: str) -> dict[str, float]:
    """The `quadmpc run --timing` line as {phase: seconds}."""
    line = next((ln for ln in stderr.splitlines() if ln.startswith("timing [s")), None)
    if line is None:
        raise RuntimeError(f"quadmpc run --timing printed no timing line: {stderr[-300:]!r}")
    parts = line.split("]: ", 1)[1].split(", ")
    return {name: float(v) for name, v in (p.rsplit(" ", 1) for p in parts)}


def run_wall_row(fmu_path: Path, scenario: str = "paper", repeats: int = 3) -> dict:
    """`quadmpc run SCENARIO` (both controllers, figures) as a user runs it: a fresh CLI process,
    its wall time measured from outside, --jobs 2 (the default on 2 idle cores) and --jobs 1
    interleaved so the ratio is measured in one go; medians over `repeats`, with --timing's
    breakdown. The FMU and linearisation caches are those the bench has just used (warm)."""
    import statistics
    import subprocess
    import sys
    import tempfile

    def once(jobs: int, out: Path) -> tuple[float, float, dict]:
        """Wall time, CPU time of the command's processes (all of them), its --timing parts."""
        cmd = [sys.executable, "-m", "cosim.cli", "run", scenario, "--fmu", str(fmu_path), "--out", str(out),
               "--quiet", "--timing", "--jobs", str(jobs)]
        c0, t0 = os.times(), time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        wall, c1 = time.perf_counter() - t0, os.times()
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)}: exit {p.returncode}: {p.stderr[-300:]}")
        cpu = c1.children_user + c1.children_system - c0.children_user - c0.children_system
        return wall, cpu, parse_timing(p.stderr)

    with tempfile.TemporaryDirectory(prefix="quadmpc-bench-run-") as tmp:  # caches warm: bench built before
        walls: dict[int, list[float]] = {1: [], 2: []}
        cpus: dict[int, list[float]] = {1: [], 2: []}
        parts: dict[int, list[dict]] = {1: [], 2: []}
        for i in range(repeats):
            for jobs in (2, 1):
                w, c, t = once(jobs, Path(tmp) / f"j{jobs}-{i}")
                walls[jobs].append(w)
                cpus[jobs].append(c)
                parts[jobs].append(t)
    med = {j: statistics.median(v) for j, v in walls.items()}
    breakdown = {j: {k: statistics.median(t[k] for t in parts[j]) for k in parts[j][0]} for j in parts}
    return {"case": f"quadmpc run {scenario} (both controllers, figures), wall from outside", "controller": "both",
            "solver": "daqp", "mode": "wall", "n_variables": 0, "run_wall_s": med[2], "run_wall_jobs1_s": med[1],
            "run_wall_spread": [min(walls[2]), max(walls[2])], "run_wall_jobs1_spread": [min(walls[1]), max(walls[1])],
            "jobs2_over_jobs1": med[2] / med[1], "breakdown_jobs2": breakdown[2], "breakdown_jobs1": breakdown[1],
            "run_cpu_s": statistics.median(cpus[2]), "run_cpu_jobs1_s": statistics.median(cpus[1]),
            "repeats": repeats}


def osqp_agreement(fmu_path: Path, n: int = 200, log: Callable[[str], None] = print) -> dict:
    """All n closed-loop QPs of the paper's first steps (the x, y, z steps in 10 s), re-solved by
    OSQP and DAQP, full and parametrized: the largest |u0_OSQP - u0_DAQP| [rad/s] each (the test
    suite samples 8 of them; the agreement docs/benchmarks.md states is for all)."""
    from controller import ExponentialBasis, MPCConfig, QuadrotorModel
    from cosim.fmu import Plant

    lin = QuadrotorModel.from_fmu(fmu_path).discretize(0.05)
    out = {}
    for kind, par in (("full", None), ("parametrized", ExponentialBasis())):
        log(f"OSQP agreement: {kind} MPC, {n} QPs ...")
        ref = MPC(lin, MPCConfig(parametrization=par))
        states, refs, prevs = [], [], []
        with Plant(fmu_path) as p:
            for k in range(n):
                t = k * 0.05
                r = np.array([10.0 if t >= 0.5 else 0.0, 10.0 if t >= 3 else 0.0, 10.0 if t < 6 else 0.0, 0.0])
                states.append(p.state().copy())
                refs.append(r)
                prevs.append(ref.previous_command)
                p.step(ref.step(states[-1], r), 0.05)
        a, b = MPC(lin, MPCConfig(parametrization=par)), MPC(lin, MPCConfig(parametrization=par, solver="osqp"))
        diffs, fails, t0 = [], 0, time.perf_counter()
        for x, r, up in zip(states, refs, prevs):
            ua, ub = a.step(x, r, u_prev=up), b.step(x, r, u_prev=up)
            fails += (not a.last.ok) + (not b.last.ok)
            diffs.append(float(np.max(np.abs(ua - ub))))
        out[kind] = {"qps": n, "max_u0_diff": max(diffs), "failed": fails, "wall_s": time.perf_counter() - t0,
                     "agree": max(diffs) < 1e-3 and fails == 0}
    return out


def plant_cost(fmu_path: Path, steps: int = 3000) -> dict:
    """Per 50 ms doStep: the C plant alone (the C host program, where a compiler is found),
    through fmpy's FMU2Slave convenience calls, and through the lean ctypes Plant."""
    import shutil
    import subprocess
    import tempfile

    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    from cosim import fmu as fmu_mod

    out: dict = {}
    md = read_model_description(str(fmu_path))
    try:
        with tempfile.TemporaryDirectory() as tmp:
            exe, so, guid = fmu_mod.build_c_host(fmu_path, tmp)
            res = subprocess.run([str(exe), str(so), guid, str(max(1, steps // 20)), "--time"],
                                 capture_output=True, text=True, check=True)
            out["c_host_per_step_s"] = float(res.stdout.split("doStep:")[1].split("us")[0]) * 1e-6
    except fmu_mod.FMUBuildError:
        pass  # no C compiler: the other two still say what the loop costs
    d = extract(str(fmu_path))
    try:
        s = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier)
        vr = {v.name: v.valueReference for v in md.modelVariables}
        s.instantiate()
        s.setupExperiment(startTime=0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        us_, xs = [vr[f"omega{i}"] for i in range(1, 5)], [vr[n] for n in fmu_mod.STATE_NAMES]
        h = [float(v.start) for v in md.modelVariables if v.name.startswith("omega") and v.causality == "input"]
        ts = np.empty(steps)
        for k in range(steps):
            t0 = time.perf_counter_ns()
            s.setReal(us_, h)
            s.doStep(k * 0.05, (k + 1) * 0.05 - k * 0.05)
            s.getReal(xs)
            ts[k] = time.perf_counter_ns() - t0
        s.terminate()
        s.freeInstance()
        out["fmpy_fmu2slave_per_step_s"] = float(np.median(ts)) * 1e-9
    finally:
        shutil.rmtree(d, ignore_errors=True)
    from cosim.fmu import Plant

    with Plant(fmu_path) as p:
        u = np.full(4, p.get_real(["omega_hover"])[0])
        ts = np.empty(steps)
        for k in range(steps):
            t0 = time.perf_counter_ns()
            p.step_to(u, (k + 1) * 0.05)
            p.state()
            ts[k] = time.perf_counter_ns() - t0
    out["lean_plant_per_step_s"] = float(np.median(ts)) * 1e-9
    return out
