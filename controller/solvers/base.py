"""The one small interface every QP back-end implements."""
from __future__ import annotations

import contextlib
import math
import os
import sys
from dataclasses import dataclass

import numpy as np

from controller.qp import QPData

BIG = 1e20  # stands for an infinite bound in back-ends that want finite numbers


@dataclass(slots=True)
class QPResult:
    z: np.ndarray | None
    ok: bool
    status: str
    iterations: int
    objective: float
    solve_time: float  # seconds spent inside the solver call
    u: np.ndarray | None = None  # from `command_w`: u(k) = u_eq + first z when z is optimal and finite
    slack: float = 0.0           # from `command_w`: the largest slack in z (0 without slacks)


class QPSolver:
    """Set up once with the constant H, A and variable bounds; solve per step with new f, lo, hi.

    After `setup`, `lo` and `hi` are the solver's own buffers of the row bounds (finite, the
    infinite sides as +-BIG): the MPC writes B_ineq(k) into them and passes them back to
    `solve`, so no copy is made on the way into the solver."""

    name = "base"
    lo: np.ndarray
    hi: np.ndarray
    _guard: np.ndarray | None = None

    def setup(self, qp: QPData) -> None:
        raise NotImplementedError

    def _row_buffers(self, qp: QPData) -> None:
        self.lo, self.hi = finite(qp.c_lo), finite(qp.c_hi)

    def bind(self, W_f: np.ndarray, W_hi: np.ndarray, W_lo: np.ndarray) -> None:
        """Take the linear maps from the MPC's per-step vector w to f = W_f w and to the bounds
        of the leading rows of A, hi[:d] = W_hi w, lo[:d] = W_lo w (infinite sides allowed);
        `solve_w(w)` then forms and solves the QP. Back-ends may store them in their own layout."""
        d = W_hi.shape[0]
        self._W_f, self._f_w = W_f, np.empty(W_f.shape[0])
        self._maps = []
        for W, buf in ((W_hi, self.hi), (W_lo, self.lo)):
            fin = np.flatnonzero(np.isfinite(W[:, -1]))
            if fin.size:                           # from the first finite side on (soft angle rows are one-sided)
                r0 = int(fin[0])
                Wb = np.ascontiguousarray(W[r0:])
                Wb[:, -1] = finite(Wb[:, -1])
                self._maps.append((Wb, buf[r0:d]))

    def solve_w(self, w: np.ndarray, f_extra: np.ndarray | None = None) -> QPResult:
        """Solve the QP of w (after `bind`); f_extra is added to f (a reference preview)."""
        np.dot(self._W_f, w, out=self._f_w)
        if f_extra is not None:
            self._f_w += f_extra
        for W, buf in self._maps:
            np.dot(W, w, out=buf)
        return self.solve(self._f_w, self.lo, self.hi)

    def bind_command(self, first: np.ndarray, u_eq: np.ndarray, n_slack: int) -> None:
        """Take the map z -> u(k) = u_eq + first z (eq. 25: the first move) and the number of
        slacks (the last entries of z), for `command_w`."""
        self._first = np.ascontiguousarray(first, dtype=float)
        self._u_eq = np.array(u_eq, dtype=float)
        n_z = self._first.shape[1]
        self._slack_idx = range(n_z - n_slack, n_z)

    def bind_guard(self, room: np.ndarray | None) -> None:
        """Rows whose value room @ w must be >= 0 for this QP to hold (its rows were reduced for
        that range of w); outside, `command_w` returns None and solves nothing."""
        self._guard = room

    def command_w(self, w: np.ndarray, f_extra: np.ndarray | None = None) -> QPResult | None:
        """MPC.step's solver part: `solve_w`, then (z optimal and finite) u(k) and the largest
        slack; None when w is outside the guard's range (`bind_guard`)."""
        if self._guard is not None and self._guard.dot(w).min() < 0.0:
            return None
        res = self.solve_w(w, f_extra)
        if res.ok:
            z = res.z
            if math.isfinite(z.dot(z)):              # then the command and the plan are finite too
                u = self._first @ z
                u += self._u_eq
                res.u = u
                res.slack = max(0.0, *map(z.item, self._slack_idx)) if self._slack_idx else 0.0
        return res

    def solve(self, f: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> QPResult:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget warm-start information (the next solve is cold)."""


def finite(b: np.ndarray) -> np.ndarray:
    return np.clip(b, -BIG, BIG)


def _libc_fflush() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


@contextlib.contextmanager
def quiet_stdout():
    """Silence C libraries that print to the process's stdout regardless of their options
    (qpOASES' banner, OSQP's polishing notice). Off the hot path: a few dup2 calls."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        _libc_fflush()  # what the library buffered must go to /dev/null, not after the restore
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)
