"""Condensed QP of the MPC (eqs. 8-21) and its exponentially parametrized reduction (eq. 25).

Decision variable: deviations from hover, v = u~ - u_eq (full) or p with v = P p (reduced),
followed by one slack per constrained output when the angle limits are soft. Everything
constant is built here once; per step the MPC only forms

    f  = Fd @ [dxi; y_ref_flat] + f_c                      (eq. 9, F(k))
    lo = c_lo + G @ [dxi; du_prev],  hi = c_hi + G @ [...]  (eq. 17, B_ineq(k), two-sided)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.prediction import prediction_matrices

INF = np.inf


@dataclass(frozen=True)
class QPData:
    """min 1/2 z'Hz + f'z  s.t.  lo <= A z <= hi,  z_lb <= z <= z_ub."""
    H: np.ndarray
    Fd: np.ndarray        # f = Fd @ [dxi; y_ref] + f_c
    f_c: np.ndarray
    A: np.ndarray
    G: np.ndarray         # lo/hi = c + G @ [dxi; du_prev]
    c_lo: np.ndarray
    c_hi: np.ndarray
    z_lb: np.ndarray
    z_ub: np.ndarray
    to_moves: np.ndarray  # v = to_moves @ z: the N n_u planned deviations
    n_slack: int
    angle_rows: slice     # rows of A that hold the angle constraints (both sides)
    Phi: np.ndarray       # prediction matrices of eqs. 3-5, kept for MPC.predict
    Psi: np.ndarray


def selection(indices, n: int) -> np.ndarray:
    """The rows of the identity that pick `indices` out of a vector of size n (C_r, C_c)."""
    C = np.zeros((len(indices), n))
    C[np.arange(len(indices)), list(indices)] = 1.0
    return C


def build_qp(A: np.ndarray, B: np.ndarray, x_eq: np.ndarray, u_eq: np.ndarray, N: int,
             Q_y: np.ndarray, Q_u: np.ndarray, C_r: np.ndarray, C_c: np.ndarray,
             y_c_min: np.ndarray, y_c_max: np.ndarray, u_min: np.ndarray, u_max: np.ndarray,
             delta_min: np.ndarray, delta_max: np.ndarray, P: np.ndarray | None = None,
             soft: bool = True, slack_linear: float = 1e5, slack_quadratic: float = 1e2,
             u_target: np.ndarray | None = None) -> QPData:
    """Assemble the constant matrices of the condensed QP (full when P is None).

    `u_target` (m x n), optional: the offset-free input target u_s - u_eq = u_target @ dxi of a
    disturbance-augmented state. The input cost is paid on v - u_s instead of v; the
    parametrized QP's exponentials then shape the deviation from u_s, v = P p + 1 (x) u_s (eq. 22
    with u_s for u_eq: the modes decay to the target, not to hover), and the caller adds u_s to
    the first move (controller.offset_free.LoopController). Fd and G gain the columns of d; H
    and A are unchanged."""
    n, m = B.shape
    n_c = C_c.shape[0]
    Phi, Psi = prediction_matrices(A, B, N)                  # eqs. 3-5
    I_N = np.eye(N)
    Cr_bar = np.kron(I_N, C_r)                               # C_r applied at every step
    Cc_bar = np.kron(I_N, C_c)
    Qy_bar = np.kron(I_N, Q_y)
    Qu_bar = np.kron(I_N, Q_u)
    CrPsi = Cr_bar @ Psi
    # eq. 10: H = 2 sum_i (Psi_i' C_r' Q_y C_r Psi_i + Pi_i' Q_u Pi_i)
    H = 2.0 * (CrPsi.T @ Qy_bar @ CrPsi + Qu_bar)
    # eq. 11: F1 = 2 sum_i Psi_i' C_r' Q_y C_r Phi_i
    F1 = 2.0 * CrPsi.T @ Qy_bar @ (Cr_bar @ Phi)
    if u_target is not None:
        # sum_i (v_i - u_s)' Q_u (v_i - u_s): the eq. 10 input term moved to the target u_s
        F1 = F1 - 2.0 * Qu_bar @ np.kron(np.ones((N, 1)), np.asarray(u_target, float))
    # eq. 12: F2 = -2 sum_i Psi_i' C_r' Q_y Pi_i; the reference enters as y_ref - C_r x_eq
    F2 = -2.0 * CrPsi.T @ Qy_bar
    # eq. 13 (F3) vanishes: the input reference is u_eq (erratum of eq. 7) and v = u - u_eq.
    y_eq = np.tile(C_r @ x_eq, N)
    f_const = -F2 @ y_eq   # F2 (y_ref - y_eq) = F2 y_ref - F2 y_eq

    # eqs. 14-15: y_c_min <= C_c (x_eq + Phi_i dxi + Psi_i v) <= y_c_max
    A_ang = Cc_bar @ Psi
    G_ang = np.hstack([-Cc_bar @ Phi, np.zeros((N * n_c, m))])
    yc_eq = np.tile(C_c @ x_eq, N)
    lo_ang, hi_ang = np.tile(y_c_min, N) - yc_eq, np.tile(y_c_max, N) - yc_eq
    # eq. 16: delta_min <= u(k+i) - u(k+i-1) <= delta_max, u(k-1) the previous applied command
    D = np.eye(N * m) - np.eye(N * m, k=-m)
    G_rate = np.zeros((N * m, n + m))
    G_rate[:m, n:] = np.eye(m)                               # G2 of eq. 16/19 (u(k-1), erratum of eq. 17)
    lo_rate, hi_rate = np.tile(delta_min, N), np.tile(delta_max, N)
    # eq. 20: u_min <= u(k+i) <= u_max
    v_lb, v_ub = np.tile(u_min - u_eq, N), np.tile(u_max - u_eq, N)

    T = np.eye(N * m) if P is None else P                    # v = T z_u
    n_z_u = T.shape[1]
    G_bound = np.zeros((N * m, n + m))
    if P is not None and u_target is not None:               # v = P z + S dxi, S = 1 (x) u_target
        S = np.kron(np.ones((N, 1)), np.asarray(u_target, float))
        F1 = F1 + H @ S                                      # 1/2 v'Hv: the cross term z'P'H S dxi
        G_ang = G_ang - np.hstack([A_ang @ S, np.zeros((N * n_c, m))])
        G_rate = G_rate - np.hstack([D @ S, np.zeros((N * m, m))])
        G_bound = -np.hstack([S, np.zeros((N * m, m))])
    Hz = T.T @ H @ T                                         # eq. 25: H_r = P' H P
    Fz = T.T @ np.hstack([F1, F2])                           # F_r = P' F
    fz_c = T.T @ f_const
    rows_A = [A_ang @ T, D @ T]
    rows_G = [G_ang, G_rate]
    lo, hi = [lo_ang, lo_rate], [hi_ang, hi_rate]
    if P is None:                                            # input bounds stay simple bounds
        z_lb, z_ub = v_lb, v_ub
    else:                                                    # ... or become rows of A_r
        rows_A.append(P)
        rows_G.append(G_bound)
        lo.append(v_lb)
        hi.append(v_ub)
        z_lb, z_ub = np.full(n_z_u, -INF), np.full(n_z_u, INF)
    A_all, G_all = np.vstack(rows_A), np.vstack(rows_G)
    c_lo, c_hi = np.concatenate(lo), np.concatenate(hi)
    n_ang = N * n_c

    n_s = 0
    if soft:
        # One slack per constrained output, shared by all steps and both sides (an L-infinity
        # exact penalty): lo - s <= C_c xi <= hi + s. Split each angle row into an upper and a
        # lower row so that the slack enters with the right sign.
        n_s = n_c
        S = np.kron(np.ones((N, 1)), np.eye(n_c))
        A_up = np.hstack([A_all[:n_ang], -S])
        A_dn = np.hstack([A_all[:n_ang], S])
        A_rest = np.hstack([A_all[n_ang:], np.zeros((A_all.shape[0] - n_ang, n_s))])
        A_all = np.vstack([A_up, A_dn, A_rest])
        G_all = np.vstack([G_all[:n_ang], G_all[:n_ang], G_all[n_ang:]])
        c_lo = np.concatenate([np.full(n_ang, -INF), c_lo[:n_ang], c_lo[n_ang:]])
        c_hi = np.concatenate([c_hi[:n_ang], np.full(n_ang, INF), c_hi[n_ang:]])
        Hz = np.block([[Hz, np.zeros((n_z_u, n_s))], [np.zeros((n_s, n_z_u)), slack_quadratic * np.eye(n_s)]])
        Fz = np.vstack([Fz, np.zeros((n_s, Fz.shape[1]))])
        fz_c = np.concatenate([fz_c, np.full(n_s, slack_linear)])
        z_lb = np.concatenate([z_lb, np.zeros(n_s)])
        z_ub = np.concatenate([z_ub, np.full(n_s, INF)])
        angle_rows = slice(0, 2 * n_ang)
    else:
        angle_rows = slice(0, n_ang)
    to_moves = np.hstack([T, np.zeros((N * m, n_s))])
    Hz = 0.5 * (Hz + Hz.T)
    return QPData(H=Hz, Fd=Fz, f_c=fz_c, A=A_all, G=G_all, c_lo=c_lo, c_hi=c_hi, z_lb=z_lb, z_ub=z_ub,
                  to_moves=to_moves, n_slack=n_s, angle_rows=angle_rows, Phi=Phi, Psi=Psi)
