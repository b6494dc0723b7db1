"""solver = "native": the project's own dual active-set QP (Goldfarb-Idnani on the least-distance
form, ctrl_src/qp.c -- the controller FMU's solver) in process through ctypes. One C call per
MPC.step forms f and the moving row bounds from w, solves warm and returns u(k) and the slack."""
from __future__ import annotations

import dataclasses
import math
import time
import weakref
from dataclasses import dataclass

import numpy as np

from controller.qp import QPData
from controller.solvers.base import BIG, QPResult, QPSolver
from controller.solvers.daqp_solver import HARD_FIRST_MIN_VARIABLES

DEFAULT_MAX_ITER = 1000      # active-set changes per solve
DEFAULT_TOL_PRIMAL = 1e-11   # allowed violation of a unit-scaled row
_STATUS = {1: "optimal", -1: "infeasible", -4: "iteration_limit", -7: "not_finite"}   # qp.h's QP_* codes
_OUTSIDE = 2                 # native.c: a guard row is negative, nothing solved


@dataclass
class LeastDistanceForm:
    """The QP's rows [finite simple bounds; A] in w = R z (H = R'R), each scaled to unit norm, so
    that kept row j reads lo_j <= M_j w <= hi_j; rows without variables are dropped (`keep`).
    The form qp.c solves, for the controller FMU's export and for this back-end alike."""
    Rinv: np.ndarray        # nz x nz, upper triangular: z = Rinv w
    M: np.ndarray           # kept rows x nz, unit rows
    keep: np.ndarray        # over [bound rows; A rows]: the row has variables
    src: np.ndarray         # each kept row's index into [z; A z]
    scale: np.ndarray       # 1 / |a_j' R^-1| of each kept row
    has_lo: np.ndarray      # the side is finite
    has_hi: np.ndarray
    c_lo: np.ndarray        # the scaled constant bounds (0 where the side is absent)
    c_hi: np.ndarray
    n_bounds: int           # leading rows that are simple bounds on z

    @classmethod
    def of(cls, qp: QPData) -> "LeastDistanceForm":
        nz = qp.H.shape[0]
        R = np.linalg.cholesky(qp.H).T                    # H = R'R, R upper
        Rinv = np.triu(np.linalg.solve(R, np.eye(nz)))
        bound_rows = np.flatnonzero(np.isfinite(qp.z_lb) | np.isfinite(qp.z_ub))
        A_full = np.vstack([np.eye(nz)[bound_rows], qp.A])
        lo_full = np.concatenate([qp.z_lb[bound_rows], qp.c_lo])
        hi_full = np.concatenate([qp.z_ub[bound_rows], qp.c_hi])
        src = np.concatenate([bound_rows, nz + np.arange(qp.A.shape[0])])
        M = A_full @ Rinv
        norm = np.linalg.norm(M, axis=1)
        keep = norm > 0
        scale = 1.0 / norm[keep]
        M = M[keep] * scale[:, None]
        lo, hi = lo_full[keep], hi_full[keep]
        has_lo = np.isfinite(lo) & (lo > -BIG)
        has_hi = np.isfinite(hi) & (hi < BIG)
        c_lo = np.where(has_lo, np.clip(lo, -BIG, BIG), 0.0) * scale
        c_hi = np.where(has_hi, np.clip(hi, -BIG, BIG), 0.0) * scale
        return cls(Rinv, M, keep, src[keep], scale, has_lo, has_hi, c_lo, c_hi, len(bound_rows))

    def scaled(self, lo_full: np.ndarray, hi_full: np.ndarray, out_lo: np.ndarray, out_hi: np.ndarray) -> None:
        """Bounds of [z; A z] (unscaled, as QPData holds them) into the kept rows' scaled bounds."""
        out_lo[:] = np.where(self.has_lo, np.clip(lo_full[self.src], -BIG, BIG), 0.0) * self.scale
        out_hi[:] = np.where(self.has_hi, np.clip(hi_full[self.src], -BIG, BIG), 0.0) * self.scale


def _addr(a: np.ndarray) -> int:
    return a.ctypes.data


class NativeSolver(QPSolver):
    """The C solver on one QP; `command_w` is MPC.step's whole solver part in one call."""

    name = "native"

    def __init__(self, max_iter: int = DEFAULT_MAX_ITER, tol_primal: float = DEFAULT_TOL_PRIMAL, hard_first: int = -1,
                 **unknown):
        """hard_first as DAQP's: 1 solve the QP without slacks first (the soft one only where that is
        infeasible), 0 never, -1 (default) for QPs of more than HARD_FIRST_MIN_VARIABLES variables
        (the full MPC, paper run: worst step 380 -> 137 iterations) or whose angle rows merge into
        two-sided rows without the slacks (the parametrized MPC: 224 -> 124 rows; paper replay,
        CPU p99 / median 3.9-4.1 -> 3.1-3.4 at load 2.6, same commands within 1e-6 rad/s)."""
        if unknown:
            raise ValueError(f"MPCConfig.solver_options: unknown native setting(s) {', '.join(map(repr, sorted(unknown)))} "
                             "(known: 'max_iter', 'tol_primal', 'hard_first')")
        if hard_first not in (-1, 0, 1) or isinstance(hard_first, bool):
            raise ValueError(f"MPCConfig.solver_options['hard_first'] = {hard_first!r}: -1 (auto), 0 (off) or 1 (on)")
        if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or not 1 <= max_iter <= 10**7:
            raise ValueError(f"MPCConfig.solver_options['max_iter'] = {max_iter!r}: an integer in [1, 10000000]")
        if (isinstance(tol_primal, bool) or not isinstance(tol_primal, (int, float, np.floating))
                or not 0 < tol_primal <= 1e-3):
            raise ValueError(f"MPCConfig.solver_options['tol_primal'] = {tol_primal!r}: in (0, 1e-3] (scaled rows)")
        from controller.native import load

        self._lib = load()
        self.max_iter, self.tol_primal, self.hard_first = int(max_iter), float(tol_primal), int(hard_first)

    def setup(self, qp: QPData) -> None:
        """The least-distance form and the C workspace (the constant bounds written once)."""
        self.qp = qp
        self.form = form = LeastDistanceForm.of(qp)
        nz, nrows = qp.H.shape[0], form.M.shape[0]
        self._M, self._Rinv = np.ascontiguousarray(form.M), np.ascontiguousarray(form.Rinv)
        self._Mt = np.ascontiguousarray(form.M.T)                 # the row scan sweeps columns
        self._has_lo, self._has_hi = form.has_lo.astype(np.uint8), form.has_hi.astype(np.uint8)
        # the scan over Mt reads an absent side as an infinite bound (qp.h)
        self._c_lo, self._c_hi = np.where(form.has_lo, form.c_lo, -np.inf), np.where(form.has_hi, form.c_hi, np.inf)
        self._f, self._lo, self._hi = np.zeros(nz), self._c_lo.copy(), self._c_hi.copy()
        self._info = np.zeros(4)
        self._z, self._fx = np.zeros(nz), np.zeros(nz)
        super().bind_command(np.zeros((0, nz)), np.zeros(0), qp.n_slack)   # until MPC gives its map
        self._u = np.zeros(0)
        lib = self._lib
        q = lib.native_new(nz, nrows, self.max_iter, self.tol_primal, *map(_addr, (
            self._M, self._Mt, self._Rinv, self._has_lo, self._has_hi, self._f, self._lo, self._hi, self._info)))
        if not q:
            raise MemoryError(f"solver = 'native': no memory for a workspace of {nz} variables and {nrows} rows")
        self._q = q
        weakref.finalize(self, lib.native_free, q)
        self._step, self._fx_addr = lib.native_step, _addr(self._fx)
        self._w_obj, self._w_addr = None, 0
        self._bound, self._dirty = False, False
        self._row_buffers(qp)
        hard = self._hard_qp(qp)
        self._hard = None
        if hard is not None:
            self._hard = NativeSolver(self.max_iter, self.tol_primal, hard_first=0)
            self._hard.setup(hard)
            self._step2 = lib.native_step_hard_first

    def _hard_qp(self, qp: QPData) -> QPData | None:
        """The QP without its slacks (the last n_slack - kept_slacks variables: soft-only outputs keep
        theirs), when hard_first asks for it. Without the slacks an angle's upper row and its
        (negated-slack) lower row are the same row: they become one two-sided row, so every
        iteration scans fewer rows. `_src_up` / `_src_lo`: the row of qp.A behind each twin row's
        upper / lower side."""
        n, ns = qp.H.shape[0], qp.n_slack - qp.kept_slacks
        self._src_up = self._src_lo = None
        if not ns or np.any(qp.H[:n - ns, n - ns:]):
            return None
        nh = n - ns
        half = qp.angle_rows.stop // 2
        A, G = qp.A[:, :nh], qp.G
        pair = np.zeros(half, dtype=bool)
        if half > 0 and qp.angle_rows.start == 0:
            pair = (np.all(A[:half] == A[half:2 * half], axis=1) & np.all(G[:half] == G[half:2 * half], axis=1)
                    & np.isinf(qp.c_lo[:half]) & np.isinf(qp.c_hi[half:2 * half]))
        auto = n > HARD_FIRST_MIN_VARIABLES or bool(pair.any())
        if not (self.hard_first == 1 or (self.hard_first == -1 and auto)):
            return None
        merged = np.flatnonzero(pair)
        single = np.setdiff1d(np.arange(2 * half), np.r_[merged, merged + half])   # rows without a twin
        rest = np.arange(2 * half, A.shape[0])
        self._src_up = np.r_[merged, single, rest].astype(int)
        self._src_lo = np.r_[merged + half, single, rest].astype(int)
        return dataclasses.replace(
            qp, H=np.ascontiguousarray(qp.H[:nh, :nh]), Fd=qp.Fd[:nh], f_c=qp.f_c[:nh],
            A=np.ascontiguousarray(A[self._src_up]), G=G[self._src_up], c_lo=qp.c_lo[self._src_lo],
            c_hi=qp.c_hi[self._src_up], z_lb=qp.z_lb[:nh], z_ub=qp.z_ub[:nh], to_moves=qp.to_moves[:, :nh],
            n_slack=qp.kept_slacks, angle_rows=slice(0, merged.size + single.size), earlier=None,
            Fu=None if qp.Fu is None else qp.Fu[:nh])

    def _hard_maps(self, W_hi: np.ndarray, W_lo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The moving bounds' maps in the hard twin's rows (an angle pair's hi from its upper row,
        its lo from its lower row)."""
        d = W_hi.shape[0]                                  # the twin's moving rows are its first ones
        up, lo = self._src_up, self._src_lo
        moving = up[(up < d) & (lo < d)]
        n_t = moving.size
        return W_hi[up[:n_t]], W_lo[lo[:n_t]]

    def bind(self, W_f: np.ndarray, W_hi: np.ndarray, W_lo: np.ndarray) -> None:
        """f = W_f w, and each moving bound of the scaled rows (W_hi, W_lo row i is A's row i; a
        kept row's absent sides left out) as scale (g w + c) with g the row's state map: the
        distinct maps (an angle's upper and lower rows share theirs) are formed once per step."""
        form = self.form
        pos = np.cumsum(form.keep) - 1                    # [bound rows; A rows] -> kept row
        maps: dict[bytes, int] = {}
        uniq, move, uidx, mscale, mconst = [], [], [], [], []
        for i in range(W_hi.shape[0]):
            full = form.n_bounds + i
            if not form.keep[full]:
                if np.any(W_hi[i, :-1]) or np.any(W_lo[i, :-1]):
                    raise ValueError("solver = 'native': a constraint row without variables depends on the state")
                continue
            j = int(pos[full])
            for W, side, present in ((W_hi, 1, form.has_hi), (W_lo, -1, form.has_lo)):
                if present[j] and np.isfinite(W[i, -1]):
                    g = np.r_[W[i, :-1], 0.0]
                    k = maps.setdefault(g.tobytes(), len(uniq))
                    if k == len(uniq):
                        uniq.append(g)
                    move.append(j if side > 0 else -1 - j)
                    uidx.append(k)
                    mscale.append(form.scale[j])
                    mconst.append(form.scale[j] * W[i, -1])
        self._rows = np.vstack([np.asarray(W_f, float), *uniq])
        self._nuniq = len(uniq)
        self._move, self._uidx = np.array(move, dtype=np.intc), np.array(uidx, dtype=np.intc)
        self._mscale, self._mconst = np.array(mscale, dtype=float), np.array(mconst, dtype=float)
        self._nw = W_f.shape[1]
        self._bind_c()
        if self._hard is not None:
            self._hard.bind(W_f[:self._hard.qp.H.shape[0]], *self._hard_maps(W_hi, W_lo))

    def bind_guard(self, room: np.ndarray | None) -> None:
        """The guard rows join W: the C step checks them before it solves."""
        super().bind_guard(room)
        if self._bound:
            self._bind_c()
        if self._hard is not None:
            self._hard.bind_guard(room)

    def bind_command(self, first: np.ndarray, u_eq: np.ndarray, n_slack: int) -> None:
        super().bind_command(first, u_eq, n_slack)
        self._u = np.zeros(self._first.shape[0])
        if self._bound:
            self._bind_c()
        if self._hard is not None:
            self._hard.bind_command(np.asarray(first)[:, :self._hard.qp.H.shape[0]], u_eq, 0)

    def _bind_c(self) -> None:
        guard = np.zeros((0, self._nw)) if self._guard is None else self._guard
        self._Wt = np.ascontiguousarray(np.vstack([self._rows, guard]).T)   # column-major for the C side
        if self._lib.native_bind(self._q, self._nw, self._move.size, self._nuniq, guard.shape[0], _addr(self._Wt),
                                 *map(_addr, (self._move, self._uidx, self._mscale, self._mconst)),
                                 self._first.shape[0], _addr(self._first), _addr(self._u_eq), self.qp.n_slack,
                                 _addr(self._z), _addr(self._u)):
            raise MemoryError("solver = 'native': no memory for the step's vectors")
        self._bound = True

    def command_w(self, w: np.ndarray, f_extra: np.ndarray | None = None) -> QPResult:
        if w is not self._w_obj:                          # MPC.step passes the same buffer every step
            if w.dtype != np.float64 or not w.flags.c_contiguous or w.shape != (self._nw,):
                raise ValueError(f"solver 'native': w must be a contiguous float64 array of {self._nw} entries")
            self._w_obj, self._w_addr = w, _addr(w)
        if self._dirty:                                   # a generic solve() wrote the constant rows' bounds
            self._lo[:], self._hi[:] = self._c_lo, self._c_hi
            self._dirty = False
        fx = None
        if f_extra is not None:
            self._fx[:] = f_extra
            fx = self._fx_addr
        t0 = time.perf_counter()
        if self._hard is None:
            st = self._step(self._q, self._w_addr, fx)
        else:
            st = self._step2(self._hard._q, self._q, self._w_addr, fx)
        dt = time.perf_counter() - t0
        it, obj, slack, _ = self._info.tolist()
        if st == 1:
            return QPResult(self._z, True, "optimal", int(it), obj, dt, self._u.copy(), slack)
        if st == _OUTSIDE:
            return None
        return QPResult(None, False, _STATUS.get(st, f"status {st}"), int(it), math.nan, dt)

    def solve_w(self, w: np.ndarray, f_extra: np.ndarray | None = None) -> QPResult:
        res = self.command_w(w, f_extra)
        if res is None:
            raise ValueError("solver 'native': w lies outside the range its QP's rows were reduced for (bind_guard)")
        if res.z is not None:
            res.z = res.z.copy()
        return res

    def solve(self, f: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> QPResult:
        """The QP with linear term f and row bounds lo <= A z <= hi (the simple bounds the QP's;
        a side is present where the QP's own is finite)."""
        qp = self.qp
        self._f[:] = f
        self.form.scaled(np.concatenate([qp.z_lb, lo]), np.concatenate([qp.z_ub, hi]), self._lo, self._hi)
        self._lo[~self.form.has_lo], self._hi[~self.form.has_hi] = -np.inf, np.inf
        self._dirty = self._bound
        z = np.zeros(qp.H.shape[0])
        t0 = time.perf_counter()
        st = self._lib.native_solve(self._q, _addr(z))
        dt = time.perf_counter() - t0
        it, obj, _, _ = self._info.tolist()
        self._info[3] = 0.0
        if st == 1:
            return QPResult(z, True, "optimal", int(it), obj, dt)
        return QPResult(None, False, _STATUS.get(st, f"status {st}"), int(it), math.nan, dt)

    def reset(self) -> None:
        self._lib.native_reset(self._q)
        if self._hard is not None:
            self._hard.reset()

    def active_set(self) -> tuple[np.ndarray, np.ndarray]:
        """The last optimal solve's active rows as indices into [z; A z] and their sides (+1 upper,
        -1 lower), for certificates (KKT on that set)."""
        if self._info[3] == 1.0:                          # the hard twin solved it: its rows in this QP's indices
            rows, sides = self._hard.active_set()
            nh = self._hard.qp.H.shape[0]
            a = np.maximum(rows - nh, 0)                  # row of the twin's A, then of this QP's
            a = np.where(sides > 0, self._src_up[a], self._src_lo[a])
            nz = self.qp.H.shape[0]                        # and the dropped slacks at their lower bound 0
            slacks = np.arange(nh, nz)
            return (np.r_[np.where(rows < nh, rows, a + nz), slacks],
                    np.r_[sides, -np.ones(slacks.size, dtype=int)])
        nz = self.qp.H.shape[0]
        rows, sides = np.zeros(nz, dtype=np.intc), np.zeros(nz, dtype=np.intc)
        n = self._lib.native_active_set(self._q, _addr(rows), _addr(sides))
        return self.form.src[rows[:n]], sides[:n].astype(int)
