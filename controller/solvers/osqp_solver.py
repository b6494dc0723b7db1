"""OSQP (ADMM) on a rescaled problem, matrices set up once, warm-started and polished.

Unscaled, this QP defeats OSQP (rotor deviations in rad/s, positions in m, a weak input
weight): at default tolerances it stops at the iteration limit or off the exact solvers by
up to 20 rad/s. What makes it agree with DAQP within 1e-3 rad/s on every one of 200
closed-loop QPs of the paper's steps (measured: 5.1e-4 full, 7.5e-4 parametrized):
- a change of variables z = L^-T w with H = L L' turns the Hessian into the identity, and the
  constraint rows are then normalised to unit length;
- the exact-penalty slack (linear weight ~1e7) is as hard for ADMM, so OSQP solves the hard
  QP (no slack columns) and only when that is infeasible the soft one;
- eps 1e-7, rho adapted every 25 iterations, up to 200,000 iterations, 10 polish refinements
  (eps 1e-5 left the full QP 0.08 rad/s off; 1e-6, 4 of 200 QPs beyond 1e-3).
The cost: thousands of ADMM iterations where an active-set method needs a handful, on dense
rows: about 80 ms (parametrized) and 600 ms (full) median per QP, 2 s and 12 s at worst."""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cholesky, solve_triangular

from controller.qp import QPData
from controller.solvers.base import BIG, QPResult, QPSolver, quiet_stdout


class _Scaled:
    """min 1/2 z'Hz + f'z, l <= [I; A] z <= u, solved by OSQP in w = L' z with unit rows."""

    def __init__(self, H, A, z_lb, z_ub, settings):
        import osqp

        n = H.shape[0]
        L = cholesky(H, lower=True)
        self.M = solve_triangular(L, np.eye(n), lower=True).T          # z = M w
        Aw = np.vstack([np.eye(n), A]) @ self.M
        self.rn = np.linalg.norm(Aw, axis=1)
        self.rn[self.rn == 0] = 1.0
        self.A = sp.csc_matrix(Aw / self.rn[:, None])
        self.n, self.settings, self._osqp = n, settings, osqp
        self.l = np.concatenate([z_lb, np.zeros(A.shape[0])])
        self.u = np.concatenate([z_ub, np.zeros(A.shape[0])])
        self.solver = None

    def solve(self, f, lo, hi):
        n = self.n
        self.l[n:], self.u[n:] = lo, hi
        l = np.clip(self.l, -BIG, BIG) / self.rn
        u = np.clip(self.u, -BIG, BIG) / self.rn
        q = self.M.T @ f
        if self.solver is None:
            self.solver = self._osqp.OSQP()
            self.solver.setup(sp.eye(n, format="csc"), q, self.A, l, u, **self.settings)
        else:
            self.solver.update(q=q, l=l, u=u)
        with quiet_stdout():  # OSQP's C code prints 'Polishing not needed' even with verbose=False
            res = self.solver.solve(raise_error=False)
        status = str(res.info.status).lower()
        ok = status.startswith("solved") and "inaccurate" not in status
        return (self.M @ res.x if ok else None), ok, status, int(res.info.iter)


class OsqpSolver(QPSolver):
    name = "osqp"
    DEFAULTS = dict(eps_abs=1e-7, eps_rel=1e-7, max_iter=200000, adaptive_rho_interval=25, polishing=True,
                    polish_refine_iter=10, verbose=False, warm_starting=True)

    def __init__(self, **settings):
        self.settings = {**self.DEFAULTS, **settings}
        import osqp

        try:  # OSQP checks its settings at setup: try them on a one-variable problem now
            with quiet_stdout():
                osqp.OSQP().setup(sp.eye(1, format="csc"), np.zeros(1), sp.eye(1, format="csc"), -np.ones(1),
                                  np.ones(1), **self.settings)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"MPCConfig.solver_options = {settings!r} rejected by OSQP: {exc}") from None

    def setup(self, qp: QPData) -> None:
        self.qp = qp
        self._row_buffers(qp)
        self.ns = qp.n_slack
        self.nv = qp.H.shape[0] - self.ns
        self._soft = None
        if self.ns:
            # the soft QP stacks [upper angle rows (-s); lower angle rows (+s); the rest]
            self.n_ang = (qp.angle_rows.stop - qp.angle_rows.start) // 2
            A_hard = np.vstack([qp.A[:self.n_ang, :self.nv], qp.A[2 * self.n_ang:, :self.nv]])
        else:
            A_hard = qp.A
        self._hard = _Scaled(qp.H[:self.nv, :self.nv], A_hard, qp.z_lb[:self.nv], qp.z_ub[:self.nv],
                             self.settings)

    def solve(self, f, lo, hi) -> QPResult:
        qp, na = self.qp, getattr(self, "n_ang", 0)
        t0 = time.perf_counter()
        if self.ns:
            lo_h = np.concatenate([lo[na:2 * na], lo[2 * na:]])
            hi_h = np.concatenate([hi[:na], hi[2 * na:]])
            v, ok, status, iters = self._hard.solve(f[:self.nv], lo_h, hi_h)
            z = None if v is None else np.concatenate([v, np.zeros(self.ns)])
            if not ok and "infeasible" in status:
                if self._soft is None:
                    self._soft = _Scaled(qp.H, qp.A, qp.z_lb, qp.z_ub, self.settings)
                z, ok, status, it2 = self._soft.solve(f, lo, hi)
                iters += it2
        else:
            z, ok, status, iters = self._hard.solve(f, lo, hi)
        dt = time.perf_counter() - t0
        return QPResult(z, ok, status, iters, float(0.5 * z @ qp.H @ z + f @ z) if ok else np.nan, dt)

    def reset(self) -> None:
        self._hard.solver = None
        if self._soft is not None:
            self._soft.solver = None
