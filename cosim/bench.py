"""Benchmarks: per-iteration controller time of full and parametrized MPC x each back-end in
closed loop on the FMU, side by side with the paper's figures, qpOASES cold-started (the
paper's setting), and the full QP as a typical CVXPY user writes it; all as ratios too.

Timings are medians, p99 and max of many iterations; nothing here is a pass/fail test."""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import platform
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from controller import MPC
from controller.offset_free import from_virtual, to_virtual
from cosim.build import build_controller, run_scenario
from cosim.master import RunResult
from cosim.results import timing_stats, versions
from cosim.scenario import Scenario, load_scenario

PAPER = [  # section 5 and the conclusion: Simulink + qpOASES on an Intel i7 2.4 GHz, Matlab 2014a
    {"case": "paper: full MPC (Simulink, qpOASES)", "controller": "full", "mean_s": 1.3, "max_s": 7.5},
    {"case": "paper: parametrized MPC (Simulink, qpOASES)", "controller": "parametrized", "mean_s": 3.7e-3,
     "max_s": 15e-3},
]


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "system": platform.system(),
            "machine": platform.machine(), "blas_threads": blas_threads()}


def blas_threads() -> int | None:
    """Threads of the BLAS numpy loaded, asked from the library itself (OpenBLAS, as bundled with
    numpy's wheels or system-wide); None when it is another BLAS or cannot be found."""
    import ctypes
    import glob

    libs = glob.glob(os.path.join(os.path.dirname(np.__file__) + ".libs", "*openblas*"))
    for path in [*libs, None]:            # None: the symbols already loaded into this process
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
                     "openblas_get_num_threads64_", "openblas_get_num_threads"):
            if hasattr(lib, name):
                return int(getattr(lib, name)())
    return None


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
    suite samples 8 of them; the agreement the README states is for all)."""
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


SWEEP_POINTS = 240   # points of the bench's sweep (see sweep_throughput)


def sweep_throughput(fmu_path: Path, quick: bool = False, log: Callable[[str], None] = print,
                     points: int | None = None, with_dask: bool = True) -> dict:
    """Points per minute of `quadmpc sweep` on the paper scenario (parametrized MPC, plant mass
    varied) with 1 and 2 local workers and a 2-worker Dask LocalCluster, measured side by side;
    and the per-point overhead beyond the co-simulation loop itself (1 worker)."""
    import tempfile

    from cosim.sweep import run_many
    from cosim.sweepfile import parse_sweep
    from cosim.sweeptable import as_float, read_rows

    # 240 points: a sweep of hundreds of points is what users run, and there the fixed costs
    # (worker start, each worker's first controller build and FMU load, the cluster's first
    # dispatch) weigh per point as little as they do for them; 24 points made the ratio a
    # start-up race. About 10 s with 1 worker, 5 s with 2 (quiet host), x 3 repeats x 3 cases.
    k = points or (8 if quick else SWEEP_POINTS)
    sw = parse_sweep({"sweep": {"name": "throughput", "scenario": "paper", "controller": "parametrized"},
                      "axis": [{"key": "plant.m", "start": 0.47, "stop": 0.50, "num": k}]})
    configs = [("local pool, 1 worker", 1, None), ("local pool, 2 workers", 2, None),
               ("Dask LocalCluster, 2 workers", 2, "local")][: 3 if with_dask else 2]
    best: dict = {}
    every: dict = {c[0]: [] for c in configs}   # points/min of each repeat, in order
    one = None
    for rep in range(1 if quick else 3):   # interleaved, best of the repeats: load on a shared host only slows
        for label, n, dask in (configs if rep % 2 == 0 else configs[::-1]):   # each order once: drift cancels
            log(f"sweep throughput: {k} points, {label} ({rep + 1}) ...")
            with tempfile.TemporaryDirectory() as tmp:
                try:
                    st = run_many(sw.points, fmu_path, tmp, sw.axis_keys, workers=n, dask=dask)
                except RuntimeError as exc:  # e.g. Dask not installed
                    best[label] = {"case": label, "workers": n, "note": str(exc)}
                    continue
                _, table = read_rows(Path(tmp) / "sweep.csv")
            loop = np.array([as_float(r["wall_time"]) for r in table])
            point = np.array([as_float(r["point_time"]) for r in table])
            cpu = np.array([as_float(r["point_cpu"]) for r in table])
            row = {"case": label, "workers": n, "points": k, "completed": st.counts.get("completed", 0),
                   "startup_s": st.startup_s, "run_s": st.run_s, "points_per_minute": 60.0 * k / st.run_s,
                   "points_per_minute_with_startup": 60.0 * k / (st.startup_s + st.run_s),
                   "loop_mean_s": float(loop.mean()), "cpu_per_point_median_s": float(np.median(cpu)),
                   # what it costs beyond the points: the coordinating process (client, and for a
                   # LocalCluster the scheduler), and the workers' time between points
                   "coordinator_cpu_per_point_s": st.run_cpu_s / k,
                   "in_worker_beyond_loop_median_s": float(np.median(point - loop)),   # parse, reset, cache, summary
                   "workers_busy": float(point.sum() / (n * st.run_s)), "repeats": rep + 1}
            every[label].append(row["points_per_minute"])
            if label in best and best[label].get("points_per_minute", 0) >= row["points_per_minute"]:
                best[label]["repeats"] = rep + 1
                continue
            best[label] = row
            if n == 1 and dask is None:
                extra = point - loop   # parse, reset, controller from the cache (built once), summary
                one = {"loop_mean_s": float(loop.mean()),
                       "in_worker_median_s": float(np.median(extra)),
                       "dispatch_and_recording_per_point_s": max(0.0, (st.run_s - point.sum()) / k),
                       "controller_build_s": float(extra.max() - np.median(extra)),
                       "all_in_per_point_s": (st.run_s - loop.sum()) / k}
                # steady state: what each further point costs beyond its co-simulation loop
                one["overhead_per_point_s"] = one["in_worker_median_s"] + one["dispatch_and_recording_per_point_s"]
                one["overhead_fraction"] = one["overhead_per_point_s"] / one["loop_mean_s"]
                one["all_in_fraction"] = one["all_in_per_point_s"] / one["loop_mean_s"]
    rows = [best[c[0]] for c in configs if c[0] in best]
    for r in rows:
        r["points_per_minute_each"] = every[r["case"]]
    # the same ratio within each repeat (runs next to each other): its spread shows the host's load
    paired = [d / p for d, p in zip(every.get("Dask LocalCluster, 2 workers", []), every["local pool, 2 workers"])]
    ppm = {r["case"]: r.get("points_per_minute") for r in rows}
    cpu = {r["case"]: r.get("cpu_per_point_median_s") for r in rows}
    allin = {r["case"]: r.get("points_per_minute_with_startup") for r in rows}
    p1, p2, d2 = (ppm.get(c) for c in ("local pool, 1 worker", "local pool, 2 workers", "Dask LocalCluster, 2 workers"))
    c1, c2, cd = (cpu.get(c) for c in ("local pool, 1 worker", "local pool, 2 workers", "Dask LocalCluster, 2 workers"))
    return {"points": k, "scenario": "paper (60 s), parametrized MPC, plant.m from 0.47 to 0.50 kg", "rows": rows,
            "overhead": one, "ratios": {
                "2 workers / 1 worker": p2 / p1 if p1 and p2 else None,
                "Dask 2 workers / local pool 2 workers": d2 / p2 if d2 and p2 else None,
                "Dask / local pool within each repeat": paired or None,
                "Dask / local pool with the start-up (workers, cluster) counted":
                    allin.get("Dask LocalCluster, 2 workers") / allin["local pool, 2 workers"]
                    if allin.get("Dask LocalCluster, 2 workers") and allin.get("local pool, 2 workers") else None,
                # what the CPU cost per point allows where each worker has a free core
                "2 workers / 1 worker from CPU per point": 2 * c1 / c2 if c1 and c2 else None,
                "Dask / local pool from CPU per point": c2 / cd if c2 and cd else None}}


def sweep_lines(report: dict) -> list[str]:
    """The sweep-throughput section of the text table."""
    sw = report.get("sweep")
    if not sw:
        return []
    lines = ["", f"sweep throughput ({sw['points']} points: {sw['scenario']}; best of "
                 f"{max((r.get('repeats', 1) for r in sw['rows']), default=1)} interleaved runs):"]
    for r in sw["rows"]:
        if "points_per_minute" not in r:
            lines.append(f"  {r['case']:<30} not run: {r['note']}")
            continue
        lines.append(f"  {r['case']:<30} {r['points_per_minute']:8.0f} points/min  CPU {r['cpu_per_point_median_s'] * 1e3:.0f} "
                     f"ms per point  (start-up {r['startup_s']:.2f} s, {r['run_s']:.2f} s for the points, loop "
                     f"{r['loop_mean_s'] * 1e3:.0f} ms each + {r['in_worker_beyond_loop_median_s'] * 1e3:.1f} ms around it in "
                     f"the worker; coordinator CPU {r['coordinator_cpu_per_point_s'] * 1e3:.1f} ms per point, workers busy "
                     f"{100 * min(1.0, r['workers_busy']):.0f} %)")
    for k, v in sw["ratios"].items():
        shown = ", ".join(f"{x:.3g}" for x in v) if isinstance(v, list) else _fmt(v, '')
        lines.append(f"  ratio {k}: {shown}")
    lines.append("  (wall-clock loop time above its CPU time: the workers waited for a core, i.e. the host was busy)")
    o = sw.get("overhead")
    if o:
        lines.append(f"  per-point overhead beyond the loop (1 worker): {o['overhead_per_point_s'] * 1e3:.1f} ms = "
                     f"{100 * o['overhead_fraction']:.1f} % of a {o['loop_mean_s'] * 1e3:.0f} ms paper run (in the "
                     f"worker: median {o['in_worker_median_s'] * 1e3:.1f} ms; dispatch and recording "
                     f"{o['dispatch_and_recording_per_point_s'] * 1e3:.1f} ms); with the one controller build "
                     f"({o['controller_build_s'] * 1e3:.0f} ms) spread over the {sw['points']} points: "
                     f"{100 * o['all_in_fraction']:.1f} %")
    return lines


def run_bench(fmu_path: Path, quick: bool = False, solvers=("daqp", "native", "qpoases", "osqp"),
              log: Callable[[str], None] = print, scenario: Scenario | None = None, repeats: int | None = None,
              agreement: bool = False) -> dict:
    sc = scenario or load_scenario("paper")
    if quick:  # the first x step only, a few seconds of work
        sc = dataclasses.replace(sc, duration=14.0)
    n_replay = 12 if quick else 60
    rows: list[dict] = []
    ref_runs = {}
    plan = [("parametrized", s) for s in solvers] + [("full", s) for s in solvers if s != "osqp"]
    for kind, solver in plan:
        log(f"closed loop: {kind} MPC with {solver} ...")
        res = run_scenario(fmu_path, sc, kind, solver=solver)
        rows.append(closed_loop_row(res, f"ours: {kind} MPC, {solver}"))
        if solver == "daqp":
            ref_runs[kind] = res
    # steps spread over the run, the transients after each reference step included
    for kind in ("full", "parametrized"):
        ref = ref_runs[kind]
        idx = np.unique(np.linspace(0, len(ref) - 1, n_replay).astype(int))
        extra = [("qpoases_cold", "qpOASES cold start every step (the paper's setting)")]
        if kind == "full" and "osqp" in solvers:
            extra.append(("osqp", "OSQP (rescaled), full QP"))
        for solver, label in extra:
            log(f"replayed QPs: {kind} MPC with {solver} ...")
            m = build_controller(sc, kind, fmu_path, solver).controller  # takes and returns rotor speeds
            rows.append(replay_row(m, ref, idx, f"ours: {kind} MPC, {label}", kind))
    limits = {}
    for kind in ("parametrized", "full"):
        log(f"solver limit: {kind} MPC.step (daqp) against a bare DAQP solve ...")
        setup = build_controller(sc, kind, fmu_path, "daqp")
        m = setup.mpc
        limits[kind] = solver_limit_row(m, ref_runs[kind], repeats=repeats or (1 if quick else 3),
                                        omega_h=getattr(setup.controller, "omega_h", None),
                                        case=f"solver limit: {kind} MPC.step (daqp) vs bare DAQP (unreduced QP)")
        rows.append(limits[kind])
        if kind == "full":   # what the shifted start and the working rows buy: the same row without them
            log("solver limit: full MPC.step with DAQP's own warm start on all rows ...")
            opts = {**m.config.solver_options, **FULL_START_OFF}
            plain = MPC(m.lin, dataclasses.replace(m.config, solver_options=opts))
            rows.append(solver_limit_row(plain, ref_runs[kind], repeats=repeats or (1 if quick else 3),
                                         omega_h=getattr(setup.controller, "omega_h", None),
                                         case="solver limit: full MPC.step, DAQP's own warm start, all rows"))
    for kind in ("parametrized", "full"):
        log(f"estimator in the loop: {kind} MPC (daqp) + Kalman filter against a bare DAQP solve ...")
        setup = build_controller(sc, kind, fmu_path, "daqp")
        rows.extend(estimator_rows(fmu_path, sc, kind, setup.mpc, ref_runs[kind], repeats=repeats or (1 if quick else 3),
                                   plain_omega_h=getattr(setup.controller, "omega_h", None)))
    if "native" in solvers:   # the project's own C solver: the same rows, side by side with the bare DAQP solve
        for kind in ("parametrized", "full"):
            log(f"solver limit: {kind} MPC.step with native against a bare DAQP solve ...")
            setup = build_controller(sc, kind, fmu_path, "native")
            omega_h = getattr(setup.controller, "omega_h", None)
            limits[f"{kind}_native"] = solver_limit_row(
                setup.mpc, ref_runs[kind], repeats=repeats or (1 if quick else 3), omega_h=omega_h,
                case=f"solver limit: {kind} MPC.step (native) vs bare DAQP (unreduced QP)")
            rows.append(limits[f"{kind}_native"])
            log(f"estimator in the loop: {kind} MPC (native) + Kalman filter against a bare DAQP solve ...")
            rows.extend(estimator_rows(fmu_path, sc, kind, setup.mpc, ref_runs[kind],
                                       repeats=repeats or (1 if quick else 3), plain_omega_h=omega_h, solver="native"))
    rows.append(build_time_row(m.lin))
    log("quadmpc run paper: wall time of the command (--jobs 2 and 1) ...")
    rows.append(run_wall_row(fmu_path, repeats=1 if quick else 3))
    log("controller FMU in the C host ...")
    rows.append(controller_fmu_row(fmu_path, sc, ref_runs["parametrized"], repeats=2 if quick else 5))
    log("replayed QPs: CVXPY full QP ...")
    m_full = build_controller(sc, "full", fmu_path).controller
    idx = np.unique(np.linspace(0, len(ref_runs["full"]) - 1, max(6, n_replay // 3)).astype(int))
    rows.append(cvxpy_row(m_full, ref_runs["full"], idx))

    def mean_of(case):
        return next((r["mean_s"] for r in rows if r["case"] == case and "mean_s" in r), None)

    par, full = mean_of("ours: parametrized MPC, daqp"), mean_of("ours: full MPC, daqp")
    cvx = next((r.get("mean_s") for r in rows if r["solver"] == "cvxpy/osqp"), None)
    cold_full = mean_of("ours: full MPC, qpOASES cold start every step (the paper's setting)")
    cold_par = mean_of("ours: parametrized MPC, qpOASES cold start every step (the paper's setting)")
    cfmu = next((r.get("median_s") for r in rows if r["solver"] == "ctrl_src dual active set"), None)
    py_par = next((r["median_s"] for r in rows if r["case"] == "ours: parametrized MPC, daqp"), None)
    ratios = {
        "python_mpc_step_over_controller_fmu_c_host (parametrized, median)": (py_par / cfmu) if cfmu else None,
        "full_over_parametrized (daqp, mean)": full / par,
        "paper_full_over_ours_full (daqp)": PAPER[0]["mean_s"] / full,
        "paper_parametrized_over_ours_parametrized (daqp)": PAPER[1]["mean_s"] / par,
        "paper_full_over_parametrized": PAPER[0]["mean_s"] / PAPER[1]["mean_s"],
        "qpoases_cold_full_over_parametrized": (cold_full / cold_par) if cold_full and cold_par else None,
        "cvxpy_full_over_ours_full (daqp)": (cvx / full) if cvx else None,
        "parametrized_step_over_bare_daqp (median)": limits["parametrized"]["ratio_to_bare"],
        "full_step_over_bare_daqp (median)": limits["full"]["ratio_to_bare"],
    }
    for kind in ("parametrized", "full"):
        if f"{kind}_native" in limits:
            ratios[f"{kind}_native_step_over_bare_daqp (median)"] = limits[f"{kind}_native"]["ratio_to_bare"]
    for r in rows:
        if "ratio_to_bare" in r and "estimator" in r["case"]:
            tag = "" if r["solver"] == "daqp" else f"_{r['solver']}"
            ratios[f"{r['controller']}{tag}_estimator_step_over_bare_daqp (median)"] = r["ratio_to_bare"]
    log("plant cost per step ...")
    report = {"scenario": sc.name, "duration_s": sc.duration, "quick": quick, "machine": machine(),
              "versions": versions("daqp"), "paper": PAPER, "rows": rows, "ratios": ratios,
              "plant_cost": plant_cost(fmu_path, steps=600 if quick else 3000)}
    if agreement:
        report["osqp_agreement"] = osqp_agreement(fmu_path, log=log)
    return report


def _fmt(v, unit="s"):
    if v is None:
        return "-"
    if unit == "s":
        return f"{v * 1e6:.1f} us" if v < 1e-3 else (f"{v * 1e3:.2f} ms" if v < 1 else f"{v:.2f} s")
    return f"{v:.3g}"


def table(report: dict) -> str:
    head = (f"{'case':<70} {'vars':>5} {'median':>10} {'p99':>10} {'max':>10} {'mean':>10} {'first':>10} {'RTF':>7} "
            f"{'fails':>5} {'max|du0|':>9}")
    lines = [head, "-" * len(head)]
    for p in report["paper"]:
        lines.append(f"{p['case']:<70} {'':>5} {'-':>10} {'-':>10} {_fmt(p['max_s']):>10} {_fmt(p['mean_s']):>10} "
                     f"{'-':>10} {'-':>7}")
    for r in report["rows"]:
        if "build_wall_s" in r:
            lines.append(f"{r['case']:<70} {r['n_variables']:>5} wall {_fmt(r['build_wall_s'])}, CPU {_fmt(r['build_cpu_s'])}")
            continue
        if "run_wall_s" in r:
            lines += run_wall_lines(r)
            continue
        if "median_s" not in r:
            lines.append(f"{r['case']:<70} {r['mode']}")
            continue
        rtf = f"{r['real_time_factor']:.0f}x" if "real_time_factor" in r else "-"
        name = r["case"] + ("" if r["mode"] == "closed loop" else f" [{r['mode']}]")
        du = f"{r['max_u0_diff']:.2g}" if "max_u0_diff" in r else "-"
        lines.append(f"{name[:70]:<70} {r['n_variables']:>5} {_fmt(r['median_s']):>10} {_fmt(r['p99_s']):>10} "
                     f"{_fmt(r['max_s']):>10} {_fmt(r['mean_s']):>10} {_fmt(r['first_s']):>10} {rtf:>7} "
                     f"{r.get('fallbacks', 0):>5} {du:>9}")
        if "ratio_to_bare" in r:
            lo, hi = r["ratio_spread"]
            lines.append(f"{'':<4}ratio to bare DAQP {r['ratio_to_bare']:.2f} (repeats {lo:.2f}..{hi:.2f}); bare "
                         f"median {_fmt(r['bare_median_s'])}, p99 {_fmt(r['bare_p99_s'])}, max {_fmt(r['bare_max_s'])}; "
                         f"step CPU median {_fmt(r['cpu_median_s'])}, p99 {_fmt(r['cpu_p99_s'])}, max "
                         f"{_fmt(r['cpu_max_s'])}; rows {r['rows']} of {r['rows_unreduced']}")
            lines.append(f"{'':<4}p99 / median: wall {r['p99_s'] / r['median_s']:.2f}, CPU (thread_time) "
                         f"{r['cpu_p99_s'] / r['cpu_median_s']:.2f}; each step's least CPU over the repeats "
                         f"(host noise removed): median {_fmt(r['cpu_least_median_s'])}, p99 "
                         f"{_fmt(r['cpu_least_p99_s'])} ({r['cpu_least_p99_s'] / r['cpu_least_median_s']:.2f}x), "
                         f"max {_fmt(r['cpu_least_max_s'])} at step {r['cpu_least_worst_step']}")
            if "worst_cpu_step" in r:
                lines.append(f"{'':<4}worst step CPU {_fmt(r['cpu_max_s'])} at step {r['worst_cpu_step']} "
                             f"({r['worst_cpu_iterations']} {r['solver']} iterations); iterations mean "
                             f"{r['iterations_mean']:.1f}, max {r['iterations_max']}")
        elif r.get("mode") == "closed loop" and r.get("solver") in ("daqp", "native"):
            est = "estimator" in r["case"]
            lim = next((x for x in report["rows"] if "ratio_to_bare" in x and x["controller"] == r["controller"]
                        and ("estimator" in x["case"]) == est and x.get("solver", "daqp") == r["solver"]), None)
            if lim:
                lines[-1] += f"  [{lim['ratio_to_bare']:.2f}x bare]"
    lines.append("fails: QPs the back-end did not solve (the MPC then applies its shifted plan); max|du0|: "
                 "largest difference of u(k) from DAQP's on replayed QPs [rad/s]")
    lines.append("")
    for k, v in report["ratios"].items():
        lines.append(f"ratio {k}: {_fmt(v, '')}")
    pl = [r for r in report["rows"] if r.get("case") == "ours: parametrized MPC, daqp"]
    if pl:
        r = pl[0]
        lines.append(f"plant (fmpy ctypes doStep) median {_fmt(r['plant_median_s'])} per step; controller share of the "
                     f"loop {100 * r['controller_share']:.0f} % (parametrized, daqp)")
    pc = report.get("plant_cost", {})
    if pc:
        lines.append("plant per 50 ms step (median): "
                     + ", ".join(f"{k.replace('_per_step_s', '').replace('_', ' ')} {_fmt(v)}" for k, v in pc.items()))
    for kind, a in report.get("osqp_agreement", {}).items():
        lines.append(f"OSQP agreement, {kind} MPC: {a['qps']} QPs, max |u0_OSQP - u0_DAQP| {a['max_u0_diff']:.2g} "
                     f"rad/s, {a['failed']} failed: {'within' if a['agree'] else 'BEYOND'} 1e-3 rad/s "
                     f"({_fmt(a['wall_s'])})")
    lines += sweep_lines(report)
    m = report["machine"]
    lines.append(f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}; BLAS threads in this process "
                 f"{m.get('blas_threads') or '?'} (the CLI sets one unless OPENBLAS_NUM_THREADS/OMP_NUM_THREADS is set)")
    return "\n".join(lines)


def run_wall_lines(r: dict) -> list[str]:
    """The `quadmpc run` wall-time row and its breakdown (median seconds of --timing's phases)."""
    def parts(b: dict) -> str:
        return ", ".join(f"{k} {v:.2f}" for k, v in b.items() if k != "total")

    lo, hi = r["run_wall_spread"]
    lo1, hi1 = r["run_wall_jobs1_spread"]
    return [f"{r['case'][:70]:<70} {'':>5} median {_fmt(r['run_wall_s'])} ({lo:.2f}..{hi:.2f} s over {r['repeats']}) "
            f"with --jobs 2; {_fmt(r['run_wall_jobs1_s'])} ({lo1:.2f}..{hi1:.2f}) with --jobs 1: ratio "
            f"{r['jobs2_over_jobs1']:.2f}; CPU of all its processes {r['run_cpu_s']:.2f} s / {r['run_cpu_jobs1_s']:.2f} s",
            f"{'':<4}--jobs 2 breakdown [s]: {parts(r['breakdown_jobs2'])}",
            f"{'':<4}--jobs 1 breakdown [s]: {parts(r['breakdown_jobs1'])}"]


def markdown_table(report: dict) -> str:
    """The table of README.md ("Computation time against the paper"), as bench.md."""
    def f(v):
        if v is None:
            return "–"
        return f"{v * 1e6:.1f} µs" if v < 1e-3 else (f"{v * 1e3:.2f} ms" if v < 1 else f"{v:.2f} s")

    bold = ("ours: parametrized MPC, daqp", "ours: full MPC, daqp")
    lines = ["| case | QP variables | median | p99 | max | mean | real-time factor | failed QPs |",
             "|---|---|---|---|---|---|---|---|"]
    for p in report["paper"]:
        nv = "200" if p["controller"] == "full" else "8"
        lines.append(f"| {p['case']} | {nv} | – | – | {f(p['max_s'])} | **{f(p['mean_s'])}** | – | – |")
    for r in report["rows"]:
        if "build_wall_s" in r:
            lines.append(f"| {r['case']} | {r['n_variables']} | – | – | – | {f(r['build_wall_s'])} (wall) | – | – |")
            continue
        if "run_wall_s" in r:
            lines.append(f"| {r['case']} | – | {f(r['run_wall_s'])} (wall, --jobs 2; --jobs 1: "
                         f"{f(r['run_wall_jobs1_s'])}) | – | – | – | – | – |")
            continue
        if "median_s" not in r:
            lines.append(f"| {r['case']} | – | – | – | – | – | – | {r['mode']} |")
            continue
        mode = "" if r["mode"] == "closed loop" else f" ({r['mode']})"
        rtf = f"{r['real_time_factor']:.0f}×" if "real_time_factor" in r else "–"
        du = f", u0 within {r['max_u0_diff']:.2g} rad/s of DAQP" if r.get("max_u0_diff") is not None else ""
        mean = f"**{f(r['mean_s'])}**" if r["case"] in bold else f(r["mean_s"])
        lines.append(f"| {r['case'].replace('ours: ', '')}{mode} | {r['n_variables']} | {f(r['median_s'])} | "
                     f"{f(r['p99_s'])} | {f(r['max_s'])} | {mean} | {rtf} | {r.get('fallbacks', 0)}{du} |")
    ra, pc, m = report["ratios"], report.get("plant_cost", {}), report["machine"]

    def x(k):
        return f"{ra[k]:.0f}×" if ra.get(k) else "–"

    lines += ["", f"Ratios: full / parametrized (DAQP, mean) **{ra['full_over_parametrized (daqp, mean)']:.1f}×**; "
              f"paper / ours: full **{x('paper_full_over_ours_full (daqp)')}**, parametrized "
              f"**{x('paper_parametrized_over_ours_parametrized (daqp)')}**; full / parametrized with qpOASES "
              f"cold-started **{x('qpoases_cold_full_over_parametrized')}** (paper: {x('paper_full_over_parametrized')}); "
              f"CVXPY / ours (full QP) **{x('cvxpy_full_over_ours_full (daqp)')}**; Python `MPC.step` / the controller "
              f"FMU in the C host (parametrized, median) "
              f"**{x('python_mpc_step_over_controller_fmu_c_host (parametrized, median)')}**."]
    if pc:
        lines.append(f"Plant per 50 ms step (median): {f(pc.get('c_host_per_step_s'))} in the C host, "
                     f"{f(pc.get('lean_plant_per_step_s'))} through the lean ctypes slave, "
                     f"{f(pc.get('fmpy_fmu2slave_per_step_s'))} through fmpy's FMU2Slave calls.")
    lines.append(f"Machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}; "
                 f"{'quick run' if report['quick'] else 'full run'} of the {report['scenario']} scenario.")
    return "\n".join(lines) + "\n"


def write_report(report: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.md").write_text(markdown_table(report))
    with open(out / "bench.json", "w") as f:
        json.dump(report, f, indent=2)
    keys = ["case", "controller", "solver", "mode", "n_variables", "median_s", "p99_s", "max_s", "mean_s", "first_s",
            "n", "iterations_mean", "iterations_max", "wall_s", "real_time_factor", "plant_median_s",
            "controller_share", "fallbacks", "max_u0_diff", "ratio_to_bare", "bare_median_s", "cpu_median_s",
            "cpu_p99_s", "cpu_max_s", "cpu_least_median_s", "cpu_least_p99_s", "cpu_least_max_s", "build_wall_s",
            "build_cpu_s", "run_wall_s", "run_wall_jobs1_s", "run_cpu_s", "run_cpu_jobs1_s"]
    with open(out / "bench.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([k + (" [s]" if k.endswith("_s") else "") for k in keys])
        for p in report["paper"]:
            w.writerow([p["case"], p["controller"], "qpOASES (Simulink)", "paper", "", "", "", p["max_s"], p["mean_s"]]
                       + [""] * (len(keys) - 9))
        for r in report["rows"]:
            w.writerow([r.get(k, "") for k in keys])
    return [out / "bench.json", out / "bench.csv", out / "bench.md"]
