"""DAQP: dense dual active-set, workspace set up once and warm-started from the last active set."""
from __future__ import annotations

import time

import numpy as np

from controller.qp import QPData
from controller.solvers.base import BIG, QPResult, QPSolver, finite
from controller.solvers.daqp_start import ShiftedStart, depths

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
# shifted_start = -1 (default): on when the QP says which constraint is which one a step earlier
# (QPData.earlier: the full MPC). Each step starts DAQP from the last step's active set shifted one
# step forward in the horizon (the plan moves on by a step), instead of the same set unshifted;
# a set that stood still over the last two steps keeps DAQP's own factorised working set.
# Paper scenario, full MPC: mean iterations 18.2 -> 4.9, the 90 steps after the 40 s jump at most
# 86 (were up to 165); the same solutions (DAQP finishes exactly from any start).
# 0 = off (DAQP's own warm start), 1 = on (an error for a QP without the map).
# working_steps = -1 (default): with the shifted start, 4 (WORKING_STEPS). The hard QP is solved first
# with only the rows whose bounds move (the angles, the first rate limits) and the constraints of
# the first `working_steps` horizon steps; the others (rotor bounds, later rate limits) are checked
# at its solution and the QP with all rows is solved, from that active set, only when one is
# violated. A relaxation's solution that satisfies every row is the solution, so the answer is
# the same; DAQP's iterations cost in proportion to its rows (paper full MPC: 304 -> 120 rows and
# 200 -> 16 bounds; the t = 40 s jump 137 -> 113 iterations, 2.75 -> 1.87 ms CPU). 0 = off.
# relax_infeasible = 1 (default): a hard-first QP found infeasible is solved by relaxing the angle bounds
# (`_solve_relaxed`) instead of as the soft QP; 0: the soft QP. Issue 17's lighter-airframe flight with
# the loop as it was (tests/test_robust.py): the soft QP took up to 3900 iterations (DAQP cycling on
# weights 1e9 against 1e2) and the roll oscillation grew until the run was lost; relaxing instead,
# at most 199 iterations and the flight completes at 5.47 deg.
OWN_SETTINGS = {"hard_first": -1, "shifted_start": -1, "working_steps": -1, "relax_infeasible": 1}
RELAX_FIRST = 2e-4      # rad: the first relaxation tried
RELAX_MAX = 1.0         # rad: beyond this the soft QP is solved
RELAX_BISECTIONS = 3    # the bracket [s, 2 s] narrowed to s / 8: at most 1/8 above the least relaxation,
RELAX_TOLERANCE = 1e-4  # rad, or to this (0.006 deg), whichever is wider
WORKING_STEPS = 4     # paper full MPC: rate limits were active up to step 3, rotor bounds never
LAZY_GATHER_NNZ = 8   # the checked rows with at most this many nonzeros are evaluated as a gather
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
        shift = int(settings.get("shifted_start", OWN_SETTINGS["shifted_start"]))
        if shift not in (-1, 0, 1):
            raise ValueError(f"MPCConfig.solver_options['shifted_start'] = {shift!r}: -1 (auto), 0 (off) or 1 (on)")
        self.shifted_start = shift
        steps = int(settings.get("working_steps", OWN_SETTINGS["working_steps"]))
        if steps < -1:
            raise ValueError(f"MPCConfig.solver_options['working_steps'] = {steps!r}: -1 (auto), 0 (off) or a "
                             "number of horizon steps >= 1")
        self.working_steps = steps
        relax = int(settings.get("relax_infeasible", OWN_SETTINGS["relax_infeasible"]))
        if relax not in (0, 1):
            raise ValueError(f"MPCConfig.solver_options['relax_infeasible'] = {relax!r}: 0 (off) or 1 (on)")
        self.relax = bool(relax)

    def setup(self, qp: QPData) -> None:
        """Keep the QP; the workspace (the factorisation of H and A R^-1, the expensive part) is
        set up once, by `bind` or by the first `solve`, so the first step costs what any other does."""
        self.qp = qp
        self.n = n = qp.H.shape[0]
        self._row_buffers(qp)
        self._model = None
        self._bound = False
        self._cold = self._cold_h = True
        self._hard, self._hard_on, self._hard_iterations, self._bl_h_stale = None, False, 0, False
        self._next = self._next_h = None                # shifted-start maps (bind)
        self._lam = self._lam_h = None                  # the last step's multipliers, per model
        self._work = None                               # the hard QP on its working rows (bind)
        self._lam_all = None                            # the hard QP with all rows holds the active set
        self.full_row_solves = 0                        # steps whose working-row solution violated a row
        self.relaxed_solves = 0                         # steps solved by relaxing the angle bounds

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
        self._hard, self._hard_on, self._work = None, False, None
        shift = self.shifted_start == 1 or (self.shifted_start == -1 and qp.earlier is not None)
        if shift and qp.earlier is None:
            raise ValueError("MPCConfig.solver_options['shifted_start'] = 1 needs a QP whose variables are the "
                             "moves of each step (the full MPC, parametrization = None)")
        # the side of a constraint of qp that each DAQP row's upper / lower bound stands for,
        # as 2 c (+1 for a lower side), c = variable bound or n + row of qp.A
        n_c = A.shape[0] - d1
        sides_up = np.concatenate([2 * np.arange(n), 2 * (n + self._src[:, 0]) + (self._src[:, 1] < 0),
                                   2 * (n + d + np.arange(n_c))])
        sides_lo = np.concatenate([2 * np.arange(n) + 1, np.full(d1, -1), 2 * (n + d + np.arange(n_c)) + 1])
        if shift:
            self._next = ShiftedStart(qp.earlier, sides_up, sides_lo)
        ns = qp.n_slack - qp.kept_slacks              # the slacks of soft-only outputs (speeds) stay
        hard = self.hard_first == 1 or (self.hard_first == -1 and n > HARD_FIRST_MIN_VARIABLES)
        if hard and ns and not np.any(qp.H[:n - ns, n - ns:]) and not np.any(A[d1:, n - ns:]):
            nh = n - ns                                # the dropped slacks are the last ns variables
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
            self._hard_on = True
            self._H_h, self._A_h = np.ascontiguousarray(qp.H[:nh, :nh]), np.ascontiguousarray(A[self._h_up, :nh])
            self._cold_h, self._bl_h_stale = True, False
            if shift:   # a merged angle row: its upper side is row i's, its lower side row i + half's
                rows_up, rows_lo = sides_up[n:], sides_lo[n:]
                up_h = np.concatenate([sides_up[:nh], rows_up[self._h_up]])
                lo_h = np.concatenate([sides_lo[:nh], rows_up[self._h_neg], rows_lo[self._h_rest]])
                self._next_h = ShiftedStart(qp.earlier, up_h, lo_h)
                steps = WORKING_STEPS if self.working_steps == -1 else self.working_steps
                if steps > 0:
                    self._bind_working(qp, self._A_h, up_h, lo_h, self._h_up < d1, steps)
            if self._work is None:   # with working rows, the hard QP with all rows is set up on first need
                self._hard_model()

    def _hard_model(self):
        """The DAQP model of the hard QP with all its rows (set up once, on first use)."""
        if self._hard is None:
            import daqp

            self._hard = daqp.Model()
            self._hard.setup(self._H_h, self._f[:self._nh].copy(), self._A_h, self._bu_h.copy(), self._bl_h.copy(),
                             np.zeros(self._bu_h.size, dtype=np.intc))
            if self.settings:
                self._hard.settings = dict(self.settings)
        return self._hard

    def _bind_working(self, qp: QPData, A_h: np.ndarray, up_h: np.ndarray, lo_h: np.ndarray,
                      moving: np.ndarray, steps: int) -> None:
        """The hard model on its working rows: those whose bounds move and the constraints of the
        first `steps` horizon steps (variable bounds only as a leading block, as DAQP takes them)."""
        import daqp

        nh = self._nh
        depth = depths(qp.earlier)[up_h // 2]         # the horizon step of each hard constraint
        keep = np.concatenate([np.zeros(nh, bool), moving]) | (depth < steps)
        nb = int(np.argmin(keep[:nh])) if not keep[:nh].all() else nh   # the leading block of bounds
        extra = nb + np.flatnonzero(keep[nb:nh])       # bounds kept beyond it (kept slacks): rows of DAQP
        rows, lazy = np.flatnonzero(keep[nh:]), np.flatnonzero(~keep[nh:])
        if lazy.size == 0 and nb + extra.size == nh:
            return
        self._w_idx = np.concatenate([np.arange(nb), extra, nh + rows])   # working entry -> hard entry
        out_b = np.setdiff1d(np.arange(nb, nh), extra)
        self._w_out = np.concatenate([out_b, nh + lazy])   # the hard entries checked afterwards
        # the checked entries as a gather: each lazy row has few nonzeros (a rate limit: 2), a bound one
        checked = np.vstack([np.eye(nh)[out_b], A_h[lazy]])
        k = max(1, int((checked != 0).sum(axis=1).max())) if checked.size else 1
        if k <= LAZY_GATHER_NNZ:
            order = np.argsort(checked == 0, axis=1, kind="stable")[:, :k]   # each row's nonzeros first
            self._lazy_idx = np.ascontiguousarray(order.T)              # (k, rows): one gather per nonzero
            self._lazy_coef = np.ascontiguousarray(np.take_along_axis(checked, order, axis=1).T)
            self._A_lazy = None
        else:
            self._lazy_idx = self._lazy_coef = None
            self._A_lazy = np.ascontiguousarray(checked)
        self._bu_w, self._bl_w = self._bu_h[self._w_idx], self._bl_h[self._w_idx]
        self._work = daqp.Model()
        A_w = np.vstack([np.eye(nh)[extra], A_h[rows]])
        self._work.setup(np.ascontiguousarray(qp.H[:nh, :nh]), self._f[:nh].copy(), np.ascontiguousarray(A_w),
                         self._bu_w, self._bl_w, np.zeros(self._w_idx.size, dtype=np.intc))
        if self.settings:
            self._work.settings = dict(self.settings)
        self._next_w = ShiftedStart(qp.earlier, up_h[self._w_idx], lo_h[self._w_idx])
        self._cold_w = True
        self._tol = float(self.settings.get("primal_tol", _known_settings()["primal_tol"]))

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
        lam, lam_h = self._lam, self._lam_h            # a shifted start uses the previous step's only
        self._lam = self._lam_h = None
        if self._hard_on:
            res = self._solve_hard(t0, lam_h)
            if res is not None:
                return res
        self._lam_all = None                           # the soft QP: the next step starts on the working rows
        x, fval, flag, info, its = self._start_and_solve(self._model, self._cold, self._next, lam,
                                                         f=self._f, bupper=self._bu)
        self._cold = False
        dt = time.perf_counter() - t0
        ok = flag > 0
        if ok:
            self._lam = info["lam"]
        return QPResult(x if ok else None, ok, (_STATUS.get(flag) or f"exitflag {flag}"),
                        its + self._hard_iterations, fval if ok else np.nan, dt)

    def _start_and_solve(self, model, cold: bool, maps, lam, **data):
        """Update `model` with `data` and solve it, started from the empty working set (`cold`),
        from the last step's active set shifted one step (`maps`, a ShiftedStart, and the last
        multipliers `lam`), or else from DAQP's own last working set. A shifted set DAQP cannot start from is dropped for the
        empty one. Returns x, fval, flag, info and the iterations of all attempts."""
        seed = None if cold or maps is None or lam is None else maps.seed(lam)
        if cold:
            data["sense"] = np.zeros(data["bupper"].size, dtype=np.intc)
        elif seed is not None:
            data["sense"] = seed
        model.update(**data)
        x, fval, flag, info = model.solve()
        its = info["iterations"]
        if seed is not None and flag in (-2, -6):            # cycling / an overdetermined start: again from empty
            model.update(sense=np.zeros(data["sense"].size, dtype=np.intc))
            x, fval, flag, info = model.solve()
            its += info["iterations"]
        return x, fval, flag, info, its

    def _solve_hard(self, t0: float, lam) -> QPResult | None:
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
        res = self._hard_attempt(t0, lam)
        if res is None and self.relax:
            res = self._solve_relaxed(t0)
        return res

    def _hard_attempt(self, t0: float, lam, retry: bool = False) -> QPResult | None:
        """The hard QP with the bounds now in bu_h, bl_h (on its working rows if it has them)."""
        nh, bu_h, bl_h = self._nh, self._bu_h, self._bl_h
        if self._work is not None:
            return self._solve_working(t0, lam, retry)
        x, fval, flag, info, its = self._start_and_solve(self._hard, self._cold_h, self._next_h, lam,
                                                         f=self._f[:nh], bupper=bu_h, blower=bl_h)
        self._cold_h = False
        self._hard_iterations = its
        if flag > 0:
            self._lam_h = info["lam"]
            z = np.zeros(self.n)
            z[:nh] = x
            return QPResult(z, True, _STATUS[flag], its, fval, time.perf_counter() - t0)
        return None

    def _solve_relaxed(self, t0: float) -> QPResult | None:
        """The hard QP was infeasible: the soft QP's solution by relaxation instead. With one slack
        shared by all steps of an angle, the exact penalty's solution is the hard QP with the angle
        bounds relaxed by the least slack that makes it feasible; that slack is bracketed by
        doubling from RELAX_FIRST and narrowed by up to RELAX_BISECTIONS halvings to within 1/8 of
        itself or RELAX_TOLERANCE (each a warm hard solve, an infeasible one found in a few
        iterations), one slack for both angles. The soft QP itself, whose exact-penalty weights put
        DAQP's iterates on scales up to 1e7 apart, then runs only when no relaxation up to RELAX_MAX
        helps.
        The result's slack entries hold the relaxation (the soft QP's z)."""
        nh, npair = self._nh, self._h_neg.size
        if npair == 0:
            return None
        up = self._bu_h[nh:nh + npair].copy()
        lo = self._bl_h[nh:nh + npair].copy()
        its = self._hard_iterations

        def attempt(s: float) -> QPResult | None:
            nonlocal its
            np.add(up, s, out=self._bu_h[nh:nh + npair])
            np.subtract(lo, s, out=self._bl_h[nh:nh + npair])
            res = self._hard_attempt(t0, None, retry=True)   # DAQP's own working set: the same step
            its += self._hard_iterations
            return res

        s_lo, s, best = 0.0, RELAX_FIRST, None
        while s <= RELAX_MAX:
            best = attempt(s)
            if best is not None:
                break
            s_lo, s = s, 2.0 * s
        if best is None:
            self._hard_iterations = its
            return None
        s_hi = s
        for _ in range(RELAX_BISECTIONS):
            if s_hi - s_lo <= max(RELAX_TOLERANCE, s_hi / 8):
                break
            mid = 0.5 * (s_lo + s_hi)
            res = attempt(mid)
            if res is None:
                s_lo = mid
            else:
                best, s_hi = res, mid
        best.z[nh:] = s_hi                                 # the dropped slacks: the angles' relaxation
        best.iterations = its
        self._hard_iterations = its
        self.relaxed_solves += 1
        return best

    def _solve_working(self, t0: float, lam, retry: bool = False) -> QPResult | None:
        """The hard QP on its working rows; the other constraints checked at that solution, and
        the hard QP with all rows solved from its active set (plus the violated ones) if needed.
        While a constraint outside the working rows is active (rotors held at a bound beyond the
        first steps), the following steps go to the hard QP with all rows straight away, started
        from its own last active set shifted one step (`_lam_all`): a working-row start would miss
        that constraint again every step. `retry`: another solve of the same step (a relaxation)."""
        nh, bu_h, bl_h, idx = self._nh, self._bu_h, self._bl_h, self._w_idx
        if self._lam_all is not None:
            return self._solve_all_rows(t0, None, 0)
        np.take(bu_h, idx, out=self._bu_w)
        np.take(bl_h, idx, out=self._bl_w)
        x, fval, flag, info, its = self._start_and_solve(self._work, self._cold_w, self._next_w, lam, f=self._f[:nh],
                                                         bupper=self._bu_w, blower=self._bl_w)
        self._cold_w = False
        self._hard_iterations = its
        if flag == -1:                                 # a relaxation infeasible: so is the hard QP
            return None
        if flag > 0:
            out, tol = self._w_out, self._tol
            if self._A_lazy is None:                   # a few products per row, not a dense matvec
                v = (x[self._lazy_idx] * self._lazy_coef).sum(axis=0)
            else:
                v = self._A_lazy @ x
            over, under = v > bu_h[out] + tol, v < bl_h[out] - tol
            if not (over.any() or under.any()):
                self._lam_h = info["lam"]
                z = np.zeros(self.n)
                z[:nh] = x
                return QPResult(z, True, _STATUS[flag], its, fval, time.perf_counter() - t0)
            seed = np.zeros(bu_h.size, dtype=np.intc)  # from the working set, with the violated sides
            lam_w = info["lam"]
            seed[idx[lam_w > 0]], seed[idx[lam_w < 0]] = 1, 3
            seed[out[over]], seed[out[under]] = 1, 3
        else:                                          # cycling etc.: the hard QP from the empty set
            seed = np.zeros(bu_h.size, dtype=np.intc)
        return self._solve_all_rows(t0, seed, its)

    def _solve_all_rows(self, t0: float, start, its: int) -> QPResult | None:
        """The hard QP with all its rows, from `start`: a sense array, the last multipliers of this
        model (shifted one step), or None (DAQP's own working set)."""
        nh, idx = self._nh, self._w_idx
        self.full_row_solves += 1
        hard = self._hard_model()
        if start is None or start.dtype == np.intc:
            data = {} if start is None else {"sense": start}
            hard.update(f=self._f[:nh], bupper=self._bu_h, blower=self._bl_h, **data)
            x, fval, flag, info = hard.solve()
            its += info["iterations"]
        else:
            x, fval, flag, info, n_its = self._start_and_solve(hard, False, self._next_h, start, f=self._f[:nh],
                                                               bupper=self._bu_h, blower=self._bl_h)
            its += n_its
        self._hard_iterations = its
        if flag > 0:                                   # (an infeasible try keeps the choice: a relaxation's next
            lam = info["lam"]                          # try is warm from DAQP's working set on the same rows)
            if np.any(lam[self._w_out]):              # active outside the working rows: stay on all rows
                self._lam_all = lam
            else:
                self._lam_all = None
                self._lam_h = lam[idx]                 # the next step starts the working rows again
            z = np.zeros(self.n)
            z[:nh] = x
            return QPResult(z, True, _STATUS[flag], its, fval, time.perf_counter() - t0)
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
            self._lam = self._lam_h = self._lam_all = None            # any QP: DAQP's own warm start, no shift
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
        self._cold = self._cold_h = self._cold_w = True
        self._lam = self._lam_h = self._lam_all = None
        for start in (self._next, self._next_h, getattr(self, "_next_w", None)):
            if start is not None:
                start.reset()
