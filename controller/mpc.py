"""MPCConfig, MPC.step and SolveInfo: the paper's controller (sections 3-5) around one QP back-end."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from controller.basis import ExponentialBasis
from controller.model import LinearModel, QuadrotorParameters
from controller.qp import QPData, build_qp, reduce_rows, selection
from controller.solvers import SOLVERS, make_solver

REGULATED = (0, 2, 4, 10)   # x, y, z, psi: C_r (13 printed columns, erratum: 12 states)
CONSTRAINED = (6, 8)        # phi, theta: C_c
N_PLANT = 12               # the quadrotor's states; an augmented model appends its disturbances
MAX_HORIZON = 1000          # refused above: O(N^2) memory (N = 1000 parametrized: 0.8 GB, 4.5 s to build)
MAX_HORIZON_FULL = 400      # full MPC: the dense solver setup grows as N^3 (DAQP: ~5 s at N = 400)
MAX_WEIGHT = 1e8            # Q_y, Q_u entries
MAX_SLACK_WEIGHT = 1e12     # the exact penalty needs only exceed the largest multiplier
# The offset-free input-bound rows are reduced for targets this far inside [u_min, u_max] [rad/s]
# (LoopController keeps its target 5 rad/s inside; at the edges the lifted polytope degenerates
# and nothing can be dropped). Paper + Kalman, parametrized: 416 -> 232 rows.
REDUCTION_TARGET_MARGIN = 2.5
# MPCConfig.solver = "auto" (the default): the back-end measured fastest for each controller on the
# paper scenario (quadmpc bench, solver-limit rows). Parametrized: native, the step 0.6x a bare DAQP
# solve against 1.3x with DAQP, same commands within 1e-8 of DAQP at 1e-12 (tests/test_native.py).
# Full: DAQP, whose shifted start and working rows bound the worst step (1.8 ms CPU against 7-13 ms
# for native on the same 202-variable QPs).
AUTO_SOLVER = {"parametrized": "native", "full": "daqp"}
PREDICTIONS = ("hover", "ltv")  # MPCConfig.prediction: MPC (this module) or controller.ltv.LTVMPC


def rotor_rate_limits(params: QuadrotorParameters, tau_s: float) -> tuple[float, float]:
    """Per-sample rate limits (delta_min, delta_max) [rad/s] from the rotor's physics.

    A rotor obeys Jr w_dot = tau_motor - d w^2. A motor that can just hold omega_max delivers
    tau_motor <= d omega_max^2; without active braking it decelerates under drag alone. At
    hover that gives w_dot in [-d w_h^2 / Jr, d (omega_max^2 - w_h^2) / Jr], times tau_s.
    With the default vehicle: about -22.7 and +12.8 rad/s per 50 ms."""
    wh2 = params.omega_hover ** 2
    up = params.d * (params.omega_max ** 2 - wh2) / params.Jr * tau_s
    down = -params.d * wh2 / params.Jr * tau_s
    if not (up > 0 and down < 0):
        raise ValueError("rotor_rate_limits: omega_max must exceed the hover speed and Jr, d be > 0")
    return float(down), float(up)


@dataclass(frozen=True)
class MPCConfig:
    """Controller configuration; the defaults are the paper's section 5.

    Limits left as None come from the plant parameters: u_max = omega_max, the rate limits
    from `rotor_rate_limits`. `angle_backoff_deg` tightens the predicted angle bound inside
    the controller (the plant still has to keep the true bound). Beyond the paper, both off by
    default: `terminal_cost` adds the LQR cost-to-go on the last predicted state (`terminal_weight`),
    `torque_uncertainty` tightens the angle bound for a plant with less torque per input
    (`angle_margin`)."""

    horizon: int = 50
    Q_y: Sequence[float] = (50.0, 50.0, 100.0, 100.0)
    Q_u: Sequence[float] = (1.0, 1.0, 1.0, 1.0)
    angle_limit_deg: float = 5.0
    angle_backoff_deg: float = 0.0
    u_min: float = 0.0
    u_max: float | None = None
    delta_min: float | None = None
    delta_max: float | None = None
    parametrization: ExponentialBasis | None = field(default_factory=ExponentialBasis)
    solver: str = "auto"                 # native for the parametrized MPC, daqp for the full (AUTO_SOLVER)
    solver_options: dict = field(default_factory=dict)
    soft_constraints: bool = True
    slack_weight: float = 1e7
    slack_quadratic: float = 1e2         # the slack's quadratic weight (the paper's QP: 1e2; see `validated`)
    remove_redundant_rows: bool = True   # drop implied constant rows (same solution, faster solves)
    terminal_cost: bool = False          # beyond the paper: LQR cost-to-go on x(k+N) (`terminal_weight`)
    torque_uncertainty: float = 0.0      # beyond the paper: relative torque-per-input error (`angle_margin`)
    Q_du: Sequence[float] = (0.0, 0.0, 0.0, 0.0)   # beyond the paper: input-rate weight (build_qp's Q_du)
    max_speed: float | str | None = None  # beyond the paper: horizontal speed bound [m/s], "auto" (`speed_bounds`)
    rate_reserve: float = 0.0            # beyond the paper: share of the rate limits the later planned moves leave
    prediction: str = "hover"            # "hover": the paper's model (MPC); "ltv": relinearised each sample (LTVMPC)

    def validated(self) -> "MPCConfig":
        """self (solver "auto" resolved for this controller), after checking every field; ValueError names
        the field and the allowed range."""
        def bad(name, value, allowed):
            raise ValueError(f"MPCConfig.{name} = {value!r} is invalid: {allowed}")

        def number(name, value, allowed, ok=lambda v: True):
            if (isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating))
                    or not math.isfinite(value) or not ok(value)):
                bad(name, value, allowed)

        if not (isinstance(self.horizon, (int, np.integer)) and not isinstance(self.horizon, bool)
                and 1 <= self.horizon <= MAX_HORIZON):
            bad("horizon", self.horizon, f"an integer in [1, {MAX_HORIZON}] (the condensed QP's matrices grow "
                "as N^2: N = 1000 needs about 1 GB)")
        if self.parametrization is None and self.horizon > MAX_HORIZON_FULL:
            bad("horizon", self.horizon, f"at most {MAX_HORIZON_FULL} for the full MPC (parametrization = None): "
                f"its dense QP has 4 N variables and the solver's setup grows as N^3 (about 5 s at N = "
                f"{MAX_HORIZON_FULL}, minutes at N = 1000); the parametrized MPC allows up to {MAX_HORIZON}")
        for name in ("Q_y", "Q_u", "Q_du"):
            raw = getattr(self, name)
            try:
                q = np.asarray(raw, dtype=float)
            except (TypeError, ValueError):
                bad(name, raw, "4 finite weights (x, y, z, psi or rotors 1-4) or a symmetric 4x4 matrix")
            if q.shape not in ((4,), (4, 4)) or not np.all(np.isfinite(q)):
                bad(name, raw, "4 finite weights (x, y, z, psi or rotors 1-4) or a symmetric 4x4 matrix")
            if np.abs(q).max() > MAX_WEIGHT:
                bad(name, raw, f"weights up to {MAX_WEIGHT:g} (the QP is posed in m, rad and rad/s; larger "
                    "weights leave no significant digits for the others)")
            if q.ndim == 1:
                ok = np.all(q > 0) if name == "Q_u" else np.all(q >= 0)
            else:
                if not np.allclose(q, q.T):
                    bad(name, "matrix", "a symmetric 4x4 matrix")
                ev = np.linalg.eigvalsh(q)
                ok = np.all(ev > 0) if name == "Q_u" else np.all(ev >= -1e-12 * max(1.0, float(np.abs(q).max())))
            if not ok:
                bad(name, raw, "positive definite" if name == "Q_u" else "positive semidefinite")
        number("angle_limit_deg", self.angle_limit_deg, "in (0, 85) degrees", lambda v: 0 < v < 85)
        number("angle_backoff_deg", self.angle_backoff_deg, f"in [0, angle_limit_deg = {self.angle_limit_deg})",
               lambda v: 0 <= v < self.angle_limit_deg)
        number("torque_uncertainty", self.torque_uncertainty, "a fraction in [0, 1) of the torque per unit input "
               "the plant may lack (inertia or rotor error)", lambda v: 0 <= v < 1)
        if self.max_speed is not None and self.max_speed != "auto":
            number("max_speed", self.max_speed, "None (no bound), \"auto\" (the braking the angle box leaves "
                   "against the estimated disturbance) or a speed in (0, 1000] m/s", lambda v: 0 < v <= 1000)
        number("rate_reserve", self.rate_reserve, "a fraction in [0, 1) of the rotor rate limits that the planned "
               "moves after the first leave unused", lambda v: 0 <= v < 1)
        number("u_min", self.u_min, ">= 0 rad/s (rotors cannot reverse)", lambda v: v >= 0)
        if self.u_max is not None:
            number("u_max", self.u_max, f"a finite speed > u_min = {self.u_min} rad/s", lambda v: v > self.u_min)
        if self.delta_min is not None:
            number("delta_min", self.delta_min, "a finite rate < 0 rad/s per step", lambda v: v < 0)
        if self.delta_max is not None:
            number("delta_max", self.delta_max, "a finite rate > 0 rad/s per step", lambda v: v > 0)
        if self.parametrization is not None:
            if not isinstance(self.parametrization, ExponentialBasis):
                bad("parametrization", self.parametrization, "an ExponentialBasis or None (full MPC)")
            self.parametrization.per_input(4)   # per-rotor lists: one value or one per rotor
        if not isinstance(self.solver, str) or self.solver not in (*SOLVERS, "auto"):
            bad("solver", self.solver, f"one of auto, {', '.join(SOLVERS)}")
        if not isinstance(self.solver_options, dict) or not all(isinstance(k, str) for k in self.solver_options):
            bad("solver_options", self.solver_options, "a dict of the back-end's settings by name")
        for name in ("soft_constraints", "remove_redundant_rows", "terminal_cost"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                bad(name, getattr(self, name), "True or False")
        if self.prediction not in PREDICTIONS:
            bad("prediction", self.prediction, f"one of {', '.join(PREDICTIONS)} (hover: the paper's model linearised "
                "at hover; ltv: relinearised along the plan each sample, controller.ltv.LTVMPC)")
        if self.prediction == "ltv" and self.solver not in ("auto", "daqp", "native"):
            bad("solver", self.solver, 'auto or daqp with prediction = "ltv", or native for its parametrized MPC '
                "(its QP changes every sample: controller.ltv.LTVMPC forms it and solves it with DAQP, or all of "
                "its step in C)")
        if self.prediction == "ltv" and self.solver == "native" and self.parametrization is None:
            bad("solver", self.solver, 'auto or daqp for the full MPC with prediction = "ltv" (native runs the '
                "parametrized one's whole step in C; the full one's 4 N moves are solved by DAQP)")
        number("slack_weight", self.slack_weight, f"a finite weight in (0, {MAX_SLACK_WEIGHT:g}]",
               lambda v: 0 < v <= MAX_SLACK_WEIGHT)
        number("slack_quadratic", self.slack_quadratic, f"a finite weight in (0, {MAX_SLACK_WEIGHT:g}]",
               lambda v: 0 < v <= MAX_SLACK_WEIGHT)
        if self.prediction == "ltv":
            solver = self.solver
            if solver == "auto":
                solver = "daqp" if self.parametrization is None else "native"
                if solver == "native":
                    from controller.native import NativeUnavailable, fall_back
                    from controller.ltv_native import library

                    try:
                        library()
                    except NativeUnavailable as why:   # no compiler here: the Python step on DAQP, said once
                        fall_back('solver = "auto": the parametrized LTV MPC runs on daqp', why)
                        solver = "daqp"
            return replace(self, solver=solver)
        if self.solver == "auto":
            solver = AUTO_SOLVER["full" if self.parametrization is None else "parametrized"]
            if solver == "native":
                from controller import native

                why = native.available()
                if why is not None:     # no compiler here: the next fastest, and say so once
                    native.fall_back('solver = "auto": the parametrized MPC runs on daqp', why)
                    solver = "daqp"
            return replace(self, solver=solver)
        return self


def terminal_weight(A: np.ndarray, B: np.ndarray, C_r: np.ndarray, Q_y: np.ndarray, Q_u: np.ndarray,
                    n_plant: int = N_PLANT) -> np.ndarray:
    """P_N (n x n): the infinite-horizon LQR cost-to-go beyond step N of the first n_plant (plant)
    states, P - C_r' Q_y C_r with P the DARE solution for the stage cost y' Q_y y + v' Q_u v
    (the QP already pays y(k+N)). Beyond the paper: it makes short horizons stable."""
    from scipy.linalg import solve_discrete_are

    n, k = A.shape[0], n_plant
    Cp = C_r[:, :k]
    Q = Cp.T @ Q_y @ Cp
    with np.errstate(invalid="ignore", over="ignore"):   # a model without a finite solution raises, not warns
        P = solve_discrete_are(A[:k, :k], B[:k], Q, Q_u)
    P_N = np.zeros((n, n))
    P_N[:k, :k] = 0.5 * ((P - Q) + (P - Q).T)
    return P_N


def state_target(A: np.ndarray, B: np.ndarray, C_r: np.ndarray, u_target: np.ndarray,
                 n_plant: int = N_PLANT) -> np.ndarray:
    """X (n x n) with x_s - x_eq = X @ dxi: the plant states of the steady state that the input
    target u_s - u_eq = u_target @ dxi holds under the constant disturbances (the states beyond
    n_plant), with the regulated outputs at their reference: (A - I) x_s + A_d d + B u_s = 0."""
    n, k = A.shape[0], n_plant
    D = np.zeros((n - k, n))
    D[:, k:] = np.eye(n - k)                           # the disturbances stay as they are
    lhs = np.vstack([A[:k, :k] - np.eye(k), C_r[:, :k]])
    rhs = np.vstack([-(A[:k, k:] @ D + B[:k] @ u_target), np.zeros((C_r.shape[0], n))])
    X_p, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
    if not np.allclose(lhs @ X_p, rhs, atol=1e-8):
        raise ValueError("state_target: the input target holds no steady state of the model")
    X = np.zeros((n, n))
    X[:k] = X_p
    X[k:] = D                                          # x_N's disturbances equal d: no terminal error
    return X


def angle_margin(B: np.ndarray, C_c: np.ndarray, delta_min: float, delta_max: float, uncertainty: float) -> float:
    """Tightening [rad] of the predicted angle bound for a plant whose torque per unit input may be
    short by the fraction `uncertainty` (inertia larger than the model's, weaker rotors): that
    fraction of the largest angle change one sample of rate-limited input moves can cause,
    max over v in [delta_min, delta_max]^m of |C_c B v| -- the one-step prediction error of the
    angle; the loop measures the angle every sample, so the error does not build up further.
    Beyond the paper (its model is exact)."""
    if uncertainty == 0:
        return 0.0
    CB = C_c @ B
    reach = np.maximum(CB * delta_max, CB * delta_min).sum(axis=1)   # per constrained angle, both signs alike
    return float(uncertainty * reach.max())


SPEED_SLACK_RATIO = 1e-2   # the speed rows' exact-penalty weight against the angles': the box wins a conflict


SPEED_STEPS = 5   # horizon steps that bound the speed: speeds are smooth (three integrations of a torque)


def speed_steps(N: int) -> np.ndarray:
    """The horizon steps (bool, N; step i + 1 at index i) that bound the speed: SPEED_STEPS of them,
    evenly spaced and ending at N. The speed a few samples ahead is set by the present tilt, not by
    the moves: bounding it there leaves the QP infeasible whenever the speed is already too high.
    Measured on a 20 m y step (N = 50), full MPC, overshoot with a 0.3 N tailwind / without wind:
    every step 0.07 / 0.28 m, steps 10, 20, ..., 50 0.08 / 0.33 m, step 50 only 0.71 / 2.9 m."""
    on = np.zeros(N, dtype=bool)
    on[np.unique(np.ceil(N * np.arange(1, SPEED_STEPS + 1) / SPEED_STEPS).astype(int)) - 1] = True
    return on


def speed_bounds(lin: LinearModel, angle_limit: float, horizon_s: float, max_speed: float | str
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(C_v, v_max): constrained outputs C_v xi (2 x n) of the horizontal speeds with |C_v xi| <= v_max.

    A number bounds x_dot and y_dot. "auto" bounds the speed that the angle box can brake to rest
    within the horizon against the disturbance the model holds: per axis a = g angle_limit (the
    hover model's x_dd = g theta, y_dd = -g phi) and the disturbance's acceleration d, braking a
    speed v > 0 takes v / (a - d), so v + T d <= a T and -v - T d <= a T with T = horizon_s: the
    output x_dot + T d_x bounded by a T, linear in the (augmented) state. Beyond the paper: the
    terminal cost assumes braking the box forbids; within these bounds the horizon shows it."""
    n = lin.A.shape[0]
    C_v = selection((1, 3), n)                          # x_dot, y_dot
    if max_speed != "auto":
        return C_v, np.full(2, float(max_speed))
    Ac = lin.Ac
    gain = np.abs([Ac[1, 8], Ac[3, 6]])                 # speed rate per radian of tilt (x <- theta, y <- -phi)
    if not np.all(gain > 0):
        raise ValueError("max_speed = \"auto\": the model's speeds do not depend on the tilt")
    C_v[:, N_PLANT:] = horizon_s * Ac[[1, 3], N_PLANT:]  # + T d: the disturbance states' acceleration
    return C_v, gain * angle_limit * horizon_s


def _check_hessian(H: np.ndarray, cfg: MPCConfig) -> None:
    """The built Hessian must be finite and positive definite (else no back-end can solve)."""
    try:
        if not np.all(np.isfinite(H)):
            raise np.linalg.LinAlgError
        np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        raise ValueError(f"MPCConfig.Q_y = {cfg.Q_y!r}, Q_u = {cfg.Q_u!r}: the QP's Hessian is not finite and "
                         "positive definite with these weights (scale them to within 1e-6..1e6 of each other)") from None


@dataclass(slots=True)
class SolveInfo:
    """What the last `MPC.step` did."""
    status: str = "not solved"
    ok: bool = False
    iterations: int = 0
    solve_time: float = 0.0     # inside the solver [s]
    step_time: float = 0.0      # the whole step: checks, F(k), B_ineq(k), solving, extracting [s]
    objective: float = float("nan")
    slack: float = 0.0          # largest angle-constraint slack used [rad]
    fallback: bool = False      # the shifted previous plan was applied instead of a solution


def _diag_or_matrix(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.diag(q) if q.ndim == 1 else q


class MPC:
    """Linear MPC of the quadrotor about the hover of `lin` (full or exponentially parametrized).

    `step(xi, y_ref, u_prev)` returns absolute rotor speeds. The rate constraints need the
    previous applied command u(k-1): pass it as `u_prev` when something else decided it (a
    replay, a fallback outside), or leave it out to use the command this MPC returned last
    (`previous_command`; `reset()` returns it to hover). `qp` is the QP the solver was given:
    built by `build_qp`, then without its implied constant rows (`reduce_rows`)."""

    def __init__(self, lin: LinearModel, config: MPCConfig | None = None, u_target: np.ndarray | None = None):
        """`lin` may be the disturbance-augmented model of controller.offset_free (then the state
        passed to `step` is [xi; d_hat]) with `u_target` its steady-state input map (input_target)."""
        self.config = cfg = (config or MPCConfig()).validated()
        if cfg.prediction != "hover":
            raise ValueError(f'MPCConfig.prediction = {cfg.prediction!r}: MPC predicts with the hover model; '
                             'use controller.ltv.LTVMPC for prediction = "ltv"')
        self.lin = lin
        p = lin.params
        n, m = lin.B.shape
        N = cfg.horizon
        self.n, self.m, self.N = n, m, N
        u_max = p.omega_max if cfg.u_max is None else cfg.u_max
        d_lo, d_hi = rotor_rate_limits(p, lin.tau_s)
        self.delta_min = d_lo if cfg.delta_min is None else cfg.delta_min
        self.delta_max = d_hi if cfg.delta_max is None else cfg.delta_max
        if not (cfg.u_min < lin.u_eq.min() and lin.u_eq.max() < u_max):
            raise ValueError(f"the hover command {lin.u_eq.min():.1f} rad/s must lie inside "
                             f"[u_min, u_max] = [{cfg.u_min}, {u_max}]")
        self.u_min, self.u_max = cfg.u_min, u_max
        self.C_r, self.C_c = selection(REGULATED, n), selection(CONSTRAINED, n)
        self.angle_margin = angle_margin(lin.B, self.C_c, self.delta_min, self.delta_max, cfg.torque_uncertainty)
        lim = np.radians(cfg.angle_limit_deg - cfg.angle_backoff_deg) - self.angle_margin
        if lim <= 0:
            raise ValueError(f"MPCConfig.torque_uncertainty = {cfg.torque_uncertainty!r} is invalid: its angle "
                             f"margin {np.degrees(self.angle_margin):.3g} deg leaves no room inside angle_limit_deg "
                             f"- angle_backoff_deg = {cfg.angle_limit_deg - cfg.angle_backoff_deg:g} deg")
        if cfg.parametrization is not None:
            cfg.parametrization.check(N, lin.tau_s, m)   # collinear or vanishing modes: BasisError names the field
        self.P = None if cfg.parametrization is None else cfg.parametrization.matrix(N, m, lin.tau_s)
        Q_y, Q_u = _diag_or_matrix(cfg.Q_y), _diag_or_matrix(cfg.Q_u)
        C_out, y_hi = self.C_c, np.full(2, lim)
        w_slack, q_slack = np.full(2, cfg.slack_weight), np.full(2, cfg.slack_quadratic)
        self.speed_limit = out_steps = rate = None
        if cfg.max_speed is not None:                # speeds join the angles as constrained outputs (soft),
            C_v, v_max = speed_bounds(lin, lim, N * lin.tau_s, cfg.max_speed)   # ahead of them: the angle
            C_out, y_hi = np.vstack([C_v, C_out]), np.r_[v_max, y_hi]              # slacks stay the last two
            w_slack = np.r_[np.full(2, SPEED_SLACK_RATIO * cfg.slack_weight), w_slack]
            q_slack = np.r_[np.full(2, SPEED_SLACK_RATIO * cfg.slack_quadratic), q_slack]
            self.speed_limit = v_max
            rate = v_max / lim if cfg.max_speed == "auto" else np.zeros(2)
            out_steps = np.ones((N, 4), dtype=bool)
            out_steps[:, :2] = speed_steps(N)[:, None]
        P_N = x_tgt = None
        if cfg.terminal_cost:
            k = min(N_PLANT, n)                      # the plant's states; any beyond are disturbances
            P_N = terminal_weight(lin.A, lin.B, self.C_r, Q_y, Q_u, k)
            x_tgt = None if u_target is None else state_target(lin.A, lin.B, self.C_r, u_target, k)
        qp = build_qp(
            lin.A, lin.B, lin.x_eq, lin.u_eq, N, Q_y, Q_u,
            self.C_r, C_out, -y_hi, y_hi, np.full(m, cfg.u_min), np.full(m, u_max),
            *self._rate_bounds(N, m), P=self.P, soft=cfg.soft_constraints,
            slack_linear=w_slack, slack_quadratic=q_slack, u_target=u_target, P_N=P_N, x_target=x_tgt, Q_du=_diag_or_matrix(cfg.Q_du),
            output_steps=out_steps, soft_outputs=0 if self.speed_limit is None else 2)
        _check_hessian(qp.H, cfg)
        # d(bound)/d(angle limit) of each constrained output [unit per rad]: the angles 1, the speeds
        # of max_speed = "auto" g T (their bound is g lim T), a fixed speed 0 (exporters move the bounds)
        self.output_limit_rate = np.ones(2) if rate is None else np.r_[rate, 1.0, 1.0]
        # offset-free parametrized: the input-bound rows (eq. 20) move with the target s = u_s -
        # u_eq = u_target @ dxi; their implied ones are dropped for s inside the rotor range less
        # REDUCTION_TARGET_MARGIN, and a step whose target leaves it solves the unreduced QP (`_guard`)
        params = None
        if u_target is not None and self.P is not None:
            T = np.hstack([np.asarray(u_target, float), np.zeros((m, m))])
            params = (T, np.full(m, cfg.u_min + REDUCTION_TARGET_MARGIN) - lin.u_eq,
                      np.full(m, u_max - REDUCTION_TARGET_MARGIN) - lin.u_eq)
        self.qp: QPData = reduce_rows(qp, params) if cfg.remove_redundant_rows else qp
        self._qp_all = qp
        self._qp_every: QPData | None = None
        self.solver = make_solver(cfg.solver, **cfg.solver_options)
        self.solver.setup(self.qp)
        self._stack_qp_maps()
        self._solver_all = None
        self._guard = None
        if params is not None and cfg.remove_redundant_rows and self.qp.A.shape[0] < qp.A.shape[0]:
            n_x = self._n_x
            Tw = np.zeros((m, self._w.size))             # s = Tw @ w
            Tw[:, :n_x] = params[0][:, :n_x]
            Tw[:, -1] = -params[0][:, :n_x] @ self._x_eq
            room = np.vstack([-Tw, Tw])                  # [s_hi - s; s - s_lo] = room @ w, all >= 0 inside
            room[:m, -1] += params[2]
            room[m:, -1] -= params[1]
            self._guard = room
            self.solver.bind_guard(room)              # outside it, the solver refuses and `step` takes the unreduced QP
        self.last = SolveInfo()
        self.reset()

    def _rate_bounds(self, N: int, m: int) -> tuple[np.ndarray, np.ndarray]:
        """(delta_min, delta_max) per horizon step and rotor (N x m)."""
        lo, hi = np.full((N, m), self.delta_min), np.full((N, m), self.delta_max)
        keep = 1.0 - self.config.rate_reserve        # beyond the paper: the first move may use it all
        lo[1:] *= keep
        hi[1:] *= keep
        return lo.ravel(), hi.ravel()

    def _stack_qp_maps(self) -> None:
        """Precompute the maps from w = [xi; y_ref; u_prev; 1] to the QP's vectors:

            f  = Fd @ [xi - x_eq; y_ref_flat] + f_c                          (eq. 9, F(k))
            hi = c_hi + G @ [xi - x_eq; u_prev - u_eq], lo = c_lo + G @ [...]  (eq. 17, B_ineq(k))

        with the reference held over the horizon (Fd's reference columns summed per output) and
        the offsets x_eq, u_eq folded into the constant column, for the leading rows of A whose
        bounds move (angles, first rate block). The back-end takes them (`bind`)."""
        qp, m, N = self.qp, self.m, self.N
        n_x = qp.G.shape[1] - m                     # the QP's state: xi - x_eq (and whatever is appended)
        n_y = (qp.Fd.shape[1] - n_x) // N
        self._n_x, self._n_y = n_x, n_y
        self._x_eq = self.lin.x_eq[:n_x] if n_x <= self.n else np.r_[self.lin.x_eq, np.zeros(n_x - self.n)]
        Fy = qp.Fd[:, n_x:]
        self._bind(qp, self.solver)
        self._Fy = np.ascontiguousarray(Fy)          # for a reference that varies over the horizon
        self._w = np.zeros(n_x + n_y + m + 1)
        self._w[-1] = 1.0
        self._iu = slice(n_x + n_y, n_x + n_y + m)

    def _bind(self, qp: QPData, solver) -> None:
        """Give `solver` (set up with `qp`) the maps from w to f and to the moving row bounds."""
        N, m, n_x, n_y, x_eq = self.N, self.m, self._n_x, self._n_y, self._x_eq
        n_f = qp.Fd.shape[0]
        nz = np.flatnonzero(np.any(qp.G != 0, axis=1))
        d = int(nz[-1]) + 1 if len(nz) else 0       # the leading rows of A whose bounds move
        W = np.zeros((n_f, n_x + n_y + m + 1))       # f = W_f @ w
        W[:, :n_x] = qp.Fd[:, :n_x]
        W[:, n_x:n_x + n_y] = qp.Fd[:, n_x:].reshape(n_f, N, n_y).sum(axis=1)
        W[:, -1] = qp.f_c - qp.Fd[:, :n_x] @ x_eq
        if qp.Fu is not None:                         # an input-rate weight: f moves with u(k-1) too
            W[:, n_x + n_y:-1] = qp.Fu
            W[:, -1] -= qp.Fu @ self.lin.u_eq
        # the bounds of the moving rows: hi = W_hi @ w, lo = W_lo @ w (infinite sides stay infinite)
        W_b = np.zeros((2, d, n_x + n_y + m + 1))
        W_b[:, :, :n_x] = qp.G[:d, :n_x]
        W_b[:, :, n_x + n_y:-1] = qp.G[:d, n_x:]
        g_eq = qp.G[:d, :n_x] @ x_eq + qp.G[:d, n_x:] @ self.lin.u_eq
        W_b[0, :, -1], W_b[1, :, -1] = qp.c_hi[:d] - g_eq, qp.c_lo[:d] - g_eq
        solver.bind(W, W_b[0], W_b[1])               # the solver writes them into its own buffers
        solver.bind_command(qp.to_moves[:m], self.lin.u_eq, qp.n_slack - qp.kept_slacks)   # u(k) - u_eq; angle slacks

    def _unreduced_solver(self):
        """The back-end on the QP with all its rows, for a target outside the range the row
        reduction assumed (built on first use: a disturbance beyond what the rotors can hold)."""
        if self._solver_all is None:
            self._solver_all = make_solver(self.config.solver, **self.config.solver_options)
            self._solver_all.setup(self._qp_all)
            self._bind(self._qp_all, self._solver_all)
        return self._solver_all

    @property
    def qp_every_target(self) -> QPData:
        """The QP that is exact at every state, for exporters that have no fallback: `qp`, unless
        its rows were reduced for input targets inside the rotor range only; then the QP without
        just the rows implied at any target (built on first use)."""
        if self._guard is None:
            return self.qp
        if self._qp_every is None:
            self._qp_every = reduce_rows(self._qp_all) if self.config.remove_redundant_rows else self._qp_all
        return self._qp_every

    @property
    def n_variables(self) -> int:
        return self.qp.H.shape[0]

    @property
    def first_move(self) -> np.ndarray:
        """The map z -> u(k) - u_eq (n_u x n_z): the first rows of `qp.to_moves`."""
        return self.qp.to_moves[:self.m]

    @property
    def plan(self) -> np.ndarray:
        """The planned deviations v = u~ - u_eq (N n_u) from the last solution, shifted by the
        steps applied since (eq. 25: v = P p); computed on demand, off the hot path."""
        v = self.qp.to_moves @ self._z if self._z is not None else np.zeros(self.N * self.m)
        k = min(self._shift, self.N - 1) * self.m
        return np.concatenate([v[k:], np.tile(v[-self.m:], k // self.m)]) if k else v

    def reset(self) -> None:
        """Back to hover: previous command u_eq, no plan, cold solver."""
        self._u_prev = self.lin.u_eq.copy()
        self._z = None
        self._shift = 0
        self.solver.reset()
        if getattr(self, "_solver_all", None) is not None:
            self._solver_all.reset()

    @property
    def previous_command(self) -> np.ndarray:
        """u(k-1) the next `step` uses in the rate constraints when no `u_prev` is given [rad/s]."""
        return self._u_prev.copy()

    def step(self, xi, y_ref, u_prev=None) -> np.ndarray:
        """One MPC iteration: measured state xi (12,), reference y_ref (4,) or (N, 4), optional
        previous applied command u_prev (4,) [rad/s]; returns u(k) [rad/s], always finite."""
        t0 = time.perf_counter()
        n_x, n_y, m = self._n_x, self._n_y, self.m
        w = self._w
        xi = np.asarray(xi, dtype=float)
        if xi.shape != (n_x,):
            raise ValueError(f"xi has shape {xi.shape}: expected ({n_x},) in the order "
                             "x, x_dot, y, y_dot, z, z_dot, phi, phi_dot, theta, theta_dot, psi, psi_dot")
        w[:n_x] = xi
        y = np.asarray(y_ref, dtype=float)
        preview = y.shape != (n_y,)
        if preview:
            if y.shape != (self.N, n_y):
                raise ValueError(f"y_ref has shape {y.shape}: expected ({n_y},) or (horizon={self.N}, {n_y}) "
                                 "for x [m], y [m], z [m], psi [rad]")
            if not np.all(np.isfinite(y)):
                raise ValueError("y_ref contains a non-finite value")
            w[n_x:n_x + n_y] = 0.0
        else:
            w[n_x:n_x + n_y] = y        # held over the horizon (what the paper's setting implies)
        if u_prev is None:
            w[self._iu] = self._u_prev
        else:
            up = np.asarray(u_prev, dtype=float)
            if up.shape != (m,):
                raise ValueError(f"u_prev = {u_prev!r}: expected {m} finite rotor speeds [rad/s]")
            w[self._iu] = up
        ww = w.dot(w)
        if not ww <= 1e12:                           # NaN, inf, overflow or an entry beyond 1e6 somewhere
            self._refuse(xi, y, u_prev)
        # F(k) (eq. 9) and B_ineq(k) (eq. 17) formed and solved by the back-end from w
        f_extra = self._Fy @ y.ravel() if preview else None
        res = self.solver.command_w(w, f_extra)
        if res is None:                              # the reduced rows hold for a target inside the rotor range
            res = self._unreduced_solver().command_w(w, f_extra)
        u = res.u
        if u is None:
            # never fail mid-flight: apply the previous plan shifted by one step
            self._shift += 1
            u = np.clip(self.lin.u_eq + self.plan[:m], self.u_min, self.u_max)
            info = SolveInfo(res.status if not res.ok else "non-finite solution", False, res.iterations,
                             res.solve_time, 0.0, float("nan"), 0.0, True)
        else:
            self._z, self._shift = res.z, 0
            info = SolveInfo(res.status, True, res.iterations, res.solve_time, 0.0, res.objective, res.slack, False)
        self._u_prev = u
        info.step_time = time.perf_counter() - t0
        self.last = info
        return u

    def _refuse(self, xi, y, u_prev) -> None:
        """The inputs hold NaN or inf, an implausible state (controller.measurement: a corrupt
        measurement), or are so large that the QP's vectors overflow: say which (off the hot path);
        large but plausible inputs return and are solved."""
        given = {"xi": xi, "y_ref": y, "u_prev": self._u_prev if u_prev is None else u_prev}
        arrays = {k: np.asarray(v, dtype=float).ravel() for k, v in given.items()}
        for name, v in arrays.items():
            bad = np.flatnonzero(~np.isfinite(v))
            if bad.size == 0:
                continue
            if name == "u_prev":
                raise ValueError(f"u_prev = {u_prev!r}: expected {self.m} finite rotor speeds [rad/s]")
            if name == "xi":
                raise ValueError(f"xi[{int(bad[0])}] = {v[bad[0]]} is not finite")
            raise ValueError("y_ref contains a non-finite value")
        from controller.measurement import check_measurement

        check_measurement(arrays["xi"][:N_PLANT], "MPC.step xi")   # a corrupt state, named (its bounds)
        if math.isfinite(sum(float(v.dot(v)) for v in arrays.values())):
            return                                   # large but plausible: the QP takes it
        big = max(arrays, key=lambda k: float(np.max(np.abs(arrays[k]))))
        raise ValueError(f"{big} is too large (largest |entry| {np.max(np.abs(arrays[big])):.3g}): the QP's "
                         "vectors F(k) and B_ineq(k) would overflow; states and references must be physically "
                         "meaningful (finite, far below 1e150)")

    def predict(self, xi) -> np.ndarray:
        """Predicted states xi(k+1..k+N) (N, 12) of the current plan from xi (eq. 3)."""
        dx = self.qp.Phi @ (np.asarray(xi, float) - self.lin.x_eq) + self.qp.Psi @ self.plan
        return dx.reshape(self.N, self.n) + self.lin.x_eq
