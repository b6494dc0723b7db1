"""Condensed QP of the MPC (eqs. 8-21) and its exponentially parametrized reduction (eq. 25).

Decision variable: deviations from hover, v = u~ - u_eq (full) or p with v = P p (reduced),
followed by one slack per constrained output when the angle limits are soft. Everything
constant is built here once; per step the MPC only forms

    f  = Fd @ [dxi; y_ref_flat] + f_c                      (eq. 9, F(k))
    lo = c_lo + G @ [dxi; du_prev],  hi = c_hi + G @ [...]  (eq. 17, B_ineq(k), two-sided)

The block-Toeplitz structure is used instead of Kronecker products (no N n x N n selection
matrices), so the build costs O(N^3 m^3) flops in one matrix product and O(N^2) memory.
`reduce_rows` drops the constant rows the others imply (same feasible set, fewer rows).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from controller.prediction import prediction_matrices

INF = np.inf
MINREP_MAX_COLUMNS = 64   # reduce_rows runs an LP per row only on constant rows in this many variables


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
    to_moves: np.ndarray  # v = to_moves @ z: the N n_u planned deviations (first n_u rows: u(k) - u_eq)
    n_slack: int
    angle_rows: slice     # rows of A that hold the angle constraints (both sides)
    Phi: np.ndarray       # prediction matrices of eqs. 3-5, kept for MPC.predict
    Psi: np.ndarray
    rows_removed: int = 0  # constant rows dropped by reduce_rows (implied by the others)
    # earlier[c]: constraint c (variable bounds 0..n_z-1, then row i of A as n_z + i) one horizon
    # step earlier, -1 at the first step, c itself when it has no step (a slack's bound); None when
    # the variables are not moves per step (parametrized). Shifts an active set by one step.
    earlier: np.ndarray | None = None
    # f gains Fu @ (u(k-1) - u_eq) with an input-rate weight (build_qp's Q_du); None without one
    Fu: np.ndarray | None = None
    # the first kept_slacks of the n_slack slacks belong to soft-only outputs (build_qp's soft_outputs):
    # a solver that tries the QP without slacks first ("hard first") keeps these and drops the others
    kept_slacks: int = 0
    # the constrained output (row of C_c) each of the angle rows bounds (upper rows, then lower rows)
    output_of_row: np.ndarray | None = None


def _per_step(v, N: int, m: int) -> np.ndarray:
    """A bound given per input (m) or per horizon step and input (N m), as N m entries."""
    v = np.asarray(v, float).ravel()
    return np.tile(v, N) if v.size == m else v


def selection(indices, n: int) -> np.ndarray:
    """The rows of the identity that pick `indices` out of a vector of size n (C_r, C_c)."""
    C = np.zeros((len(indices), n))
    C[np.arange(len(indices)), list(indices)] = 1.0
    return C


def qp_bytes(N: int, n: int = 12, m: int = 4, n_r: int = 4, n_c: int = 2) -> int:
    """Peak memory [bytes] of `build_qp` for the full (unparametrized) QP of horizon N: the
    prediction matrix Psi and about five N m x N m dense blocks (H, F, A, products)."""
    Nm = N * m
    return 8 * (N * n * Nm + 2 * N * n_r * Nm + Nm * Nm + Nm * (n + N * n_r) + (2 * N * n_c + Nm) * Nm * 2)


def build_qp(A: np.ndarray, B: np.ndarray, x_eq: np.ndarray, u_eq: np.ndarray, N: int,
             Q_y: np.ndarray, Q_u: np.ndarray, C_r: np.ndarray, C_c: np.ndarray,
             y_c_min: np.ndarray, y_c_max: np.ndarray, u_min: np.ndarray, u_max: np.ndarray,
             delta_min: np.ndarray, delta_max: np.ndarray, P: np.ndarray | None = None,
             soft: bool = True, slack_linear: float | np.ndarray = 1e5,
             slack_quadratic: float | np.ndarray = 1e2,
             u_target: np.ndarray | None = None, P_N: np.ndarray | None = None,
             x_target: np.ndarray | None = None, Q_du: np.ndarray | None = None,
             output_steps: np.ndarray | None = None, soft_outputs: int = 0) -> QPData:
    """Assemble the constant matrices of the condensed QP (full when P is None).

    `u_target` (m x n), optional: the offset-free input target u_s - u_eq = u_target @ dxi of a
    disturbance-augmented state. The input cost is paid on v - u_s instead of v; the
    parametrized QP's exponentials then shape the deviation from u_s, v = P p + 1 (x) u_s (eq. 22
    with u_s for u_eq: the modes decay to the target, not to hover), and the caller adds u_s to
    the first move (controller.offset_free.LoopController). Fd and G gain the columns of d; H
    and A are unchanged.

    `P_N` (n x n), optional: a terminal cost (x(k+N) - x_s)' P_N (x(k+N) - x_s) on the last
    predicted state (beyond the paper, which has none), x_s - x_eq = C_r'(y_ref(k+N) - C_r x_eq)
    + x_target @ dxi the steady state at the last reference (x_target: its disturbance part).

    `Q_du` (m x m), optional: an input-rate weight sum_i (v_i - v_{i-1})' Q_du (v_i - v_{i-1}),
    v_{-1} = u(k-1) - u_eq the previous applied command (beyond the paper, which bounds the rates
    only, eq. 16): H gains 2 D'Q_du D, f the term Fu @ (u(k-1) - u_eq) (QPData.Fu).

    `output_steps` (N x n_c bool), optional: the horizon steps at which each constrained output is
    bounded (default all); the other rows are left out. The first `soft_outputs` constrained
    outputs are preferences rather than limits (a speed bound): their slacks stay in the QP that
    a hard-first solver tries first (QPData.kept_slacks), which then drops the others only."""
    n, m = B.shape
    n_r, n_c = C_r.shape[0], C_c.shape[0]
    Nm = N * m
    Phi, Psi = prediction_matrices(A, B, N)                  # eqs. 3-5
    Psi3, Phi3 = Psi.reshape(N, n, Nm), Phi.reshape(N, n, n)
    CrPsi = np.matmul(C_r, Psi3).reshape(N * n_r, Nm)        # C_r applied at every step
    QCrPsi = np.matmul(Q_y, CrPsi.reshape(N, n_r, Nm)).reshape(N * n_r, Nm)  # Q_y (symmetric) per step
    CrPhi = np.matmul(C_r, Phi3).reshape(N * n_r, n)
    # eq. 10: H = 2 sum_i (Psi_i' C_r' Q_y C_r Psi_i + Pi_i' Q_u Pi_i)
    H = CrPsi.T @ QCrPsi
    del CrPsi
    steps = np.arange(N)
    H.reshape(N, m, N, m)[steps, :, steps, :] += Q_u         # block diagonal of Pi_i' Q_u Pi_i
    H *= 2.0
    Fu = None
    if Q_du is not None and np.any(Q_du):
        # beyond the paper: Delta = D v - E du_prev with D block bidiagonal (I, -I), E = [I; 0; ...]
        Q_du = np.asarray(Q_du, float)
        DQD = np.zeros((N, m, N, m))
        DQD[steps, :, steps, :] = 2.0 * Q_du                  # D'D: 2 on the diagonal blocks ...
        DQD[N - 1, :, N - 1, :] = Q_du                        # ... 1 on the last
        DQD[steps[1:], :, steps[:-1], :] = -Q_du              # -1 beside the diagonal
        DQD[steps[:-1], :, steps[1:], :] = -Q_du
        H += 2.0 * DQD.reshape(Nm, Nm)
        Fu = np.zeros((Nm, m))
        Fu[:m] = -2.0 * Q_du                                  # the first move against u(k-1)
    # eq. 11: F1 = 2 sum_i Psi_i' C_r' Q_y C_r Phi_i;  eq. 12: F2 = -2 sum_i Psi_i' C_r' Q_y Pi_i,
    # the reference entering as y_ref - C_r x_eq
    F = np.empty((Nm, n + N * n_r))
    np.matmul(QCrPsi.T, CrPhi, out=F[:, :n])
    F[:, :n] *= 2.0
    np.multiply(QCrPsi.T, -2.0, out=F[:, n:])
    del QCrPsi
    if u_target is not None:
        # sum_i (v_i - u_s)' Q_u (v_i - u_s): the eq. 10 input term moved to the target u_s
        u_target = np.asarray(u_target, float)
        F[:, :n] -= 2.0 * np.tile(Q_u @ u_target, (N, 1))
    if P_N is not None:
        # beyond the paper: e_N = (Phi_N - X) dxi + Psi_N v - C_r'(r_N - y_eq), cost e_N' P_N e_N
        Psi_N, Phi_N = Psi3[-1], Phi3[-1]
        PPsi = P_N @ Psi_N
        H += 2.0 * (Psi_N.T @ PPsi)
        Phi_e = Phi_N if x_target is None else Phi_N - x_target
        F[:, :n] += 2.0 * (PPsi.T @ Phi_e)
        F[:, n + (N - 1) * n_r:] -= 2.0 * (PPsi.T @ C_r.T)
    # eq. 13 (F3) vanishes: the input reference is u_eq (erratum of eq. 7) and v = u - u_eq.
    y_eq = np.tile(C_r @ x_eq, N)
    f_const = -(F[:, n:] @ y_eq)   # F2 (y_ref - y_eq) = F2 y_ref - F2 y_eq

    # eqs. 14-15: y_c_min <= C_c (x_eq + Phi_i dxi + Psi_i v) <= y_c_max
    A_ang = np.matmul(C_c, Psi3).reshape(N * n_c, Nm)
    G_ang = np.hstack([-np.matmul(C_c, Phi3).reshape(N * n_c, n), np.zeros((N * n_c, m))])
    yc_eq = np.tile(C_c @ x_eq, N)
    lo_ang, hi_ang = np.tile(y_c_min, N) - yc_eq, np.tile(y_c_max, N) - yc_eq
    # eq. 16: delta_min <= u(k+i) - u(k+i-1) <= delta_max, u(k-1) the previous applied command
    G_rate = np.zeros((Nm, n + m))
    G_rate[:m, n:] = np.eye(m)                               # G2 of eq. 16/19 (u(k-1), erratum of eq. 17)
    lo_rate, hi_rate = _per_step(delta_min, N, m), _per_step(delta_max, N, m)
    # eq. 20: u_min <= u(k+i) <= u_max
    v_lb, v_ub = np.tile(u_min - u_eq, N), np.tile(u_max - u_eq, N)

    G_bound = np.zeros((Nm, n + m))
    if P is not None and u_target is not None:               # v = P z + S dxi, S = 1 (x) u_target
        S_t = np.tile(u_target, (N, 1))
        F[:, :n] += H @ S_t                                  # 1/2 v'Hv: the cross term z'P'H S dxi
        G_ang[:, :n] -= A_ang @ S_t
        G_rate[:m, :n] -= u_target                           # D S: only the first move differs
        G_bound[:, :n] = -S_t
    if P is None:                                            # v = z_u: no products with an identity
        n_z_u = Nm
        Hz, Fz, fz_c = H, F, f_const
        A_ang_z = A_ang
        D_z = np.eye(Nm)
        D_z[np.arange(m, Nm), np.arange(Nm - m)] = -1.0      # u(k+i) - u(k+i-1)
        rows_A, rows_G, lo, hi = [D_z], [G_rate], [lo_rate], [hi_rate]
        z_lb, z_ub = v_lb, v_ub                              # input bounds stay simple bounds
    else:
        n_z_u = P.shape[1]
        HP = H @ P
        Hz = P.T @ HP                                        # eq. 25: H_r = P' H P
        Fz = P.T @ F                                         # F_r = P' F
        Fu = None if Fu is None else P.T @ Fu
        fz_c = P.T @ f_const
        A_ang_z = A_ang @ P
        D_z = P.copy()
        D_z[m:] -= P[:-m]
        rows_A, rows_G = [D_z, P], [G_rate, G_bound]         # input bounds become rows of A_r
        lo, hi = [lo_rate, v_lb], [hi_rate, v_ub]
        z_lb, z_ub = np.full(n_z_u, -INF), np.full(n_z_u, INF)
    n_ang = N * n_c
    n_s = n_c if soft else 0
    n_rest = sum(r.shape[0] for r in rows_A)
    n_ang_rows = 2 * n_ang if soft else n_ang
    A_all = np.zeros((n_ang_rows + n_rest, n_z_u + n_s))
    G_all = np.empty((n_ang_rows + n_rest, n + m))
    if soft:
        # One slack per constrained output, shared by all steps and both sides (an L-infinity
        # exact penalty): lo - s <= C_c xi <= hi + s. Split each angle row into an upper and a
        # lower row so that the slack enters with the right sign.
        S = np.tile(np.eye(n_c), (N, 1))
        A_all[:n_ang, :n_z_u] = A_ang_z
        A_all[:n_ang, n_z_u:] = -S
        A_all[n_ang:2 * n_ang, :n_z_u] = A_ang_z
        A_all[n_ang:2 * n_ang, n_z_u:] = S
        G_all[:n_ang] = G_ang
        G_all[n_ang:2 * n_ang] = G_ang
        c_lo = [np.full(n_ang, -INF), lo_ang]
        c_hi = [hi_ang, np.full(n_ang, INF)]
        Hs = np.zeros((n_z_u + n_s, n_z_u + n_s))
        Hs[:n_z_u, :n_z_u] = Hz
        Hs[n_z_u:, n_z_u:] = np.diag(np.broadcast_to(np.asarray(slack_quadratic, float), (n_s,)))
        Hz = Hs
        Fz = np.vstack([Fz, np.zeros((n_s, Fz.shape[1]))])
        Fu = None if Fu is None else np.vstack([Fu, np.zeros((n_s, m))])
        fz_c = np.concatenate([fz_c, np.full(n_s, slack_linear)])
        z_lb = np.concatenate([z_lb, np.zeros(n_s)])
        z_ub = np.concatenate([z_ub, np.full(n_s, INF)])
    else:
        A_all[:n_ang] = A_ang_z
        G_all[:n_ang] = G_ang
        c_lo, c_hi = [lo_ang], [hi_ang]
    r = n_ang_rows
    for Ar, Gr in zip(rows_A, rows_G):
        A_all[r:r + Ar.shape[0], :n_z_u] = Ar
        G_all[r:r + Ar.shape[0]] = Gr
        r += Ar.shape[0]
    c_lo, c_hi = np.concatenate(c_lo + lo), np.concatenate(c_hi + hi)
    to_moves = np.zeros((Nm, n_z_u + n_s))
    if P is None:
        to_moves[:, :Nm] = np.eye(Nm)
    else:
        to_moves[:, :n_z_u] = P
    Hz = 0.5 * (Hz + Hz.T)
    earlier = None if P is not None else _earlier(N, m, n_c, n_s, n_ang_rows // n_ang, n_rest // Nm)
    qp = QPData(H=Hz, Fd=Fz, f_c=fz_c, A=A_all, G=G_all, c_lo=c_lo, c_hi=c_hi, z_lb=z_lb, z_ub=z_ub,
                to_moves=to_moves, n_slack=n_s, angle_rows=slice(0, n_ang_rows), Phi=Phi, Psi=Psi,
                earlier=earlier, Fu=Fu, kept_slacks=soft_outputs if soft else 0,
                output_of_row=np.tile(np.arange(n_c), n_ang_rows // n_c))
    if output_steps is None or np.all(output_steps):
        return qp
    keep = np.ones(A_all.shape[0], dtype=bool)
    keep[:n_ang_rows] = np.tile(np.asarray(output_steps, dtype=bool).reshape(N * n_c), n_ang_rows // n_ang)
    return _keep_rows(qp, keep, slice(0, int(keep[:n_ang_rows].sum())))


def _keep_rows(qp: QPData, keep: np.ndarray, angle_rows: slice) -> QPData:
    """qp with only the rows of A where `keep` (order unchanged), its shift map on them (a
    constraint whose one-step-earlier twin was dropped has none: -1)."""
    earlier = qp.earlier
    if earlier is not None:
        n_z = qp.H.shape[0]
        new = np.full(n_z + keep.size, -1)
        new[:n_z] = np.arange(n_z)
        new[n_z + np.flatnonzero(keep)] = n_z + np.arange(int(keep.sum()))
        kept = np.concatenate([np.arange(n_z), n_z + np.flatnonzero(keep)])
        earlier = np.where(earlier[kept] >= 0, new[np.maximum(earlier[kept], 0)], -1)
    out = None if qp.output_of_row is None else qp.output_of_row[keep[:qp.output_of_row.size]]
    return dataclasses.replace(qp, A=np.ascontiguousarray(qp.A[keep]), G=np.ascontiguousarray(qp.G[keep]),
                               c_lo=qp.c_lo[keep], c_hi=qp.c_hi[keep], angle_rows=angle_rows, earlier=earlier,
                               output_of_row=out)


def _earlier(N: int, m: int, n_c: int, n_s: int, ang_blocks: int, move_blocks: int) -> np.ndarray:
    """QPData.earlier of the full QP: bounds on the N m moves, n_s slack bounds, then
    `ang_blocks` blocks of N n_c angle rows and `move_blocks` blocks of N m move rows (each
    block step-major: the same constraint one step earlier sits n_c or m entries before)."""
    def shifted(k: int, start: int) -> np.ndarray:
        i = np.arange(N * k)
        return np.where(i >= k, start + i - k, -1)
    parts = [shifted(m, 0), N * m + np.arange(n_s)]   # move bounds; slack bounds (no step) onto themselves
    start = N * m + n_s
    for k, count in ((n_c, ang_blocks), (m, move_blocks)):
        for _ in range(count):
            parts.append(shifted(k, start))
            start += N * k
    return np.concatenate(parts)


def reduce_rows(qp: QPData, params: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> QPData:
    """The same QP without the constant-bound rows (a zero row of G, outside the angle rows)
    that the other constant rows and the variable bounds imply, and without their implied
    sides (set to +-inf). The feasible set is unchanged for every state, so the solution is
    too; the solver works on fewer rows (parametrized paper QP: 600 -> 224). Redundancy is
    decided by interval arithmetic against the variable bounds, then (in few variables) by
    DAQP's minimal-representation routine (one LP per row, in C).

    `params` = (T, s_lo, s_hi): rows whose bounds move as c + G_i x with G_i = +-T_j (the
    offset-free input bounds, moved by the input target s = T x) are decided too, on the polytope
    lifted by s in the box [s_lo, s_hi]: a row dropped is implied for every s in that box, so the
    caller must solve the unreduced QP when s leaves it (MPC does). Kept rows are ordered angle
    rows, moving rows, constant rows."""
    import daqp

    n_rows = qp.A.shape[0]
    ang = np.zeros(n_rows, dtype=bool)
    ang[qp.angle_rows] = True
    moving = np.any(qp.G != 0, axis=1)
    const = ~ang & ~moving
    sel = np.zeros(n_rows, dtype=int)             # the parameter of a parametric row, +-(j + 1)
    if params is not None:
        T = np.asarray(params[0], float)
        for j, t in enumerate(T):
            if np.any(t):
                sel[~ang & np.all(qp.G == t, axis=1)] = j + 1
                sel[~ang & np.all(qp.G == -t, axis=1)] = -(j + 1)
    idx = np.flatnonzero(const | (sel != 0))
    if idx.size == 0:
        return qp
    par = sel[idx]
    cols = np.flatnonzero(np.any(qp.A[idx] != 0, axis=0))
    Ac = qp.A[np.ix_(idx, cols)]
    lo, hi = qp.c_lo[idx], qp.c_hi[idx]
    zero = ~np.any(Ac != 0, axis=1) & (par == 0)
    up, dn = np.isfinite(hi) & ~zero, np.isfinite(lo) & ~zero
    lb, ub = qp.z_lb[cols], qp.z_ub[cols]
    # sides the variable bounds alone imply (interval arithmetic: exact for a box; constant rows)
    Ap, An = np.maximum(Ac, 0), np.minimum(Ac, 0)
    with np.errstate(invalid="ignore"):
        row_max = np.where(Ap != 0, Ap * ub, 0).sum(1) + np.where(An != 0, An * lb, 0).sum(1)
        row_min = np.where(Ap != 0, Ap * lb, 0).sum(1) + np.where(An != 0, An * ub, 0).sum(1)
    box_hi, box_lo = (row_max <= hi) & (par == 0), (row_min >= lo) & (par == 0)
    up &= ~box_hi
    dn &= ~box_lo
    redundant = np.zeros(int(up.sum() + dn.sum()), dtype=bool)
    blb, bub = np.isfinite(lb), np.isfinite(ub)
    if 0 < cols.size <= MINREP_MAX_COLUMNS:
        # minrep wants a bounded, nonempty polytope: the constant rows of the parametrized QP are
        # one (the input bounds on v = P p); one LP per row, so only for few columns (the full
        # QP's constant rows, rate limits between moves, are never implied: the rate range is
        # narrower than the box). A parametric row lo + c s_j <= a'z <= hi + c s_j is the row
        # [a, -c e_j] of the lifted variables (z, s), with s_lo <= s <= s_hi.
        k = 0 if params is None else len(params[1])
        Al = np.zeros((idx.size, cols.size + k))
        Al[:, :cols.size] = Ac
        pr = np.flatnonzero(par)
        Al[pr, cols.size + np.abs(par[pr]) - 1] = -np.sign(par[pr])
        eye = np.eye(cols.size + k)
        s_lo = np.asarray(params[1], float) if k else np.zeros(0)
        s_hi = np.asarray(params[2], float) if k else np.zeros(0)
        blb, bub = np.r_[blb, np.ones(k, bool)], np.r_[bub, np.ones(k, bool)]
        rows = np.vstack([Al[up], -Al[dn], eye[bub], -eye[blb]])
        rhs = np.concatenate([hi[up], -lo[dn], np.r_[ub, s_hi][bub], -np.r_[lb, s_lo][blb]])
        if rows.shape[0] and np.all(np.isfinite(rhs)):
            redundant = np.asarray(daqp.minrep(np.ascontiguousarray(rows), np.ascontiguousarray(rhs)),
                                   dtype=bool)
    n_up, n_dn = int(up.sum()), int(dn.sum())
    drop_hi = np.zeros(idx.size, dtype=bool)
    drop_lo = np.zeros(idx.size, dtype=bool)
    drop_hi[np.flatnonzero(up)] = redundant[:n_up]
    drop_lo[np.flatnonzero(dn)] = redundant[n_up:n_up + n_dn]
    drop_hi |= ~np.isfinite(hi) | box_hi
    drop_lo |= ~np.isfinite(lo) | box_lo
    zero_ok = zero & (lo <= 0) & (hi >= 0)
    gone = (drop_hi & drop_lo) | zero_ok
    c_lo, c_hi = qp.c_lo.copy(), qp.c_hi.copy()
    c_hi[idx[drop_hi]] = INF
    c_lo[idx[drop_lo]] = -INF
    keep = np.ones(n_rows, dtype=bool)
    keep[idx[gone]] = False
    order = np.concatenate([np.flatnonzero(keep & ang), np.flatnonzero(keep & ~ang & moving),
                            np.flatnonzero(keep & const)])   # the moving rows lead (one product forms them)
    if not np.all(order[:qp.angle_rows.stop] == np.arange(qp.angle_rows.stop)):
        raise ValueError("reduce_rows: the angle rows must lead the QP's rows")
    earlier = qp.earlier
    if earlier is not None:                       # the shift map on the kept, reordered rows
        n_z = qp.H.shape[0]
        new = np.full(n_z + n_rows, -1)
        new[:n_z] = np.arange(n_z)
        new[n_z + order] = n_z + np.arange(order.size)
        kept = np.concatenate([np.arange(n_z), n_z + order])
        earlier = np.where(earlier[kept] >= 0, new[np.maximum(earlier[kept], 0)], -1)
    return dataclasses.replace(qp, A=np.ascontiguousarray(qp.A[order]), G=np.ascontiguousarray(qp.G[order]),
                               c_lo=c_lo[order], c_hi=c_hi[order], rows_removed=qp.rows_removed + int((~keep).sum()),
                               earlier=earlier)
