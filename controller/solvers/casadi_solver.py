"""qpOASES (the paper's solver) through CasADi's conic interface. The conic object is built once; qpOASES hot-starts between calls unless
``cold=True``, which rebuilds it every step (the paper's setting, for its comparison)."""
from __future__ import annotations

import time

import casadi as ca
import numpy as np

from controller.qp import QPData
from controller.solvers.base import QPResult, QPSolver, quiet_stdout

PLUGIN_OPTIONS = {
    "qpoases": {"printLevel": "none", "error_on_fail": False, "sparse": False},
}


class CasadiConicSolver(QPSolver):
    def __init__(self, plugin: str = "qpoases", cold: bool = False, **options):
        self.plugin = plugin
        self.name = plugin + ("_cold" if cold else "")
        self.cold = cold
        self.options = {**PLUGIN_OPTIONS.get(plugin, {"error_on_fail": False}), **options}
        try:  # CasADi checks option names and types when the conic is made: try them on a 1 x 1 QP now
            with quiet_stdout():
                ca.conic("check", plugin, {"h": ca.Sparsity.dense(1, 1), "a": ca.Sparsity(0, 1)}, self.options)
        except RuntimeError as exc:
            first = next((ln for ln in str(exc).splitlines() if ln.strip()), str(exc))
            raise ValueError(f"MPCConfig.solver_options = {options!r} rejected by {plugin}: "
                             f"{first.split(': ', 1)[-1]}") from None

    def setup(self, qp: QPData) -> None:
        self.qp = qp
        self._row_buffers(qp)
        self.H = ca.DM(qp.H)
        self.A = ca.DM(qp.A)
        self.lbx = ca.DM(qp.z_lb)   # CasADi maps +-inf to each plugin's own infinity
        self.ubx = ca.DM(qp.z_ub)
        self._solver = None
        self._last = None

    def _make(self):
        return ca.conic("mpc_qp", self.plugin, {"h": self.H.sparsity(), "a": self.A.sparsity()}, self.options)

    def solve(self, f, lo, hi) -> QPResult:
        t0 = time.perf_counter()
        fresh = self._solver is None or self.cold
        if fresh:
            with quiet_stdout():
                self._solver = self._make()
        args = dict(h=self.H, g=f, a=self.A, lba=lo, uba=hi, lbx=self.lbx, ubx=self.ubx)
        if self._last is not None and not self.cold:
            args.update(x0=self._last["x"], lam_x0=self._last["lam_x"], lam_a0=self._last["lam_a"])
        if fresh:  # qpOASES prints its banner when a new problem is first solved
            with quiet_stdout():
                sol = self._solver(**args)
        else:
            sol = self._solver(**args)
        dt = time.perf_counter() - t0
        stats = self._solver.stats()
        ok = bool(stats.get("success", False))
        self._last = sol if ok else None
        iters = stats.get("iter_count", stats.get("n_iter", 0)) or 0
        return QPResult(np.array(sol["x"]).ravel() if ok else None, ok,
                        "optimal" if ok else str(stats.get("return_status", "failed")), int(iters),
                        float(sol["cost"]) if ok else np.nan, dt)

    def reset(self) -> None:
        self._solver = None
        self._last = None
