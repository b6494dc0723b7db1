"""DAQP: dense dual active-set, workspace set up once and warm-started from the last active set."""
from __future__ import annotations

import time

import numpy as np

from controller.qp import QPData
from controller.solvers.base import QPResult, QPSolver, finite

_STATUS = {1: "optimal", 2: "optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
           -4: "iteration_limit", -5: "nonconvex", -6: "overdetermined_initial_active_set"}


def _known_settings() -> dict:
    import daqp

    return daqp.Model().settings


class DaqpSolver(QPSolver):
    name = "daqp"

    def __init__(self, **settings):
        known = _known_settings()
        unknown = sorted(set(settings) - set(known))
        if unknown:
            raise ValueError(f"MPCConfig.solver_options: unknown DAQP setting(s) {', '.join(map(repr, unknown))} "
                             f"(known: {', '.join(known)})")
        for k, v in settings.items():
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise ValueError(f"MPCConfig.solver_options[{k!r}] = {v!r}: DAQP settings are finite numbers")
            if isinstance(known[k], int) and float(v) != int(v):
                raise ValueError(f"MPCConfig.solver_options[{k!r}] = {v!r}: an integer")
        self.settings = {k: (int(v) if isinstance(known[k], int) else float(v)) for k, v in settings.items()}

    def setup(self, qp: QPData) -> None:
        """Set the workspace up now (the factorisation of H and A R^-1 is the expensive part),
        so that the first step costs what any other does."""
        import daqp

        self.qp = qp
        self.n = n = qp.H.shape[0]
        mA = qp.A.shape[0]
        self._bu = np.concatenate([finite(qp.z_ub), finite(qp.c_hi)])
        self._bl = np.concatenate([finite(qp.z_lb), finite(qp.c_lo)])
        self.hi, self.lo = self._bu[n:], self._bl[n:]   # the row bounds, written in place by the MPC
        self._sense = np.zeros(n + mA, dtype=np.intc)
        self._model = daqp.Model()
        self._model.setup(np.ascontiguousarray(qp.H), np.ascontiguousarray(qp.f_c), np.ascontiguousarray(qp.A),
                          self._bu, self._bl, self._sense)
        if self.settings:
            self._model.settings = dict(self.settings)
        self._cold = True

    def solve(self, f, lo, hi) -> QPResult:
        if hi is not self.hi:   # the MPC writes into self.hi/self.lo directly; other callers get a copy
            self.hi[:] = hi
            self.lo[:] = lo
        t0 = time.perf_counter()
        if self._cold:          # an explicit empty working set: a cold start without a new setup
            self._model.update(f=f, bupper=self._bu, blower=self._bl, sense=self._sense)
            self._cold = False
        else:
            self._model.update(f=f, bupper=self._bu, blower=self._bl)
        x, fval, flag, info = self._model.solve()
        dt = time.perf_counter() - t0
        ok = flag > 0
        return QPResult(x if ok else None, ok, _STATUS.get(flag, f"exitflag {flag}"),
                        info["iterations"], fval if ok else np.nan, dt)

    def reset(self) -> None:
        self._cold = True
