"""The nonlinear MPC by IPOPT: the LTV MPC's cost and constraints written as one NLP in CasADi
(multiple shooting over the same discrete model) and solved to convergence, independently of the
condensing and the QP. The tests check that the real-time iteration repeated at one state lands on
its solution; `quadmpc bench` puts one of its solves beside one real-time iteration."""

from __future__ import annotations

import numpy as np

from controller.ltv import LTVMPC, SLACK_QUADRATIC, _yaw_turn
from controller.ltv_model import N_DIST


def ipopt_plan(
    mpc: LTVMPC,
    x0: np.ndarray,
    r: np.ndarray,
    u_t: np.ndarray,
    x_t: np.ndarray,
    u_prev: np.ndarray,
    d: np.ndarray | None = None,
    u_guess: np.ndarray | None = None,
    tol: float = 1e-12,
) -> np.ndarray:
    """The optimal inputs (N, 4) of: min sum_{i=1..N} |C_r x_i - r_i|^2_Qy + sum_i |u_i - u_t,i|^2_Qu
    (+ |x_N - x_t|^2_PN) + slack_weight s + 50 s^2 per angle slack, s.t. x_{i+1} = F(x_i, u_i, d),
    |phi_i|, |theta_i| <= limit + s, rotor bounds, rate limits from u_prev; u_i free (full) or
    u_t,i + E_i p (parametrized)."""
    import casadi as ca

    N, cfg = mpc.N, mpc.config
    d = np.zeros(N_DIST) if d is None else d
    opti = ca.Opti()
    X = opti.variable(12, N + 1)
    s = opti.variable(2) if mpc.n_slack else ca.DM.zeros(2)
    if mpc.E is None:
        U = opti.variable(4, N)
    else:
        p = opti.variable(mpc.E.shape[2])
        U = ca.horzcat(*[ca.DM(u_t[i]) + ca.DM(mpc.E[i]) @ p for i in range(N)])
    opti.subject_to(X[:, 0] == x0)
    cost = 0
    Qy, Qu = ca.DM(mpc.Q_y), ca.DM(mpc.Q_u)
    for i in range(N):
        opti.subject_to(X[:, i + 1] == mpc.dm.F(X[:, i], U[:, i], d, mpc.dm.p, mpc.tau_s))
        e = X[[0, 2, 4, 10], i + 1] - r[i]
        cost += e.T @ Qy @ e
        du = U[:, i] - u_t[i]
        cost += du.T @ Qu @ du
        for j in (6, 8):
            opti.subject_to(opti.bounded(-mpc.limit - s[j // 8], X[j, i + 1], mpc.limit + s[j // 8]))
        opti.subject_to(opti.bounded(mpc.u_min, U[:, i], mpc.u_max))
        prev = ca.DM(u_prev) if i == 0 else U[:, i - 1]
        opti.subject_to(opti.bounded(mpc.delta_min, U[:, i] - prev, mpc.delta_max))
    if mpc.P_N is not None:
        T = _yaw_turn(x_t[10])
        e = X[:, N] - x_t
        cost += e.T @ ca.DM(T.T @ mpc.P_N @ T) @ e
    if mpc.n_slack:
        opti.subject_to(s >= 0)
        cost += cfg.slack_weight * ca.sum1(s) + 0.5 * SLACK_QUADRATIC * ca.sumsqr(s)
    opti.minimize(cost)
    guess = u_t if u_guess is None else u_guess
    if mpc.E is None:
        opti.set_initial(U, guess.T)
    xs = [np.asarray(x0, float)]
    for i in range(N):
        xs.append(np.asarray(mpc.dm.F(xs[-1], guess[i], d, mpc.dm.p, mpc.tau_s)).ravel())
    opti.set_initial(X, np.array(xs).T)
    opti.solver(
        "ipopt",
        {"print_time": False},
        {"print_level": 0, "tol": tol, "acceptable_tol": tol, "max_iter": 500, "sb": "yes"},
    )
    sol = opti.solve()
    return np.asarray(sol.value(U)).reshape(4, N).T
