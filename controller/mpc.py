"""MPCConfig, MPC.step and SolveInfo: the paper's controller (sections 3-5) around one QP back-end."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from controller.basis import ExponentialBasis
from controller.model import LinearModel, QuadrotorParameters
from controller.qp import QPData, build_qp, selection
from controller.solvers import SOLVERS, make_solver
from controller.solvers.base import BIG

REGULATED = (0, 2, 4, 10)   # x, y, z, psi: C_r (13 printed columns, erratum: 12 states)
CONSTRAINED = (6, 8)        # phi, theta: C_c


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
    the controller (the plant still has to keep the true bound)."""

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
    solver: str = "daqp"
    solver_options: dict = field(default_factory=dict)
    soft_constraints: bool = True
    slack_weight: float = 1e7

    def validated(self) -> "MPCConfig":
        def bad(name, value, allowed):
            raise ValueError(f"MPCConfig.{name} = {value!r} is invalid: {allowed}")

        if not (isinstance(self.horizon, (int, np.integer)) and not isinstance(self.horizon, bool)
                and self.horizon >= 1):
            bad("horizon", self.horizon, "an integer >= 1")
        for name in ("Q_y", "Q_u"):
            q = np.asarray(getattr(self, name), dtype=float)
            if q.ndim == 1:
                if q.shape != (4,) or np.any(~np.isfinite(q)):
                    bad(name, getattr(self, name), "4 finite weights (x, y, z, psi or rotors 1-4) or a 4x4 matrix")
                ok = np.all(q > 0) if name == "Q_u" else np.all(q >= 0)
            else:
                if q.shape != (4, 4) or not np.allclose(q, q.T):
                    bad(name, "matrix", "a symmetric 4x4 matrix")
                ev = np.linalg.eigvalsh(q)
                ok = np.all(ev > 0) if name == "Q_u" else np.all(ev >= 0)
            if not ok:
                bad(name, getattr(self, name), "positive definite" if name == "Q_u" else "positive semidefinite")
        if not (0 < self.angle_limit_deg < 85):
            bad("angle_limit_deg", self.angle_limit_deg, "in (0, 85) degrees")
        if not (0 <= self.angle_backoff_deg < self.angle_limit_deg):
            bad("angle_backoff_deg", self.angle_backoff_deg, f"in [0, angle_limit_deg = {self.angle_limit_deg})")
        if self.u_max is not None and not (self.u_max > self.u_min):
            bad("u_max", self.u_max, f"> u_min = {self.u_min}")
        if not np.isfinite(self.u_min) or self.u_min < 0:
            bad("u_min", self.u_min, ">= 0 rad/s (rotors cannot reverse)")
        if self.delta_min is not None and not self.delta_min < 0:
            bad("delta_min", self.delta_min, "< 0 rad/s per step")
        if self.delta_max is not None and not self.delta_max > 0:
            bad("delta_max", self.delta_max, "> 0 rad/s per step")
        if self.parametrization is not None and not isinstance(self.parametrization, ExponentialBasis):
            bad("parametrization", self.parametrization, "an ExponentialBasis or None (full MPC)")
        if self.solver not in SOLVERS:
            bad("solver", self.solver, f"one of {', '.join(SOLVERS)}")
        if not self.slack_weight > 0:
            bad("slack_weight", self.slack_weight, "> 0")
        return self


@dataclass
class SolveInfo:
    """What the last `MPC.step` did."""
    status: str = "not solved"
    ok: bool = False
    iterations: int = 0
    solve_time: float = 0.0     # inside the solver [s]
    step_time: float = 0.0      # the whole step: forming F(k), B_ineq(k), solving, extracting [s]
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
    (`previous_command`; `reset()` returns it to hover)."""

    def __init__(self, lin: LinearModel, config: MPCConfig | None = None, u_target: np.ndarray | None = None):
        """`lin` may be the disturbance-augmented model of controller.offset_free (then the state
        passed to `step` is [xi; d_hat]) with `u_target` its steady-state input map (input_target)."""
        self.config = cfg = (config or MPCConfig()).validated()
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
        lim = np.radians(cfg.angle_limit_deg - cfg.angle_backoff_deg)
        self.C_r, self.C_c = selection(REGULATED, n), selection(CONSTRAINED, n)
        self.P = None if cfg.parametrization is None else cfg.parametrization.matrix(N, m, lin.tau_s)
        self.qp: QPData = build_qp(
            lin.A, lin.B, lin.x_eq, lin.u_eq, N, _diag_or_matrix(cfg.Q_y), _diag_or_matrix(cfg.Q_u),
            self.C_r, self.C_c, np.full(2, -lim), np.full(2, lim), np.full(m, cfg.u_min), np.full(m, u_max),
            np.full(m, self.delta_min), np.full(m, self.delta_max), P=self.P, soft=cfg.soft_constraints,
            slack_linear=cfg.slack_weight, u_target=u_target)
        self.solver = make_solver(cfg.solver, **cfg.solver_options)
        self.solver.setup(self.qp)
        # preallocated per-step buffers: the hot path allocates almost nothing
        self._fd = np.empty(n + N * 4)                 # [dxi; y_ref_flat]
        self._yref = self._fd[n:].reshape(N, 4)
        self._gd = np.empty(n + m)                     # [dxi; du_prev]
        self._f = np.empty(self.qp.H.shape[0])
        # only the leading rows of B_ineq(k) (angles, first rate block) depend on xi and u(k-1)
        nz = np.flatnonzero(np.any(self.qp.G != 0, axis=1))
        self._n_dyn = int(nz[-1]) + 1 if len(nz) else 0
        self._G_dyn = np.ascontiguousarray(self.qp.G[:self._n_dyn])
        self._g = np.empty(self._n_dyn)
        self._c_lo = np.clip(self.qp.c_lo, -BIG, BIG)  # finite stand-ins for the infinite sides
        self._c_hi = np.clip(self.qp.c_hi, -BIG, BIG)
        self._lo, self._hi = self._c_lo.copy(), self._c_hi.copy()
        self._first = np.ascontiguousarray(self.qp.to_moves[:m])  # u(k) - u_eq = first rows of v
        self.last = SolveInfo()
        self.reset()

    @property
    def n_variables(self) -> int:
        return self.qp.H.shape[0]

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

    @property
    def previous_command(self) -> np.ndarray:
        """u(k-1) the next `step` uses in the rate constraints when no `u_prev` is given [rad/s]."""
        return self._u_prev.copy()

    def step(self, xi, y_ref, u_prev=None) -> np.ndarray:
        """One MPC iteration: measured state xi (12,), reference y_ref (4,) or (N, 4), optional
        previous applied command u_prev (4,) [rad/s]; returns u(k) [rad/s]."""
        t0 = time.perf_counter()
        xi = np.asarray(xi, dtype=float)
        y = np.asarray(y_ref, dtype=float)
        n, m, N = self.n, self.m, self.N
        if xi.shape != (n,):
            raise ValueError(f"xi has shape {xi.shape}: expected ({n},) in the order "
                             "x, x_dot, y, y_dot, z, z_dot, phi, phi_dot, theta, theta_dot, psi, psi_dot")
        if not math.isfinite(xi.sum()):
            bad = int(np.flatnonzero(~np.isfinite(xi))[0])
            raise ValueError(f"xi[{bad}] = {xi[bad]} is not finite")
        if y.shape == (4,):
            self._yref[:] = y          # constant over the horizon (what the paper's setting implies)
        elif y.shape == (N, 4):
            self._yref[:] = y          # preview
        else:
            raise ValueError(f"y_ref has shape {y.shape}: expected (4,) or (horizon={N}, 4) "
                             "for x [m], y [m], z [m], psi [rad]")
        if not math.isfinite(y.sum()):
            raise ValueError("y_ref contains a non-finite value")
        if u_prev is not None:
            up = np.asarray(u_prev, dtype=float)
            if up.shape != (m,) or not math.isfinite(up.sum()):
                raise ValueError(f"u_prev = {u_prev!r}: expected {m} finite rotor speeds [rad/s]")
            self._u_prev[:] = up
        qp = self.qp
        np.subtract(xi, self.lin.x_eq, out=self._fd[:n])
        self._gd[:n] = self._fd[:n]
        np.subtract(self._u_prev, self.lin.u_eq, out=self._gd[n:])
        np.dot(qp.Fd, self._fd, out=self._f)
        self._f += qp.f_c                                   # F(k), eq. 9 (reduced: F_r, eq. 25)
        d = self._n_dyn
        np.dot(self._G_dyn, self._gd, out=self._g)          # G1 xi(k) + G2 u(k-1), eq. 17
        np.add(self._c_lo[:d], self._g, out=self._lo[:d])
        np.add(self._c_hi[:d], self._g, out=self._hi[:d])
        res = self.solver.solve(self._f, self._lo, self._hi)
        info = SolveInfo(status=res.status, ok=res.ok, iterations=res.iterations, solve_time=res.solve_time,
                         objective=res.objective)
        if res.ok:
            self._z, self._shift = res.z, 0
            u = self.lin.u_eq + self._first @ res.z
            if qp.n_slack:
                info.slack = float(max(0.0, res.z[-qp.n_slack:].max()))
        else:
            # never fail mid-flight: apply the previous plan shifted by one step
            self._shift += 1
            info.fallback = True
            u = np.clip(self.lin.u_eq + self.plan[:m], self.u_min, self.u_max)
        self._u_prev = u
        info.step_time = time.perf_counter() - t0
        self.last = info
        return u

    def predict(self, xi) -> np.ndarray:
        """Predicted states xi(k+1..k+N) (N, 12) of the current plan from xi (eq. 3)."""
        dx = self.qp.Phi @ (np.asarray(xi, float) - self.lin.x_eq) + self.qp.Psi @ self.plan
        return dx.reshape(self.N, self.n) + self.lin.x_eq
