"""The one small interface every QP back-end implements."""
from __future__ import annotations

import contextlib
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


class QPSolver:
    """Set up once with the constant H, A and variable bounds; solve per step with new f, lo, hi.

    After `setup`, `lo` and `hi` are the solver's own buffers of the row bounds (finite, the
    infinite sides as +-BIG): the MPC writes B_ineq(k) into them and passes them back to
    `solve`, so no copy is made on the way into the solver."""

    name = "base"
    lo: np.ndarray
    hi: np.ndarray

    def setup(self, qp: QPData) -> None:
        raise NotImplementedError

    def _row_buffers(self, qp: QPData) -> None:
        self.lo, self.hi = finite(qp.c_lo), finite(qp.c_hi)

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
