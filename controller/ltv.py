"""LTVMPC: `prediction = "ltv"`, the MPC that relinearises the nonlinear model along its own plan
each sample (a real-time iteration: one QP per sample, warm-started from the last plan).

Each step, from the measured (estimated) state x0:
1. the linearisation inputs U_bar: the last optimal plan shifted one sample (the first step, and
   after `reset`, the reference's feed-forward from differential flatness);
2. X_bar: x0 simulated under U_bar by the discrete model (controller.ltv_model, RK4 of eq. 1),
   and A_i, B_i its exact Jacobians along (X_bar, U_bar): the time-varying eq. (2);
3. the condensed prediction x_i = x_hat_i + S_i z (the time-varying eqs. 3-5), with
   - the full MPC: u_i = U_bar_i + z_i (N m moves),
   - the parametrized MPC: u_i = u_tgt_i + sum_l e^{lambda_l i tau_s} p_l (eq. 22 about the
     feed-forward target instead of hover), S_{i+1} = A_i S_i + B_i E_i: 12 x n_p per step, O(N);
4. the paper's cost (eqs. 8-13) on the regulated outputs, the input paid away from the target
   u_tgt = the feed-forward rotor speeds (with the offset-free disturbance's first-order
   correction), and its constraints (eqs. 14-20: soft angle box, rotor bounds, rate limits);
5. one QP, its first move applied, its plan kept for the next sample.

The state is x (12) or [x; d_hat] (18, offset-free): the disturbance accelerations enter the
prediction as they enter the estimator's model. psi is compared to its reference the short way
(the model itself holds at any psi: no yaw frame needed). The model is exact in the rotor speeds:
the virtual input of the hover prediction does not apply."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from controller.basis import ExponentialBasis
from controller.ltv_model import DEFAULT_SUBSTEPS, DiscreteModel
from controller.model import N_INPUTS, N_STATES, LinearModel, QuadrotorModel
from controller.mpc import (CONSTRAINED, REGULATED, MPCConfig, SolveInfo, angle_margin, rotor_rate_limits,
                            terminal_weight)
from controller.offset_free import wrap_angle
from controller.qp import selection

SLACK_QUADRATIC = 1e2      # as controller.qp.build_qp: the soft angle rows' slack price (+ slack_weight)
TARGET_MARGIN = 5.0        # rad/s kept between the input target and the rotor limits (as LoopController)
BIG = 1e20


@dataclass(frozen=True)
class FeedforwardWindow:
    """The reference's feed-forward over one horizon: states x (N + 1, 12) at k..k+N, rotor speeds
    u (N, 4) at k..k+N-1; optionally their derivatives with respect to the offset-free disturbances
    dx_dd (N + 1, 12, 6), du_dd (N, 4, 6) (controller.flatness.Feedforward)."""
    x: np.ndarray
    u: np.ndarray
    dx_dd: np.ndarray | None = None
    du_dd: np.ndarray | None = None


@dataclass
class LTVQP:
    """One sample's condensed QP: min 1/2 z'Hz + f'z, lo <= A z <= hi, lb <= z <= ub; z = [moves or
    p; slacks]. x_hat (N, 12), S (N, 12, n_z_u): the prediction x_i = x_hat_i + S_i z (i = 1..N)."""
    H: np.ndarray
    f: np.ndarray
    A: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    x_hat: np.ndarray
    S: np.ndarray
    u_base: np.ndarray
    n_slack: int


def hover_window(model: QuadrotorModel, y_ref: np.ndarray) -> FeedforwardWindow:
    """The feed-forward of a reference held still at each row of y_ref ((N + 1, 4)): hover there."""
    N1 = y_ref.shape[0]
    x = np.zeros((N1, N_STATES))
    x[:, list(REGULATED)] = y_ref
    return FeedforwardWindow(x=x, u=np.full((N1 - 1, N_INPUTS), model.params.omega_hover))


class LTVMPC:
    """Linear time-varying MPC along the plan (real-time iteration); `step` as MPC.step, with the
    horizon's feed-forward as an optional argument (hover at the reference when not given)."""

    prediction = "ltv"

    def __init__(self, model: QuadrotorModel, lin: LinearModel, config: MPCConfig | None = None,
                 offset_free: bool = False, substeps: int = DEFAULT_SUBSTEPS):
        """`lin` is the hover linearisation (12 states) at the same tau_s: its discrete model gives
        the terminal cost (rotated into the terminal yaw) and the angle margin, as for MPC."""
        self.config = cfg = (config or MPCConfig()).validated()
        self.model, self.lin = model, lin
        self.offset_free = bool(offset_free)
        p = model.params
        self.tau_s, self.N, self.m = lin.tau_s, cfg.horizon, N_INPUTS
        self.n = N_STATES + (6 if offset_free else 0)
        self.dm = DiscreteModel(model, lin.tau_s, substeps)
        self.u_min = cfg.u_min
        self.u_max = p.omega_max if cfg.u_max is None else cfg.u_max
        d_lo, d_hi = rotor_rate_limits(p, lin.tau_s)
        self.delta_min = d_lo if cfg.delta_min is None else cfg.delta_min
        self.delta_max = d_hi if cfg.delta_max is None else cfg.delta_max
        if not cfg.u_min < p.omega_hover < self.u_max:
            raise ValueError(f"the hover command {p.omega_hover:.1f} rad/s must lie inside [u_min, u_max] = "
                             f"[{cfg.u_min}, {self.u_max}]")
        self.C_r, self.C_c = selection(REGULATED, N_STATES), selection(CONSTRAINED, N_STATES)
        self.Q_y = np.diag(cfg.Q_y) if np.ndim(cfg.Q_y) == 1 else np.asarray(cfg.Q_y, float)
        self.Q_u = np.diag(cfg.Q_u) if np.ndim(cfg.Q_u) == 1 else np.asarray(cfg.Q_u, float)
        self.angle_margin = angle_margin(lin.B[:N_STATES], self.C_c, self.delta_min, self.delta_max,
                                         cfg.torque_uncertainty)
        self.limit = math.radians(cfg.angle_limit_deg - cfg.angle_backoff_deg) - self.angle_margin
        if self.limit <= 0:
            raise ValueError(f"MPCConfig.torque_uncertainty = {cfg.torque_uncertainty!r} leaves no angle room")
        self.P_N = (terminal_weight(lin.A[:N_STATES, :N_STATES], lin.B[:N_STATES], self.C_r, self.Q_y, self.Q_u)
                    if cfg.terminal_cost else None)
        self.E = None if cfg.parametrization is None else _basis_blocks(cfg.parametrization, self.N, lin.tau_s)
        self.n_z_u = N_INPUTS * self.N if self.E is None else self.E.shape[2]
        self.n_slack = 2 if cfg.soft_constraints else 0
        self.last = SolveInfo()
        self.reset()

    # ------------------------------------------------------------------ interface of MPC
    @property
    def n_variables(self) -> int:
        return self.n_z_u + self.n_slack

    @property
    def previous_command(self) -> np.ndarray:
        return self._u_prev.copy()

    @property
    def plan(self) -> np.ndarray | None:
        """The last optimal plan u(k..k+N-1) (N, 4) [rad/s], or None before the first solve."""
        return None if self._plan is None else self._plan.copy()

    def reset(self) -> None:
        """Back to hover: previous command hover, no plan (the next step linearises along the
        feed-forward)."""
        self._u_prev = np.full(N_INPUTS, self.model.params.omega_hover)
        self._plan = None
        self._shift = 0

    def step(self, xi, y_ref, u_prev=None, feedforward: FeedforwardWindow | None = None) -> np.ndarray:
        """One real-time iteration: state xi (12, or 18 with d_hat), reference y_ref (4,) held or
        (N, 4) over k+1..k+N, previous command u_prev (4,) [rad/s] (default: the last returned),
        the horizon's feed-forward (default: hover at the reference). Returns u(k) [rad/s]."""
        t0 = time.perf_counter()
        x0, d, r, ff, up = self._inputs(xi, y_ref, u_prev, feedforward)
        U_bar = self._linearisation_inputs(ff, d)
        qp = self.build(x0, d, r, ff, up, U_bar)
        z, info = self._solve(qp)
        if z is None:
            self._shift += 1
            u = np.clip(U_bar[0], self.u_min, self.u_max)
            self._plan = None if self._plan is None else U_bar
        else:
            plan = qp.u_base + self._moves(z)
            self._plan, self._shift = plan, 0
            u = plan[0].copy()
        self._u_prev = u
        info.step_time = time.perf_counter() - t0
        self.last = info
        return u

    def solve_converged(self, xi, y_ref, u_prev=None, feedforward: FeedforwardWindow | None = None,
                        tol: float = 1e-9, max_iter: int = 50) -> tuple[np.ndarray, int]:
        """The real-time iteration repeated at the same state until the plan stops changing (its
        largest move below tol rad/s): the nonlinear MPC's solution (sequential QP, Gauss-Newton).
        Returns the plan (N, 4) and the iterations; the controller's plan is left at it."""
        x0, d, r, ff, up = self._inputs(xi, y_ref, u_prev, feedforward)
        U_bar = self._linearisation_inputs(ff, d)
        for it in range(1, max_iter + 1):
            qp = self.build(x0, d, r, ff, up, U_bar)
            z, _ = self._solve(qp)
            if z is None:
                raise RuntimeError("solve_converged: a QP failed")
            plan = qp.u_base + self._moves(z)
            change = float(np.max(np.abs(plan - U_bar)))
            U_bar = plan
            if change < tol:
                break
        self._plan, self._shift = U_bar, 0
        return U_bar.copy(), it

    # ------------------------------------------------------------------ the pieces
    def _inputs(self, xi, y_ref, u_prev, feedforward):
        xi = np.asarray(xi, float)
        if xi.shape != (self.n,):
            raise ValueError(f"xi has shape {xi.shape}: expected ({self.n},)")
        if not np.all(np.isfinite(xi)):
            raise ValueError(f"xi[{int(np.flatnonzero(~np.isfinite(xi))[0])}] is not finite")
        x0 = xi[:N_STATES].copy()
        d = xi[N_STATES:] if self.offset_free else np.zeros(6)
        y = np.asarray(y_ref, float)
        if y.shape == (4,):
            r = np.tile(y, (self.N, 1))
        elif y.shape == (self.N, 4):
            r = y.copy()
        else:
            raise ValueError(f"y_ref has shape {y.shape}: expected (4,) or (horizon={self.N}, 4)")
        if not np.all(np.isfinite(r)):
            raise ValueError("y_ref contains a non-finite value")
        x0[10] = r[0, 3] + wrap_angle(x0[10] - r[0, 3])     # psi the short way to its reference
        if feedforward is None:
            ff = hover_window(self.model, np.vstack([r[:1], r]))
        else:
            ff = feedforward
            if ff.x.shape != (self.N + 1, N_STATES) or ff.u.shape != (self.N, N_INPUTS):
                raise ValueError(f"feedforward: x {ff.x.shape}, u {ff.u.shape}; expected ({self.N + 1}, 12), "
                                 f"({self.N}, 4)")
        up = self._u_prev if u_prev is None else np.asarray(u_prev, float)
        if up.shape != (N_INPUTS,) or not np.all(np.isfinite(up)):
            raise ValueError(f"u_prev = {u_prev!r}: expected {N_INPUTS} finite rotor speeds [rad/s]")
        return x0, d, r, ff, up

    def targets(self, ff: FeedforwardWindow, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Input target (N, 4) and terminal state target (12,): the feed-forward, corrected to first
        order for the disturbance d, the input kept TARGET_MARGIN inside the rotor range."""
        u_t = ff.u if ff.du_dd is None or not np.any(d) else ff.u + ff.du_dd @ d
        x_t = ff.x[-1] if ff.dx_dd is None or not np.any(d) else ff.x[-1] + ff.dx_dd[-1] @ d
        return np.clip(u_t, self.u_min + TARGET_MARGIN, self.u_max - TARGET_MARGIN), x_t

    def _linearisation_inputs(self, ff: FeedforwardWindow, d: np.ndarray) -> np.ndarray:
        """U_bar: the last plan shifted by the samples since, its tail the target; else the target."""
        u_t, _ = self.targets(ff, d)
        if self._plan is None:
            return u_t.copy()
        k = self._shift + 1
        if k >= self.N:
            return u_t.copy()
        return np.vstack([self._plan[k:], u_t[self.N - k:]])

    def _moves(self, z: np.ndarray) -> np.ndarray:
        """u - u_base (N, 4) of the QP's solution z."""
        zu = z[:self.n_z_u]
        if self.E is None:
            return zu.reshape(self.N, N_INPUTS)
        return self.E @ zu

    def build(self, x0, d, r, ff: FeedforwardWindow, u_prev, U_bar) -> LTVQP:
        """The condensed QP of one sample, linearised along (x0, U_bar)."""
        N, m, n = self.N, N_INPUTS, N_STATES
        X = np.empty((N + 1, n))
        X[0] = x0
        X[1:] = self.dm.rollout(x0, U_bar, d)
        _, A, B = self.dm.jacobians(X[:-1], U_bar, d)
        u_t, x_t = self.targets(ff, d)
        if self.E is None:
            u_base, Ez = U_bar, None
        else:
            u_base, Ez = u_t, self.E                         # (N, 4), (N, 4, n_p)
        nz = self.n_z_u
        # x_i = X_i + g_i + S_i z: g the response to u_base - U_bar, S to the decision variables
        S = np.zeros((N + 1, n, nz))
        g = np.zeros((N + 1, n))
        du = u_base - U_bar
        for i in range(N):                                   # the recursion of the time-varying eqs. 3-5
            g[i + 1] = A[i] @ g[i] + B[i] @ du[i]
            S[i + 1] = A[i] @ S[i]
            if Ez is None:
                S[i + 1][:, i * m:(i + 1) * m] += B[i]
            else:
                S[i + 1] += B[i] @ Ez[i]
        x_hat = X[1:] + g[1:]
        S = S[1:]
        Cr, Cc = self.C_r, self.C_c
        R = np.einsum("rn,inz->irz", Cr, S).reshape(N * 4, nz)          # C_r S_i stacked
        e = (x_hat @ Cr.T - r).ravel()                                  # C_r x_hat_i - r_i
        psi_rows = np.arange(3, 4 * N, 4)
        Qbig = np.kron(np.eye(N), self.Q_y)
        H = 2.0 * R.T @ Qbig @ R
        f = 2.0 * R.T @ (Qbig @ e)
        # the input paid away from the target (eq. 10's Q_u term about u_tgt instead of u_eq)
        w = (u_base - u_t).ravel()
        if Ez is None:
            H += 2.0 * np.kron(np.eye(N), self.Q_u)
            f += 2.0 * (np.kron(np.eye(N), self.Q_u) @ w)
            Emat = None
        else:
            Emat = Ez.reshape(N * m, nz)
            QE = np.kron(np.eye(N), self.Q_u) @ Emat
            H += 2.0 * Emat.T @ QE
            f += 2.0 * QE.T @ w
        if self.P_N is not None:                             # terminal cost, turned into the terminal yaw
            T = _yaw_turn(x_t[10])
            P = T.T @ self.P_N @ T
            H += 2.0 * S[-1].T @ P @ S[-1]
            f += 2.0 * S[-1].T @ P @ (x_hat[-1] - x_t)
        del psi_rows
        # constraints: angles (eqs. 14-15), soft with one slack per angle
        ns = self.n_slack
        A_ang = np.einsum("cn,inz->icz", Cc, S).reshape(N * 2, nz)
        c_ang = (x_hat @ Cc.T).ravel()
        lim = self.limit
        rows, lo, hi = [], [], []
        Sl = np.tile(np.eye(2), (N, 1))
        if ns:
            rows += [np.hstack([A_ang, -Sl]), np.hstack([A_ang, Sl])]
            lo += [np.full(2 * N, -BIG), -lim - c_ang]
            hi += [lim - c_ang, np.full(2 * N, BIG)]
        else:
            rows.append(A_ang)
            lo.append(-lim - c_ang)
            hi.append(lim - c_ang)
        # rates (eq. 16, 19): D u - [u_prev; 0] in [delta_min, delta_max]
        ub_flat = u_base.ravel()
        Du = ub_flat.copy()
        Du[m:] -= ub_flat[:-m]
        Du[:m] -= u_prev
        if Ez is None:
            D = np.eye(N * m)
            D[np.arange(m, N * m), np.arange(N * m - m)] = -1.0
            lb = np.r_[self.u_min - ub_flat, np.zeros(ns)]
            ubd = np.r_[self.u_max - ub_flat, np.full(ns, BIG)]
        else:
            D = Emat.copy()
            D[m:] -= Emat[:-m]
            # rotor bounds (eq. 20) as rows on u_base + E p
            rows.append(np.hstack([Emat, np.zeros((N * m, ns))]))
            lo.append(self.u_min - ub_flat)
            hi.append(self.u_max - ub_flat)
            lb = np.r_[np.full(nz, -BIG), np.zeros(ns)]
            ubd = np.r_[np.full(nz, BIG), np.full(ns, BIG)]
        rows.append(np.hstack([D, np.zeros((N * m, ns))]))
        lo.append(self.delta_min - Du)
        hi.append(self.delta_max - Du)
        Hs = np.zeros((nz + ns, nz + ns))
        Hs[:nz, :nz] = 0.5 * (H + H.T)
        Hs[nz:, nz:] = SLACK_QUADRATIC * np.eye(ns)
        fs = np.r_[f, np.full(ns, self.config.slack_weight)]
        return LTVQP(H=Hs, f=fs, A=np.vstack(rows), lo=np.concatenate(lo), hi=np.concatenate(hi), lb=lb, ub=ubd,
                     x_hat=x_hat, S=S, u_base=u_base, n_slack=ns)

    def _solve(self, qp: LTVQP):
        import daqp

        t0 = time.perf_counter()
        bu = np.r_[qp.ub, qp.hi]
        bl = np.r_[qp.lb, qp.lo]
        x, fval, flag, info = daqp.solve(qp.H, qp.f, qp.A, bu, bl, np.zeros(bu.size, dtype=np.intc),
                                         primal_tol=1e-9)
        dt = time.perf_counter() - t0
        ok = flag > 0 and np.all(np.isfinite(x))
        slack = float(max(0.0, *x[-qp.n_slack:])) if ok and qp.n_slack else 0.0
        status = "optimal" if ok else f"exitflag {flag}"
        return (np.asarray(x) if ok else None), SolveInfo(status, bool(ok), int(info["iterations"]), dt, 0.0,
                                                           float(fval) if ok else float("nan"), slack, not ok)


def _basis_blocks(basis: ExponentialBasis, N: int, tau_s: float) -> np.ndarray:
    """E (N, 4, n_p): row block i of the basis matrix (eq. 22, i = 0..N-1)."""
    P = basis.matrix(N, N_INPUTS, tau_s)
    return P.reshape(N, N_INPUTS, P.shape[1])


def _yaw_turn(psi: float) -> np.ndarray:
    """T (12 x 12): the state seen from the frame turned by psi (x-y position and velocity pairs)."""
    c, s = math.cos(psi), math.sin(psi)
    T = np.eye(N_STATES)
    for i, j in ((0, 2), (1, 3)):
        T[i, i], T[i, j], T[j, i], T[j, j] = c, s, -s, c
    return T
