"""DAQP: dense dual active-set, workspace reused and warm-started from the last active set."""
from __future__ import annotations

import time

import numpy as np

from controller.qp import QPData
from controller.solvers.base import QPResult, QPSolver, finite

_STATUS = {1: "optimal", 2: "optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
           -4: "iteration_limit", -5: "nonconvex", -6: "overdetermined_initial_active_set"}


class DaqpSolver(QPSolver):
    name = "daqp"

    def __init__(self, **settings):
        self.settings = settings

    def setup(self, qp: QPData) -> None:
        import daqp

        self.qp = qp
        self.n = qp.H.shape[0]
        self._bu = np.concatenate([finite(qp.z_ub), np.zeros(qp.A.shape[0])])
        self._bl = np.concatenate([finite(qp.z_lb), np.zeros(qp.A.shape[0])])
        self._model = None
        self._daqp = daqp

    def _build(self, f, lo, hi):
        m = self._daqp.Model()
        m.setup(np.ascontiguousarray(self.qp.H), f, np.ascontiguousarray(self.qp.A), self._bu, self._bl)
        if self.settings:
            m.settings = dict(self.settings)
        return m

    def solve(self, f, lo, hi) -> QPResult:
        n = self.n
        self._bu[n:] = hi   # the MPC passes finite bounds (infinite sides as +-BIG)
        self._bl[n:] = lo
        t0 = time.perf_counter()
        if self._model is None:
            self._model = self._build(f, lo, hi)
        else:
            self._model.update(f=f, bupper=self._bu, blower=self._bl)
        x, fval, flag, info = self._model.solve()
        dt = time.perf_counter() - t0
        ok = flag > 0
        return QPResult(np.array(x) if ok else None, ok, _STATUS.get(flag, f"exitflag {flag}"),
                        int(info.get("iterations", 0)), float(fval) if ok else np.nan, dt)

    def reset(self) -> None:
        self._model = None
