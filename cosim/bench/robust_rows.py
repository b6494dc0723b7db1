"""Bench rows of issue 17: the full MPC's step against an independent formulation of the paper's
full QP solved by bare DAQP (and where the step's time goes), and the full MPC's worst step on
flights whose airframe is off the model (mass and inertia +-30 %), today's defaults beside the
loop as it was before (whose infeasible QPs went to DAQP as the soft QP)."""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from controller import MPC
from controller.offset_free import input_target, to_virtual
from controller.prediction import prediction_matrices
from controller.qp import selection
from cosim.master import RunResult

# the full MPC's [controller.full] keys before issue 17, and its solver (no relaxation of infeasible QPs)
BEFORE_ISSUE_17 = {"Q_du": [0.0] * 4, "rate_reserve": 0.0, "torque_uncertainty": 0.15, "max_speed": "none",
                   "slack_quadratic": 100.0}
BEFORE_SOLVER = {"relax_infeasible": 0}


def _stats(v: np.ndarray) -> dict:
    return {"median_s": float(np.median(v)), "p99_s": float(np.percentile(v, 99)), "max_s": float(v.max()),
            "mean_s": float(v.mean()), "first_s": float(v[0])}


class IndependentFullQP:
    """The paper's full QP written out directly (not by controller.qp.build_qp): the N m moves of
    hover and one slack s shared by every angle row, -lim - s <= C_c x(k+i) <= lim + s (eqs. 14-15),
    the rate rows delta_min <= v_i - v_{i-1} <= delta_max (eq. 16) and the rotor bounds as simple
    bounds (eq. 20); cost sum_i |C_r x(k+i) - r|^2_Q_y + |v_i|^2_Q_u (eq. 10) + the slack's. For
    a plain MPC (12 states, no terminal cost, no input-rate weight, the same angle bound)."""

    def __init__(self, mpc: MPC):
        lin, cfg, N, m, n = mpc.lin, mpc.config, mpc.N, mpc.m, mpc.n
        if n != 12 or cfg.terminal_cost or np.any(cfg.Q_du) or cfg.parametrization is not None:
            raise ValueError("IndependentFullQP: the paper's full MPC only (12 states, no terminal cost or rate weight)")
        Phi, Psi = prediction_matrices(lin.A, lin.B, N)
        C_r, C_c = selection((0, 2, 4, 10), n), selection((6, 8), n)
        Psi3, Phi3 = Psi.reshape(N, n, N * m), Phi.reshape(N, n, n)
        self.Pr, self.Fr = (C_r @ Psi3).reshape(4 * N, N * m), (C_r @ Phi3).reshape(4 * N, n)
        self.Pc, self.Fc = (C_c @ Psi3).reshape(2 * N, N * m), (C_c @ Phi3).reshape(2 * N, n)
        self.Qbar = np.kron(np.eye(N), np.diag(np.asarray(cfg.Q_y, float)) if np.ndim(cfg.Q_y) == 1 else cfg.Q_y)
        Qu = np.diag(np.asarray(cfg.Q_u, float)) if np.ndim(cfg.Q_u) == 1 else np.asarray(cfg.Q_u, float)
        nz = N * m + 1
        H = np.zeros((nz, nz))
        H[:-1, :-1] = 2.0 * (self.Pr.T @ self.Qbar @ self.Pr + np.kron(np.eye(N), Qu))
        H[-1, -1] = cfg.slack_quadratic
        self.H = np.ascontiguousarray(H)
        D = np.eye(N * m) - np.eye(N * m, k=-m)
        one = np.ones((2 * N, 1))
        self.A = np.ascontiguousarray(np.vstack([np.hstack([self.Pc, -one]), np.hstack([self.Pc, one]),
                                                 np.hstack([D, np.zeros((N * m, 1))])]))
        self.lim = np.radians(cfg.angle_limit_deg - cfg.angle_backoff_deg) - mpc.angle_margin
        self.rho, self.lin, self.N, self.m = cfg.slack_weight, lin, N, m
        self.ub = np.r_[np.full(N * m, mpc.u_max) - np.tile(lin.u_eq, N), 1e20]
        self.lb = np.r_[np.full(N * m, mpc.u_min) - np.tile(lin.u_eq, N), 0.0]
        self.d_lo, self.d_hi = np.full(N * m, mpc.delta_min), np.full(N * m, mpc.delta_max)
        self.y_eq = np.tile(C_r @ lin.x_eq, N)
        self.c_eq = np.tile(C_c @ lin.x_eq, N)

    def vectors(self, xi: np.ndarray, ref: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, ...]:
        """f, bupper, blower (DAQP's layout: simple bounds first) at one state."""
        N, m = self.N, self.m
        dx = xi - self.lin.x_eq
        e = self.Fr @ dx - (np.tile(ref, N) - self.y_eq)
        f = np.r_[2.0 * self.Pr.T @ (self.Qbar @ e), self.rho]
        ang = self.Fc @ dx + self.c_eq
        lo, hi = self.d_lo.copy(), self.d_hi.copy()
        lo[:m] += u_prev - self.lin.u_eq
        hi[:m] += u_prev - self.lin.u_eq
        big = np.full(2 * N, 1e20)
        return f, np.r_[self.ub, self.lim - ang, big, hi], np.r_[self.lb, -big, -self.lim - ang, lo]


class _TimedModel:
    """A DAQP model whose update and solve calls add their CPU time to `spent` (the breakdown)."""

    def __init__(self, model, spent: dict):
        self.__dict__.update(_model=model, _spent=spent)

    def update(self, **data):
        t = time.thread_time()
        out = self._model.update(**data)
        self._spent["daqp_update"] += time.thread_time() - t
        return out

    def solve(self):
        t = time.thread_time()
        out = self._model.solve()
        self._spent["daqp_solve"] += time.thread_time() - t
        return out

    def __getattr__(self, name):
        return getattr(self._model, name)

    def __setattr__(self, name, value):
        setattr(self._model, name, value)


def _step_breakdown(mpc: MPC, xs, refs, u_prev) -> dict:
    """Mean CPU per MPC.step [s] inside DAQP's update and solve calls and in the rest (Python)."""
    s = mpc.solver
    spent = {"daqp_update": 0.0, "daqp_solve": 0.0}
    saved = {k: getattr(s, k) for k in ("_model", "_hard", "_work") if getattr(s, k, None) is not None}
    for k, v in saved.items():
        setattr(s, k, _TimedModel(v, spent))
    try:
        mpc.reset()
        t0 = time.thread_time()
        for k in range(len(xs)):
            mpc.step(xs[k], refs[k], u_prev=u_prev[k])
        total = time.thread_time() - t0
    finally:
        for k, v in saved.items():
            setattr(s, k, v)
    K = len(xs)
    return {"step_cpu_mean_s": total / K, "step_daqp_update_s": spent["daqp_update"] / K,
            "step_daqp_solve_s": spent["daqp_solve"] / K,
            "step_rest_s": (total - spent["daqp_update"] - spent["daqp_solve"]) / K}


def independent_full_qp_row(mpc: MPC, ref_run: RunResult, omega_h: float | None, repeats: int = 3) -> dict:
    """Bare DAQP (update + solve, DAQP's own warm start, vectors formed outside the timer) on
    IndependentFullQP interleaved with `MPC.step` on the closed loop's states; CPU times, the
    ratio of medians and where MPC.step's time goes (`_step_breakdown`)."""
    import daqp

    ind = IndependentFullQP(mpc)
    U = ref_run.u if omega_h is None else to_virtual(ref_run.u, omega_h)
    u_prev = np.vstack([mpc.lin.u_eq, U[:-1]])
    xs, refs, K = ref_run.x, ref_run.ref, len(ref_run)
    V = [ind.vectors(xs[k], refs[k], u_prev[k]) for k in range(K)]
    cpu = time.thread_time
    reps, du = [], 0.0
    for _ in range(repeats):
        model = daqp.Model()
        f, bu, bl = V[0]
        model.setup(ind.H, f.copy(), ind.A, bu.copy(), bl.copy(), np.zeros(bu.size, dtype=np.intc))
        mpc.reset()
        t = np.empty((2, K))
        for k in range(K):
            f, bu, bl = V[k]
            c0 = cpu()
            model.update(f=f, bupper=bu, blower=bl)
            x, _, flag, _ = model.solve()
            t[0, k] = cpu() - c0
            c0 = cpu()
            u = mpc.step(xs[k], refs[k], u_prev=u_prev[k])
            t[1, k] = cpu() - c0
            if flag > 0:
                du = max(du, float(np.max(np.abs(u - (x[:mpc.m] + mpc.lin.u_eq)))))
        reps.append(t)
    t = np.hstack(reps)
    ratios = [float(np.median(r[1]) / np.median(r[0])) for r in reps]
    least = np.min([r[1] for r in reps], axis=0)
    least_bare = np.min([r[0] for r in reps], axis=0)
    return {"case": "independent full QP (one slack for all angle rows) by bare DAQP vs full MPC.step",
            "controller": "full", "solver": mpc.config.solver, "mode": f"{repeats} x {K} replayed steps, CPU",
            "n_variables": mpc.n_variables, "rows": int(mpc.qp.A.shape[0]), "rows_unreduced": int(ind.A.shape[0]),
            **_stats(t[1]), "cpu_median_s": float(np.median(t[1])), "cpu_p99_s": float(np.percentile(t[1], 99)),
            "cpu_max_s": float(t[1].max()), "bare_median_s": float(np.median(t[0])),
            "bare_p99_s": float(np.percentile(t[0], 99)), "bare_max_s": float(t[0].max()),
            "bare_cpu_median_s": float(np.median(t[0])), "cpu_least_median_s": float(np.median(least)),
            "cpu_least_p99_s": float(np.percentile(least, 99)), "cpu_least_max_s": float(least.max()),
            "cpu_least_worst_step": int(np.argmax(least)), "bare_least_max_s": float(least_bare.max()),
            "bare_least_median_s": float(np.median(least_bare)),
            "ratio_to_bare": float(np.median(ratios)), "ratio_spread": [min(ratios), max(ratios)],
            "max_u0_diff": du, **_step_breakdown(mpc, xs, refs, u_prev)}


class _Recorder:
    """Stands in for the MPC inside its loop controller and keeps the inputs of every step."""

    def __init__(self, mpc: MPC):
        self.__dict__.update(mpc=mpc, calls=[])

    def step(self, xi, y_ref, u_prev=None):
        self.calls.append((np.array(xi, float), np.array(y_ref, float), None if u_prev is None else
                           np.array(u_prev, float)))
        return self.mpc.step(xi, y_ref, u_prev)

    def __getattr__(self, name):
        return getattr(self.mpc, name)


def _record(fmu_path: Path, sc, kind: str = "full"):
    """Fly `sc` and return (the setup, the MPC.step inputs of every step, the RunResult)."""
    from cosim.build import build_controller
    from cosim.fmu import Plant
    from cosim.master import MasterAlgorithm

    setup = build_controller(sc, kind, fmu_path)
    rec = _Recorder(setup.mpc)
    loop = setup.controller
    if loop is setup.mpc:
        loop = rec
    else:
        loop.mpc = rec
    with Plant(fmu_path, parameters=sc.plant, initial_state=sc.initial_state) as plant:
        res = MasterAlgorithm(plant, loop, sc, name=kind, estimator=setup.estimator).run()
    return setup, rec.calls, res


def replayed_least_cpu(fmu_path: Path, sc, repeats: int = 3, solver_options: dict | None = None, kind: str = "full"):
    """Fly `sc`, then replay every MPC.step `repeats` times through a fresh MPC of the same
    configuration (`solver_options` added): (each step's least CPU time [s], its iterations, the run)."""
    setup, calls, res = _record(fmu_path, sc, kind)
    m0 = setup.mpc
    cfg = dataclasses.replace(m0.config, solver_options={**m0.config.solver_options, **(solver_options or {})})
    mpc = MPC(m0.lin, cfg, u_target=input_target(m0.lin) if m0.n > 12 else None)
    best = np.full(len(calls), np.inf)
    its = np.zeros(len(calls), dtype=int)
    for _ in range(repeats):
        mpc.reset()
        for k, (xi, ref, up) in enumerate(calls):
            c0 = time.thread_time()
            mpc.step(xi, ref, up)
            best[k] = min(best[k], time.thread_time() - c0)
            its[k] = mpc.last.iterations
    return best, its, res


def model_error_rows(fmu_path: Path, repeats: int = 3, airframes=None) -> list[dict]:
    """The full MPC flown on each of the robustness campaign's AIRFRAMES (mass and inertia off the
    model by up to 30 %), with today's defaults and as before issue 17; every step's inputs then
    replayed `repeats` times through a fresh MPC of the same configuration: each step's least CPU
    time (host noise removed), median, p99 and worst over all flights, and where the worst is."""
    from cosim.bench.robustness import AIRFRAMES, airframe_scenarios
    from controller.model import QuadrotorParameters
    from cosim.scenario import parse_scenario

    nominal = QuadrotorParameters.from_fmu(fmu_path)
    cases = [c for c in airframe_scenarios(nominal) if airframes is None or c[0] in airframes]
    rows = []
    for label, extra, opts in (("today's defaults", {}, {}),
                               ("before issue 17 (no rate weight, reserve or speed bound; soft QPs to DAQP)",
                                BEFORE_ISSUE_17, BEFORE_SOLVER)):
        least_all, where, peaks, lost = [], [], [], 0
        for name, doc, _ in cases:
            doc = {**doc, "controller": {**doc["controller"], "full": dict(extra)}}
            sc = parse_scenario(doc, f"airframe {name}")
            best, its, res = replayed_least_cpu(fmu_path, sc, repeats, opts)
            lost += not res.completed
            peaks.append(float(np.degrees(np.abs(res.x[:, [6, 8]])).max()) if len(res) else 0.0)
            n_var = res.n_variables
            least_all.append(best)
            k = int(np.argmax(best))
            where.append((float(best[k]), name, k, int(its[k])))
        least = np.concatenate(least_all)
        worst = max(where)
        rows.append({"case": f"full MPC on {len(cases)} airframes off the model, {label}", "controller": "full",
                     "solver": "daqp", "mode": f"{repeats} x {least.size} replayed steps, least CPU",
                     "n_variables": int(n_var), **_stats(least),
                     "worst_flight": worst[1], "worst_step": worst[2], "worst_iterations": worst[3],
                     "max_angle_deg": max(peaks), "lost": lost})
    return rows


def robust_lines(report: dict) -> list[str]:
    """The table lines of these rows beyond the common columns."""
    out = []
    for r in report["rows"]:
        if "step_daqp_update_s" in r:
            f = r["step_cpu_mean_s"]
            out.append(f"{'':<4}{r['case'][:60]}: MPC.step CPU per step {f * 1e6:.1f} us = DAQP update "
                       f"{r['step_daqp_update_s'] * 1e6:.1f} + DAQP solve {r['step_daqp_solve_s'] * 1e6:.1f} + the rest "
                       f"(Python: maps, working rows, shifted start, checks) {r['step_rest_s'] * 1e6:.1f} us; bare "
                       f"least median {r['bare_least_median_s'] * 1e6:.1f} us, max {r['bare_least_max_s'] * 1e3:.2f} ms")
        if "worst_flight" in r:
            out.append(f"{'':<4}{r['case'][:60]}: worst step {r['max_s'] * 1e3:.2f} ms ({r['worst_flight']}, step "
                       f"{r['worst_step']}, {r['worst_iterations']} iterations); peak angle {r['max_angle_deg']:.2f} deg, "
                       f"{r['lost']} lost")
    return out
