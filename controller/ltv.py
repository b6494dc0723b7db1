"""LTVMPC: `prediction = "ltv"`, the MPC that relinearises the nonlinear model along its own plan
each sample (a real-time iteration: one QP per sample, warm-started from the last plan).

Each step, from the measured (estimated) state x0:
1. the linearisation trajectory (X_bar, U_bar): the last optimal plan's states and inputs shifted
   one sample (the first step, and after `reset`, the reference's feed-forward from differential
   flatness, controller.flatness);
2. at each of its points the discrete model (controller.ltv_model, RK4 of eq. 1) and its exact
   Jacobians A_i, B_i: the time-varying eq. (2), in multiple-shooting form (the defects
   F(X_bar_i, U_bar_i) - X_bar_i+1 carried in the prediction, so no open-loop simulation of an
   old plan can run away);
3. the condensed prediction x_i = x_hat_i + S_i z (the time-varying eqs. 3-5), with
   - the full MPC: u_i = U_bar_i + z_i (N m moves),
   - the parametrized MPC: u_i = u_tgt_i + sum_l e^{lambda_l i tau_s} p_l (eq. 22 about the
     feed-forward target instead of hover), S_{i+1} = A_i S_i + B_i E_i: 12 x n_p per step, O(N);
4. the paper's cost (eqs. 8-13) on the regulated outputs, the input paid away from the target
   u_tgt = the feed-forward rotor speeds (with the offset-free disturbance's first-order
   correction), and its constraints (eqs. 14-20: soft angle box, rotor bounds, rate limits);
5. one QP, its first move applied, its plan kept for the next sample.

solver = "native" (auto's choice for the parametrized MPC) runs all of it in C, one foreign call
per sample (controller.ltv_step: ctrl_src/ltv_step.c, the QP by qp.c's dual active-set solver);
solver = "daqp" is the step in Python with the model in C (the reference the C step is tested
against, and the full MPC's: its 4 N moves go to DAQP). The C step's sensitivities take the
sample's midpoint partials at every RK4 stage unless solver_options = {"jacobians": "exact"};
`solve_converged` is exact either way.

The state is x (12) or [x; d_hat] (18, offset-free): the disturbance accelerations enter the
prediction as they enter the estimator's model. psi is compared to its reference the short way
(the model itself holds at any psi: no yaw frame needed). The model is exact in the rotor speeds:
the virtual input of the hover prediction does not apply."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from controller.basis import ExponentialBasis
from controller.ltv_model import DEFAULT_SUBSTEPS, DiscreteModel
from controller.model import N_INPUTS, N_STATES, LinearModel, QuadrotorModel
from controller.mpc import (
    CONSTRAINED,
    REGULATED,
    MPCConfig,
    SolveInfo,
    angle_margin,
    rotor_rate_limits,
    terminal_weight,
)
from controller.native import NativeUnavailable, fall_back
from controller.offset_free import wrap_angle
from controller.qp import selection

# controller.ltv_step's flags and qp.h's statuses (here: the step reads them every sample)
_FEEDFORWARD, _SENSITIVITIES, _UPREV, _MIDPOINT = 1, 2, 8, 16
_QP_STATUS = {-1: "infeasible", -4: "iteration_limit", -7: "not_finite"}
SLACK_QUADRATIC = 1e2  # as controller.qp.build_qp: the soft angle rows' slack price (+ slack_weight)
TARGET_MARGIN = 5.0  # rad/s kept between the input target and the rotor limits (as LoopController)
BIG = 1e20
# DAQP's cycle test: with its default 10, the full MPC's QP right after step30's 20 m + 5 m jump
# ended "cycling" after 638 iterations (4 fallbacks on the shifted plan); at 100 it is solved in 483
DAQP_CYCLE_TOL = 100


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


def hover_window(model: QuadrotorModel, y_ref: np.ndarray, sensitivities: tuple | None = None) -> FeedforwardWindow:
    """The feed-forward of a reference held still at each row of y_ref ((N + 1, 4)): hover there;
    with `sensitivities` (hover_sensitivities), their derivatives with respect to the disturbances."""
    N1 = y_ref.shape[0]
    x = np.zeros((N1, N_STATES))
    x[:, list(REGULATED)] = y_ref
    u = np.full((N1 - 1, N_INPUTS), model.params.omega_hover)
    if sensitivities is None:
        return FeedforwardWindow(x=x, u=u)
    dx0, du0 = sensitivities
    c, s = math.cos(y_ref[-1, 3]), math.sin(y_ref[-1, 3])
    dx = dx0.copy()  # the tilt that holds d_x, d_y turns with psi
    dx[:, :2] = dx0[:, :2] @ np.array([[c, s], [-s, c]])
    return FeedforwardWindow(
        x=x, u=u, dx_dd=np.broadcast_to(dx, (N1, N_STATES, 6)), du_dd=np.broadcast_to(du0, (N1 - 1, N_INPUTS, 6))
    )


def hover_sensitivities(model: QuadrotorModel) -> tuple[np.ndarray, np.ndarray]:
    """d(x, u)/dd (12 x 6, 4 x 6) of the hover feed-forward at psi = 0 (controller.flatness)."""
    from controller.flatness import Flatness, hover_jets

    ff = Flatness(model.params)(hover_jets(np.array([[0.0, 0.0, 10.0, 0.0]])), sensitivities=True)
    return ff.dx_dd[0], ff.du_dd[0]


class LTVMPC:
    """Linear time-varying MPC along the plan (real-time iteration); `step` as MPC.step, with the
    horizon's feed-forward as an optional argument (hover at the reference when not given)."""

    prediction = "ltv"

    def __init__(
        self,
        model: QuadrotorModel,
        lin: LinearModel,
        config: MPCConfig | None = None,
        offset_free: bool = False,
        substeps: int = DEFAULT_SUBSTEPS,
    ):
        """`lin` is the hover linearisation (12 states) at the same tau_s: its discrete model gives
        the terminal cost (rotated into the terminal yaw) and the angle margin, as for MPC."""
        self.config = cfg = replace(config or MPCConfig(), prediction="ltv").validated()
        if np.any(cfg.Q_du) or cfg.max_speed is not None or cfg.rate_reserve or cfg.slack_quadratic != SLACK_QUADRATIC:
            raise ValueError(
                "MPCConfig.Q_du, max_speed, rate_reserve and slack_quadratic are options of the hover "
                f'prediction (controller.mpc.MPC): with prediction = "ltv" leave them at 0, None, 0 '
                f"and {SLACK_QUADRATIC:g}"
            )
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
            raise ValueError(
                f"the hover command {p.omega_hover:.1f} rad/s must lie inside [u_min, u_max] = "
                f"[{cfg.u_min}, {self.u_max}]"
            )
        self.C_r, self.C_c = selection(REGULATED, N_STATES), selection(CONSTRAINED, N_STATES)
        self.Q_y = np.diag(cfg.Q_y) if np.ndim(cfg.Q_y) == 1 else np.asarray(cfg.Q_y, float)
        self.Q_u = np.diag(cfg.Q_u) if np.ndim(cfg.Q_u) == 1 else np.asarray(cfg.Q_u, float)
        self.angle_margin = angle_margin(
            lin.B[:N_STATES], self.C_c, self.delta_min, self.delta_max, cfg.torque_uncertainty
        )
        self.limit = math.radians(cfg.angle_limit_deg - cfg.angle_backoff_deg) - self.angle_margin
        if self.limit <= 0:
            raise ValueError(f"MPCConfig.torque_uncertainty = {cfg.torque_uncertainty!r} leaves no angle room")
        self.P_N = (
            terminal_weight(lin.A[:N_STATES, :N_STATES], lin.B[:N_STATES], self.C_r, self.Q_y, self.Q_u)
            if cfg.terminal_cost
            else None
        )
        self.E = None if cfg.parametrization is None else _basis_blocks(cfg.parametrization, self.N, lin.tau_s)
        self.n_z_u = N_INPUTS * self.N if self.E is None else self.E.shape[2]
        self.n_slack = 2 if cfg.soft_constraints else 0
        self._compiled = None  # controller.ltv_native's C linearisation (solver = "daqp")
        self._hover_dd = hover_sensitivities(model) if self.offset_free else None
        self._setup_qp()
        self._native = None  # solver = "native": the whole step in C (controller.ltv_step)
        if cfg.solver == "native":
            from controller.ltv_step import NativeLTVStep

            options = _native_options(cfg.solver_options)
            # the real-time step's sensitivities: the sample's midpoint partials at all four RK4 stages
            # (1e-4 of A, B off on the eight, a quarter of the partials' cost) unless asked exact;
            # solve_converged is always exact
            self._native_flags = _UPREV | (_MIDPOINT if options.pop("jacobians", "midpoint") == "midpoint" else 0)
            self._native = NativeLTVStep(self, **options)
        else:
            self._compile()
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
        if self._native is not None:
            return self._native.plan.copy() if self._native.has_plan else None
        return None if self._plan is None else self._plan.copy()

    def reset(self) -> None:
        """Back to hover: previous command hover, no plan (the next step linearises along the
        feed-forward)."""
        self._u_prev = np.full(N_INPUTS, self.model.params.omega_hover)
        self._plan = self._plan_x = None
        self._shift = 0
        self._sense: dict = {}
        if self._native is not None:
            self._native.reset()

    def step(self, xi, y_ref, u_prev=None, feedforward: FeedforwardWindow | None = None) -> np.ndarray:
        """One real-time iteration: state xi (12, or 18 with d_hat), reference y_ref (4,) held or
        (N, 4) over k+1..k+N, previous command u_prev (4,) [rad/s] (default: the last returned),
        the horizon's feed-forward (default: hover at the reference). Returns u(k) [rad/s]."""
        t0 = time.perf_counter()
        if self._native is not None:
            return self._native_step(t0, xi, y_ref, u_prev, feedforward)
        x0, d, r, ff, up = self._inputs(xi, y_ref, u_prev, feedforward)
        X_bar, U_bar = self._linearisation_trajectory(ff, d)
        qp = self.build(x0, d, r, ff, up, X_bar, U_bar)
        z, info = self._solve(qp)
        if z is None:  # never fail mid-flight: the plan shifted on
            self._shift += 1
            u = np.clip(U_bar[0], self.u_min, self.u_max)
        else:
            self._keep(x0, qp, z)
            u = self._plan[0].copy()
        self._u_prev = u
        info.step_time = time.perf_counter() - t0
        self.last = info
        return u

    def solve_converged(
        self,
        xi,
        y_ref,
        u_prev=None,
        feedforward: FeedforwardWindow | None = None,
        tol: float = 1e-9,
        max_iter: int = 50,
    ) -> tuple[np.ndarray, int]:
        """The real-time iteration repeated at the same state until the plan stops changing (its
        largest move below tol rad/s): the nonlinear MPC's solution (sequential QP, Gauss-Newton).
        Returns the plan (N, 4) and the iterations; the controller's plan is left at it."""
        if self._native is not None:
            from controller.ltv_step import ITERATE, SOLVED

            c = self._native
            flags = self._native_inputs(xi, y_ref, u_prev, feedforward) & ~_MIDPOINT  # exact sensitivities
            for it in range(1, max_iter + 1):
                if c.run(flags | (ITERATE if it > 1 else 0)) != SOLVED:
                    raise RuntimeError("solve_converged: a QP failed")
                if c.info[5] < tol:  # the largest move of the plan
                    break
            return c.plan.copy(), it
        x0, d, r, ff, up = self._inputs(xi, y_ref, u_prev, feedforward)
        X_bar, U_bar = self._linearisation_trajectory(ff, d)
        for it in range(1, max_iter + 1):  # noqa: B007 (the count is returned)
            qp = self.build(x0, d, r, ff, up, X_bar, U_bar)
            z, _ = self._solve(qp)
            if z is None:
                raise RuntimeError("solve_converged: a QP failed")
            self._keep(x0, qp, z)
            change = float(np.max(np.abs(self._plan - U_bar)))
            X_bar, U_bar = self._plan_x[:-1], self._plan
            if change < tol:
                break
        return U_bar.copy(), it

    # ------------------------------------------------------------------ the C step (solver = "native")
    def _native_inputs(self, xi, y_ref, u_prev, feedforward) -> int:
        """The step's inputs copied into the C step's buffers (shapes checked here, finiteness there);
        its flags."""
        c, N = self._native, self.N
        if getattr(xi, "shape", None) != (self.n,):
            xi = np.asarray(xi, float)
            if xi.shape != (self.n,):
                raise ValueError(f"xi has shape {xi.shape}: expected ({self.n},)")
        c.xi[:] = xi
        shape = getattr(y_ref, "shape", None)
        if shape != (N, 4) and shape != (4,):
            y_ref = np.asarray(y_ref, float)
            if y_ref.shape != (4,) and y_ref.shape != (N, 4):
                raise ValueError(f"y_ref has shape {y_ref.shape}: expected (4,) or (horizon={N}, 4)")
        c.r[:] = y_ref
        flags = self._native_flags
        if feedforward is not None:
            ff = feedforward
            if ff.x.shape != (N + 1, N_STATES) or ff.u.shape != (N, N_INPUTS):
                raise ValueError(f"feedforward: x {ff.x.shape}, u {ff.u.shape}; expected ({N + 1}, 12), ({N}, 4)")
            c.ffx[:] = ff.x
            c.ffu[:] = ff.u
            flags |= _FEEDFORWARD
            if self.offset_free and ff.du_dd is not None and ff.dx_dd is not None:
                c.dxdd[:] = ff.dx_dd[-1]
                c.dudd[:] = ff.du_dd
                flags |= _SENSITIVITIES
        if u_prev is None:
            c.uprev[:] = self._u_prev
        else:
            if getattr(u_prev, "shape", None) != (N_INPUTS,):
                u_prev = np.asarray(u_prev, float)
                if u_prev.shape != (N_INPUTS,):
                    raise ValueError(f"u_prev = {u_prev!r}: expected {N_INPUTS} finite rotor speeds [rad/s]")
            c.uprev[:] = u_prev
        return flags

    def _native_step(self, t0: float, xi, y_ref, u_prev, feedforward) -> np.ndarray:
        """`step` in C (one foreign call on the buffers): u(k), what it did in `last`."""
        c = self._native
        flags = self._native_inputs(xi, y_ref, u_prev, feedforward)
        t1 = time.perf_counter()
        st = c.call(c.handle, flags)
        t2 = time.perf_counter()
        if st < 0:
            c.raise_for(st)
        u = c.u.copy()
        self._u_prev = u
        if st == 0:  # ltv_step.SOLVED
            _, its, obj, slack = c.info[:4].tolist()
            self.last = SolveInfo("optimal", True, int(its), t2 - t1, t2 - t0, obj, slack, False)
        else:
            code = int(c.info[7])
            self.last = SolveInfo(
                _QP_STATUS.get(code, f"status {code}"), False, int(c.info[1]), t2 - t1, t2 - t0, math.nan, 0.0, True
            )
        c.has_plan |= st == 0
        return u

    def _compile(self) -> None:
        """controller.ltv_native's C linearisation for the Python step, or CasADi's virtual machine
        where no compiler is (said once)."""
        if self._compiled is not None:
            return
        try:
            from controller.ltv_native import CompiledLinearisation

            self._compiled = CompiledLinearisation(
                self.N, self.dm.p, self.tau_s, self.dm.substeps, None if self.E is None else 1 + self.E.shape[2]
            )
        except NativeUnavailable as exc:
            fall_back('prediction = "ltv" linearises in CasADi\'s virtual machine (slower, same model)', exc)
            self._compiled = False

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
        x0[10] = r[0, 3] + wrap_angle(x0[10] - r[0, 3])  # psi the short way to its reference
        if feedforward is None:
            ff = hover_window(self.model, np.vstack([r[:1], r]), self._hover_dd)
        else:
            ff = feedforward
            if ff.x.shape != (self.N + 1, N_STATES) or ff.u.shape != (self.N, N_INPUTS):
                raise ValueError(
                    f"feedforward: x {ff.x.shape}, u {ff.u.shape}; expected ({self.N + 1}, 12), ({self.N}, 4)"
                )
        up = self._u_prev if u_prev is None else np.asarray(u_prev, float)
        if up.shape != (N_INPUTS,) or not np.all(np.isfinite(up)):
            raise ValueError(f"u_prev = {u_prev!r}: expected {N_INPUTS} finite rotor speeds [rad/s]")
        return x0, d, r, ff, up

    def targets(self, ff: FeedforwardWindow, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Input target (N, 4) and terminal state target (12,): the feed-forward, corrected to first
        order for the disturbance d (the rotor speeds through their squares: exact for a vertical
        force at hover, where the first order in omega left 0.9 rad/s and 8 m of height at 24 % of
        mass error), the input kept TARGET_MARGIN inside the rotor range."""
        if ff.du_dd is None or not np.any(d):
            u_t = ff.u
        else:  # to first order in the squared speeds, which thrust and torques are linear in
            w2 = ff.u * (ff.u + 2.0 * (ff.du_dd @ d))
            u_t = np.sqrt(np.maximum(w2, 0.0))
        x_t = ff.x[-1] if ff.dx_dd is None or not np.any(d) else ff.x[-1] + ff.dx_dd[-1] @ d
        return np.clip(u_t, self.u_min + TARGET_MARGIN, self.u_max - TARGET_MARGIN), x_t

    def _linearisation_trajectory(self, ff: FeedforwardWindow, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X_bar, U_bar) (N, 12), (N, 4): the last plan's states and inputs shifted by the samples
        since, the tail from the feed-forward; without a plan, the feed-forward itself."""
        u_t, _ = self.targets(ff, d)
        N, k = self.N, self._shift + 1
        if self._plan is None or k >= N:
            return ff.x[:N], u_t
        return (np.vstack([self._plan_x[k:], ff.x[N + 1 - k : N]]), np.vstack([self._plan[k:], u_t[N - k :]]))

    def _keep(self, x0: np.ndarray, qp: LTVQP, z: np.ndarray) -> None:
        """The solution's plan: inputs (N, 4) and predicted states x(k..k+N) (N + 1, 12)."""
        self._plan = qp.u_base + self._moves(z)
        self._plan_x = np.vstack([x0, qp.x_hat + qp.S @ z[: self.n_z_u]])
        self._shift = 0

    def _moves(self, z: np.ndarray) -> np.ndarray:
        """u - u_base (N, 4) of the QP's solution z."""
        zu = z[: self.n_z_u]
        if self.E is None:
            return zu.reshape(self.N, N_INPUTS)
        return self.E @ zu

    def _linearised(self, x0, X_bar, U_bar, d, du):
        """Multiple shooting along (X_bar, U_bar): the nominal next states Xn (N, 12) (X_bar_1..N-1
        and F(X_bar_N-1, U_bar_N-1)) and the sensitivities G (N, 12, 1 + n_z_u) with x_i = Xn_i +
        G_i [1; z]: column 0 the response to x0 - X_bar_0, the defects F(X_bar_i, U_bar_i) -
        X_bar_i+1 and du (N, 4), the others to the decision variables; compiled where possible."""
        N = self.N
        self._compile()
        g0 = x0 - X_bar[0]
        if self._compiled:
            c = self._compiled
            if c.linearise(X_bar, U_bar, d):
                raise FloatingPointError("the linearisation trajectory is not finite")
            Fx = c.Fx
        else:
            Fx, A, B = self.dm.jacobians(X_bar, U_bar, d)
        Xn = np.vstack([X_bar[1:], Fx[-1:]])
        defect = Fx - Xn
        if self._compiled:
            if self.E is None:
                return Xn, c.propagate_full(du, g0, defect)
            self._Ein[:, :, 0] = du
            return Xn, c.propagate(self._Ein, g0, defect)
        nc = 1 + self.n_z_u
        G = np.zeros((N, N_STATES, nc))
        g = np.zeros((N_STATES, nc))
        g[:, 0] = g0
        for i in range(N):  # the recursion of the time-varying eqs. 3-5
            Ein = np.zeros((N_INPUTS, nc))
            Ein[:, 0] = du[i]
            if self.E is None:
                Ein[:, 1 + 4 * i : 5 + 4 * i] = np.eye(N_INPUTS)
            else:
                Ein[:, 1:] = self.E[i]
            g = A[i] @ g + B[i] @ Ein
            g[:, 0] += defect[i]
            G[i] = g
        return Xn, G

    def build(self, x0, d, r, ff: FeedforwardWindow, u_prev, X_bar, U_bar) -> LTVQP:
        """The condensed QP of one sample, linearised along (X_bar, U_bar) from x0."""
        N, m = self.N, N_INPUTS
        u_t, x_t = self.targets(ff, d)
        u_base = U_bar if self.E is None else u_t  # full: moves about U_bar; parametrized: about u_t
        Xn, G = self._linearised(x0, X_bar, U_bar, d, u_base - U_bar)
        nz = self.n_z_u
        x_hat = Xn + G[:, :, 0]  # x_i = x_hat_i + S_i z
        S = G[:, :, 1:]
        P_t = None
        if self.P_N is not None:  # terminal cost, turned into the terminal yaw
            T = _yaw_turn(x_t[10])
            P_t = T.T @ self.P_N @ T
        w = (u_base - u_t).ravel()  # the input paid away from the target (eq. 10)
        if self.E is None and self._compiled:  # O(N^2) backward recursion in C (ltv_condense_full)
            q = x_hat @ self._W - r @ self._CQ  # W x_hat_i - C_r' Q_y r_i
            if P_t is not None:
                q[-1] += P_t @ (x_hat[-1] - x_t)
            Ht, ft = self._compiled.condense_full(self._W, self._zero12 if P_t is None else P_t, q)
            H = Ht + self._Hu
            f = ft + self._Fu @ w
        else:
            R = S[:, REGULATED, :].reshape(N * 4, nz)  # C_r S_i stacked
            e = (x_hat[:, REGULATED] - r).ravel()  # C_r x_hat_i - r_i
            QR = self._qy[:, None] * R
            H = R.T @ QR + self._Hu
            f = QR.T @ e + self._Fu @ w
            if P_t is not None:
                PS = P_t @ S[-1]
                H += S[-1].T @ PS
                f += PS.T @ (x_hat[-1] - x_t)
        H *= 2.0
        f *= 2.0
        # constraints: angles (eqs. 14-15), soft with one slack per angle
        ns = self.n_slack
        A_all = self._A_all
        n_ang = 2 * N
        A_all[:n_ang, :nz] = S[:, CONSTRAINED, :].reshape(n_ang, nz)
        c_ang = x_hat[:, CONSTRAINED].ravel()
        lo, hi = self._lo, self._hi
        lim = self.limit
        if ns:
            A_all[n_ang : 2 * n_ang, :nz] = A_all[:n_ang, :nz]
            hi[:n_ang] = lim - c_ang
            lo[n_ang : 2 * n_ang] = -lim - c_ang
            r0 = 2 * n_ang
        else:
            lo[:n_ang], hi[:n_ang] = -lim - c_ang, lim - c_ang
            r0 = n_ang
        # rates (eqs. 16, 19): D u - [u_prev; 0] in [delta_min, delta_max]
        ub_flat = u_base.ravel()
        Du = ub_flat.copy()
        Du[m:] -= ub_flat[:-m]
        Du[:m] -= u_prev
        if self.E is None:
            self._lb[:nz], self._ub[:nz] = self.u_min - ub_flat, self.u_max - ub_flat
        else:  # rotor bounds (eq. 20) as rows on u_base + E p
            lo[r0 : r0 + N * m], hi[r0 : r0 + N * m] = self.u_min - ub_flat, self.u_max - ub_flat
            r0 += N * m
        lo[r0:], hi[r0:] = self.delta_min - Du, self.delta_max - Du
        Hs = self._Hs
        Hs[:nz, :nz] = H
        Hs[:nz, :nz] += H.T
        Hs[:nz, :nz] *= 0.5
        self._fs[:nz] = f
        return LTVQP(
            H=Hs,
            f=self._fs,
            A=A_all,
            lo=lo,
            hi=hi,
            lb=self._lb,
            ub=self._ub,
            x_hat=x_hat,
            S=S,
            u_base=u_base,
            n_slack=ns,
        )

    def _setup_qp(self) -> None:
        """The constant parts of every sample's QP: the input-cost Hessian, the slack columns, the
        rotor-bound and rate rows of the decision variables, buffers."""
        N, m, nz, ns = self.N, N_INPUTS, self.n_z_u, self.n_slack
        self._qy = np.tile(np.diag(self.Q_y), N) if np.allclose(self.Q_y, np.diag(np.diag(self.Q_y))) else None
        if self._qy is None:
            raise ValueError('prediction = "ltv" takes diagonal Q_y weights')
        self._W = self.C_r.T @ self.Q_y @ self.C_r  # the stage weight on the state
        self._CQ = (self.C_r.T @ self.Q_y).T  # r_i -> C_r' Q_y r_i (as r @ _CQ)
        self._zero12 = np.zeros((N_STATES, N_STATES))
        QU = np.kron(np.eye(N), self.Q_u)
        if self.E is None:
            self._Hu, self._Fu = QU.copy(), QU.copy()
            D = np.eye(N * m)
            D[np.arange(m, N * m), np.arange(N * m - m)] = -1.0
            blocks = []
        else:
            Emat = self.E.reshape(N * m, nz)
            self._Hu, self._Fu = Emat.T @ QU @ Emat, Emat.T @ QU
            D = Emat.copy()
            D[m:] -= Emat[:-m]
            blocks = [Emat]
        n_ang = 2 * N
        n_rows = (2 * n_ang if ns else n_ang) + sum(b.shape[0] for b in blocks) + N * m
        self._A_all = np.zeros((n_rows, nz + ns))
        self._lo, self._hi = np.full(n_rows, -BIG), np.full(n_rows, BIG)
        if ns:
            Sl = np.tile(np.eye(2), (N, 1))
            self._A_all[:n_ang, nz:] = -Sl
            self._A_all[n_ang : 2 * n_ang, nz:] = Sl
        r0 = 2 * n_ang if ns else n_ang
        for b in blocks + [D]:
            self._A_all[r0 : r0 + b.shape[0], :nz] = b
            r0 += b.shape[0]
        self._lb = np.r_[np.full(nz, -BIG), np.zeros(ns)]
        self._ub = np.full(nz + ns, BIG)
        self._Hs = np.zeros((nz + ns, nz + ns))
        self._Hs[nz:, nz:] = SLACK_QUADRATIC * np.eye(ns)
        self._fs = np.r_[np.zeros(nz), np.full(ns, self.config.slack_weight)]
        self._Ein = None if self.E is None else np.concatenate([np.zeros((N, m, 1)), self.E], axis=2)
        # the hard QP's rows (controller without slacks): the angles (filled per sample), then the rest
        self._A_hard = np.ascontiguousarray(
            np.vstack([np.zeros((n_ang, nz)), self._A_all[(2 * n_ang if ns else n_ang) :, :nz]])
        )
        self._sense: dict = {}

    def _solve(self, qp: LTVQP):
        """DAQP on the hard QP first (no slacks, each angle's two rows one two-sided row), warm from
        the last active set; where it is infeasible, on the soft QP (the exact penalty makes the two
        agree wherever the hard one is feasible). The slacks' price makes the soft QP hard work for
        DAQP: on the eight's full-MPC QPs 4.25 ms against 0.83 ms for the hard one (CPU, median)."""
        t0 = time.perf_counter()
        ns, nz, N = qp.n_slack, self.n_z_u, self.N
        its = 0
        if ns:
            n_ang = 2 * N
            A_h = self._A_hard
            A_h[:n_ang] = qp.A[n_ang : 2 * n_ang, :nz]  # the rest of its rows never change
            bu = np.r_[qp.ub[:nz], qp.hi[:n_ang], qp.hi[2 * n_ang :]]
            bl = np.r_[qp.lb[:nz], qp.lo[n_ang : 2 * n_ang], qp.lo[2 * n_ang :]]
            x, fval, flag, info = self._daqp(
                np.ascontiguousarray(qp.H[:nz, :nz]), qp.f[:nz].copy(), A_h, bu, bl, "hard"
            )
            its += int(info["iterations"])
            if flag > 0 and np.all(np.isfinite(x)):
                return np.r_[x, np.zeros(ns)], SolveInfo(
                    "optimal", True, its, time.perf_counter() - t0, 0.0, float(fval), 0.0, False
                )
        bu = np.r_[qp.ub, qp.hi]
        bl = np.r_[qp.lb, qp.lo]
        x, fval, flag, info = self._daqp(qp.H, qp.f, qp.A, bu, bl, "soft")
        its += int(info["iterations"])
        dt = time.perf_counter() - t0
        ok = flag > 0 and np.all(np.isfinite(x))
        slack = float(max(0.0, *x[-ns:])) if ok and ns else 0.0
        status = "optimal" if ok else f"exitflag {flag}"
        return (np.asarray(x) if ok else None), SolveInfo(
            status, bool(ok), its, dt, 0.0, float(fval) if ok else float("nan"), slack, not ok
        )

    def _daqp(self, H, f, A, bu, bl, which: str):
        """daqp.solve started from the last active set of this QP (`which`), else from empty."""
        import daqp

        seed = self._sense.get(which)
        sense = seed.copy() if seed is not None and seed.size == bu.size else np.zeros(bu.size, dtype=np.intc)
        H, A = np.ascontiguousarray(H), np.ascontiguousarray(A)  # the wrapper reads raw row-major memory
        x, fval, flag, info = daqp.solve(H, f, A, bu, bl, sense, primal_tol=1e-9, cycle_tol=DAQP_CYCLE_TOL)
        if flag in (-2, -6) and seed is not None:  # a start DAQP cannot use: from the empty set
            x, fval, flag, info = daqp.solve(
                H, f, A, bu, bl, np.zeros(bu.size, dtype=np.intc), primal_tol=1e-9, cycle_tol=DAQP_CYCLE_TOL
            )
        if flag > 0:
            lam = np.asarray(info["lam"])
            new = np.zeros(bu.size, dtype=np.intc)
            new[lam > 0], new[lam < 0] = 1, 3
            self._sense[which] = new
        else:
            self._sense.pop(which, None)
        return x, fval, flag, info


def _native_options(options: dict) -> dict:
    """solver_options of solver = "native" with prediction = "ltv": max_iter, tol_primal (as the
    hover MPC's native back-end) and jacobians ("midpoint", the default, or "exact": the real-time
    step's sensitivities)."""
    unknown = set(options) - {"max_iter", "tol_primal", "jacobians"}
    if unknown:
        raise ValueError(
            f"MPCConfig.solver_options: unknown native setting(s) {', '.join(map(repr, sorted(unknown)))} "
            "with prediction = 'ltv' (known: 'max_iter', 'tol_primal', 'jacobians')"
        )
    out = dict(options)
    if out.get("jacobians", "midpoint") not in ("midpoint", "exact"):
        raise ValueError(
            f"MPCConfig.solver_options['jacobians'] = {out['jacobians']!r}: 'midpoint' (the sample's "
            "midpoint partials at every RK4 stage, the default) or 'exact'"
        )
    it, tol = out.get("max_iter", 1000), out.get("tol_primal", 1e-11)
    if isinstance(it, bool) or not isinstance(it, (int, np.integer)) or not 1 <= it <= 10**7:
        raise ValueError(f"MPCConfig.solver_options['max_iter'] = {it!r}: an integer in [1, 10000000]")
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.floating)) or not 0 < tol <= 1e-3:
        raise ValueError(f"MPCConfig.solver_options['tol_primal'] = {tol!r}: in (0, 1e-3] (scaled rows)")
    return out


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
