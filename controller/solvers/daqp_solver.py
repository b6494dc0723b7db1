"""DAQP: dense dual active-set, workspace set up once and warm-started from the last active set."""
from __future__ import annotations

import time

import numpy as np

from controller.qp import QPData
from controller.solvers.base import BIG, QPResult, QPSolver, finite

_STATUS = {1: "optimal", 2: "optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
           -4: "iteration_limit", -5: "nonconvex", -6: "overdetermined_initial_active_set"}


def _known_settings() -> dict:
    import daqp

    return daqp.Model().settings


# This back-end's own options next to DAQP's settings (same solver_options dict):
# hard_first = 1: with soft angle limits, solve the QP without slacks first and the soft QP only
# when that one is infeasible. Where the hard QP is feasible the exact penalty makes the soft
# solution the hard one with zero slack (same u), and the hard QP has fewer variables and a
# working set that is not perturbed by the slack bounds.
# hard_first = -1 (default): on for QPs in more than HARD_FIRST_MIN_VARIABLES variables (the full
# MPC, paper scenario: worst step 381 -> 137 iterations; the parametrized QP gains nothing).
OWN_SETTINGS = {"hard_first": -1}
HARD_FIRST_MIN_VARIABLES = 64
# DAQP's default primal_tol 1e-6 lets warm- and cold-started solutions of the full MPC differ by
# up to 5e-4 rad/s; at 1e-9 they agree to ~1e-11 for ~10 % more iterations on average.
DEFAULT_SETTINGS = {"primal_tol": 1e-9}


class DaqpSolver(QPSolver):
    name = "daqp"

    def __init__(self, **settings):
        known = {**_known_settings(), **OWN_SETTINGS}
        unknown = sorted(set(settings) - set(known))
        if unknown:
            raise ValueError(f"MPCConfig.solver_options: unknown DAQP setting(s) {', '.join(map(repr, unknown))} "
                             f"(known: {', '.join(known)})")
        for k, v in settings.items():
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise ValueError(f"MPCConfig.solver_options[{k!r}] = {v!r}: DAQP settings are finite numbers")
            if isinstance(known[k], int) and float(v) != int(v):
                raise ValueError(f"MPCConfig.solver_options[{k!r}] = {v!r}: an integer")
        self.settings = {**DEFAULT_SETTINGS, **{k: (int(v) if isinstance(known[k], int) else float(v))
                                                for k, v in settings.items() if k not in OWN_SETTINGS}}
        hard = int(settings.get("hard_first", OWN_SETTINGS["hard_first"]))
        if hard not in (-1, 0, 1):
            raise ValueError(f"MPCConfig.solver_options['hard_first'] = {hard!r}: -1 (auto), 0 (off) or 1 (on)")
        self.hard_first = hard

    def setup(self, qp: QPData) -> None:
        """Keep the QP; the workspace (the factorisation of H and A R^-1, the expensive part) is
        set up once, by `bind` or by the first `solve`, so the first step costs what any other does."""
        self.qp = qp
        self.n = n = qp.H.shape[0]
        self._row_buffers(qp)
        self._model = None
        self._bound = False
        self._cold = self._cold_h = True
        self._hard, self._hard_iterations, self._bl_h_stale = None, 0, False

    def _make(self, A: np.ndarray, bu: np.ndarray, bl: np.ndarray, f: np.ndarray) -> None:
        import daqp

        self._bu, self._bl, self._f = bu, bl, f
        self._sense = np.zeros(bu.size, dtype=np.intc)
        self._model = daqp.Model()
        self._model.setup(np.ascontiguousarray(self.qp.H), f, np.ascontiguousarray(A), bu, bl, self._sense)
        if self.settings:
            self._model.settings = dict(self.settings)
        self._cold = True

    def bind(self, W_f, W_hi, W_lo) -> None:
        """DAQP's own layout, so that one product per step writes everything that moves: every
        moving row made an upper bound (a lower-bounded row a'z >= lo is -a'z <= -lo; a two-sided
        one becomes two rows), and f, the variable bounds and those upper bounds side by side in
        one buffer. The blower vector never changes. Same QP, same solution."""
        qp, n, d = self.qp, self.n, W_hi.shape[0]
        rows, maps, src = [], [], []                   # src: (row of qp.A, +1 upper / -1 negated lower)
        for i in range(d):
            if np.isfinite(W_hi[i, -1]):
                rows.append(qp.A[i])
                maps.append(W_hi[i])
                src.append((i, 1))
            if np.isfinite(W_lo[i, -1]):
                rows.append(-qp.A[i])
                maps.append(-W_lo[i])
                src.append((i, -1))
        self._src = np.array(src, dtype=int).reshape(-1, 2)
        self._d = d
        d1, n_f = len(rows), W_f.shape[0]
        A = np.vstack(rows + [qp.A[d:]]) if rows else qp.A[d:]
        W = np.zeros((n_f + n + d1, W_f.shape[1]))
        W[:n_f] = W_f
        W[n_f:n_f + n, -1] = finite(qp.z_ub)          # constant rows: the variable bounds
        if maps:
            W[n_f + n:] = np.array(maps)
        W[:, -1] = finite(W[:, -1])
        buf = np.empty(n_f + n + A.shape[0])
        buf[n_f + n + d1:] = finite(qp.c_hi[d:])
        bl = np.concatenate([finite(qp.z_lb), np.full(d1, -BIG), finite(qp.c_lo[d:])])
        np.dot(W, np.r_[np.zeros(W.shape[1] - 1), 1.0], out=buf[:n_f + n + d1])
        self._W, self._head = W, buf[:n_f + n + d1]
        self._make(A, buf[n_f:], bl, buf[:n_f])
        self._bound, self._bl_dirty = True, False
        self._hard = None
        ns = qp.n_slack
        hard = self.hard_first == 1 or (self.hard_first == -1 and n > HARD_FIRST_MIN_VARIABLES)
        if hard and ns and not np.any(qp.H[:n - ns, n - ns:]) and not np.any(A[d1:, n - ns:]):
            import daqp

            nh = n - ns                                # the slacks are the last ns variables
            self._nh, self._ns = nh, ns
            # dropping the slack columns leaves the hard rows; an angle row's upper and (negated)
            # lower copies become one two-sided row again (fewer rows for every iteration to check)
            half = qp.angle_rows.stop // 2
            where = {(int(i), int(sg)): j for j, (i, sg) in enumerate(self._src)}
            pairs = [(where[(i, 1)], where[(i + half, -1)]) for i in range(half)
                     if (i, 1) in where and (i + half, -1) in where and np.array_equal(qp.A[i, :nh], qp.A[i + half, :nh])]
            paired = {j for pr in pairs for j in pr}
            rest = [j for j in range(A.shape[0]) if j not in paired]
            self._h_up = np.array([u for u, _ in pairs] + rest, dtype=np.intp)   # bu_h[nh:] = rows' bu[h_up]
            self._h_neg = np.array([lo for _, lo in pairs], dtype=np.intp)       # bl_h of the pairs = -bu[h_neg]
            self._h_rest = np.array(rest, dtype=np.intp)
            rows_bu, rows_bl = self._bu[n:], self._bl[n:]
            self._bu_h = np.concatenate([self._bu[:nh], rows_bu[self._h_up]])
            self._bl_h = np.concatenate([self._bl[:nh], -rows_bu[self._h_neg], rows_bl[self._h_rest]])
            self._sense_h = np.zeros(self._bu_h.size, dtype=np.intc)
            self._hard = daqp.Model()
            self._hard.setup(np.ascontiguousarray(qp.H[:nh, :nh]), self._f[:nh],
                             np.ascontiguousarray(A[self._h_up, :nh]), self._bu_h, self._bl_h, self._sense_h)
            if self.settings:
                self._hard.settings = dict(self.settings)
            self._cold_h, self._bl_h_stale = True, False

    def solve_w(self, w, f_extra=None) -> QPResult:
        if w is not None:
            np.dot(self._W, w, out=self._head)        # f, variable bounds, moving row bounds: one product
            if self._bl_dirty:                        # a generic solve() changed the constant rows' bounds
                self._bu[self.n + len(self._src):] = finite(self.qp.c_hi[self._d:])
                self._bl[self.n + len(self._src):] = finite(self.qp.c_lo[self._d:])
                self._model.update(blower=self._bl)
                self._bl_dirty = False
                self._bl_h_stale = True
        if f_extra is not None:
            self._f += f_extra
        t0 = time.perf_counter()
        if self._hard is not None:
            res = self._solve_hard(t0)
            if res is not None:
                return res
        if self._cold:          # an explicit empty working set: a cold start without a new setup
            self._model.update(f=self._f, bupper=self._bu, sense=self._sense)
            self._cold = False
        else:
            self._model.update(f=self._f, bupper=self._bu)
        x, fval, flag, info = self._model.solve()
        dt = time.perf_counter() - t0
        ok = flag > 0
        return QPResult(x if ok else None, ok, (_STATUS.get(flag) or f"exitflag {flag}"),
                        info["iterations"] + self._hard_iterations, fval if ok else np.nan, dt)

    def _solve_hard(self, t0: float) -> QPResult | None:
        """The QP without slacks, from the soft QP's buffers; None when it is infeasible (then
        the soft QP is solved, its iterations counted on top)."""
        nh, bu_h, bl_h = self._nh, self._bu_h, self._bl_h
        rows_bu = self._bu[self.n:]
        np.take(rows_bu, self._h_up, out=bu_h[nh:])
        lo = bl_h[nh:nh + self._h_neg.size]
        np.take(rows_bu, self._h_neg, out=lo)
        np.negative(lo, out=lo)
        if self._bl_h_stale:
            np.take(self._bl[self.n:], self._h_rest, out=bl_h[nh + self._h_neg.size:])
            self._bl_h_stale = False
        if self._cold_h:
            self._hard.update(f=self._f[:nh], bupper=bu_h, blower=bl_h, sense=self._sense_h)
            self._cold_h = False
        else:
            self._hard.update(f=self._f[:nh], bupper=bu_h, blower=bl_h)
        x, fval, flag, info = self._hard.solve()
        self._hard_iterations = info["iterations"]
        if flag > 0:
            z = np.zeros(self.n)
            z[:nh] = x
            return QPResult(z, True, _STATUS[flag], info["iterations"], fval, time.perf_counter() - t0)
        return None

    def solve(self, f, lo, hi) -> QPResult:
        if self._bound:         # the generic entry after bind: the row bounds into DAQP's layout
            n, d, (rows, sign) = self.n, self._d, self._src.T
            d1 = rows.size
            self._bu[n:n + d1] = finite(np.where(sign > 0, np.asarray(hi)[rows], -np.asarray(lo)[rows]))
            self._bu[n + d1:] = finite(np.asarray(hi)[d:])
            self._bl[n + d1:] = finite(np.asarray(lo)[d:])
            self._f[:] = f
            self._model.update(f=self._f, bupper=self._bu, blower=self._bl)
            self._bl_dirty = self._bl_h_stale = True
            return self.solve_w(None)
        if self._model is None:
            self._make(self.qp.A, np.concatenate([finite(self.qp.z_ub), self.hi]),
                       np.concatenate([finite(self.qp.z_lb), self.lo]), np.array(f, dtype=float))
            self.hi, self.lo = self._bu[self.n:], self._bl[self.n:]
        if hi is not self.hi:   # callers writing into self.hi/self.lo directly avoid this copy
            self.hi[:] = hi
            self.lo[:] = lo
        self._f[:] = f
        t0 = time.perf_counter()
        if self._cold:
            self._model.update(f=self._f, bupper=self._bu, blower=self._bl, sense=self._sense)
            self._cold = False
        else:
            self._model.update(f=self._f, bupper=self._bu, blower=self._bl)
        x, fval, flag, info = self._model.solve()
        dt = time.perf_counter() - t0
        ok = flag > 0
        return QPResult(x if ok else None, ok, (_STATUS.get(flag) or f"exitflag {flag}"),
                        info["iterations"], fval if ok else np.nan, dt)

    def reset(self) -> None:
        self._cold = self._cold_h = True
