"""The loop around the MPC in C (ctrl_src/loop.c, the controller FMU's own code) through ctypes:
the Kalman filter update and the offset-free wrapper's yaw frame, input target and virtual
input cost ~1 us a call here instead of ~8 us of Python on a few dozen floats.

Each user packs its sizes, matrices and buffers once into the C struct (`KalmanStep`,
`LoopStep`); a step is then a copy into an input buffer and one foreign call on fixed addresses."""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

SOURCES = ("loop.c",)
HEADERS = ("loop.h",)
_lib = None


def library_path() -> Path:
    """The compiled loop library in the cache, built on first use (controller.native: keyed by the
    sources' hash, safe when several processes build it at once)."""
    from controller.native import ensure_library

    return ensure_library("loop", SOURCES, HEADERS, user="the estimator and offset-free loop", other="")


def library() -> ctypes.CDLL:
    """The loaded library (once per process)."""
    global _lib
    if _lib is None:
        from controller.native import open_library

        lib = open_library("loop", SOURCES, HEADERS, user="the estimator and offset-free loop", other="")
        for name, n_args in (("kf_update", 5), ("loop_pre", 6), ("loop_post", 6)):
            fn = getattr(lib, name)
            fn.restype = None
            fn.argtypes = (
                [ctypes.c_void_p] * n_args
                if name != "loop_post"
                else [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
            )
        _lib = lib
    return _lib


def _c(a: np.ndarray, dtype=np.float64) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=dtype)


class _KalmanData(ctypes.Structure):
    _fields_ = [
        ("n_a", ctypes.c_int),
        ("n_y", ctypes.c_int),
        ("n_u", ctypes.c_int),
        ("n_pairs", ctypes.c_int),
        ("pairs", ctypes.c_void_p),
        ("yaw_index", ctypes.c_int),
        ("W", ctypes.c_void_p),
        ("x_eq", ctypes.c_void_p),
        ("y_eq", ctypes.c_void_p),
        ("u_eq", ctypes.c_void_p),
        ("omega_h", ctypes.c_double),
    ]


class _LoopData(ctypes.Structure):
    _fields_ = [
        ("n", ctypes.c_int),
        ("n_u", ctypes.c_int),
        ("n_ref", ctypes.c_int),
        ("yaw", ctypes.c_int),
        ("n_pairs", ctypes.c_int),
        ("pairs", ctypes.c_void_p),
        ("n_d", ctypes.c_int),
        ("Md", ctypes.c_void_p),
        ("t_lo", ctypes.c_void_p),
        ("t_hi", ctypes.c_void_p),
        ("scaled_from", ctypes.c_int),
        ("omega_h", ctypes.c_double),
        ("u_min", ctypes.c_double),
        ("u_max", ctypes.c_double),
    ]


LOOP_MAX = 64  # loop.c's buffer size


def _check_pairs(who: str, pairs: np.ndarray, n: int) -> None:
    """The (x, y) index pairs the C side turns: whole pairs of indices into a vector of n."""
    if pairs.size % 2 or np.any(pairs < 0) or np.any(pairs >= n):
        raise ValueError(f"{who}: pairs {pairs.tolist()} must be (x, y) index pairs into the {n} states")


class KalmanStep:
    """kf_update on fixed buffers: `y`, `u` are written by the caller, `s` is the filter's state
    (deviations, inertial frame), `x` the absolute estimate after `__call__`."""

    def __init__(self, W, x_eq, u_eq, n_y: int, pairs, yaw_index: int, omega_h: float | None):
        self.W, self.x_eq, self.u_eq = _c(W), _c(x_eq), _c(u_eq)
        n_a, n_u = self.x_eq.size, self.u_eq.size
        if self.W.shape != (n_a, n_a + n_u + n_y) or max(n_a, n_y, n_u) > LOOP_MAX:
            raise ValueError(
                f"KalmanStep: W has shape {self.W.shape}, expected ({n_a}, {n_a + n_u + n_y}) "
                f"with sizes up to {LOOP_MAX}"
            )
        self.pairs = _c(np.asarray(pairs, dtype=np.intc).ravel(), np.intc)
        _check_pairs("KalmanStep", self.pairs, n_a)
        if not (n_y <= n_a and -1 <= yaw_index < n_y and np.all((self.pairs[1::2] >= n_y) | (self.pairs[::2] < n_y))):
            raise ValueError(
                f"KalmanStep: n_y = {n_y} measured states must lead the {n_a} estimated ones, "
                f"yaw_index = {yaw_index} one of them (or -1), a pair measured in both or its second"
            )
        self.y_eq = _c(self.x_eq[:n_y])
        self.s, self.y, self.u, self.x = np.zeros(n_a), np.zeros(n_y), np.zeros(n_u), np.zeros(n_a)
        self._data = _KalmanData(
            n_a,
            n_y,
            n_u,
            self.pairs.size // 2,
            self.pairs.ctypes.data,
            yaw_index,
            self.W.ctypes.data,
            self.x_eq.ctypes.data,
            self.y_eq.ctypes.data,
            self.u_eq.ctypes.data,
            float(omega_h or 0.0),
        )
        self._fn = library().kf_update
        self._args = (
            ctypes.addressof(self._data),
            self.s.ctypes.data,
            self.y.ctypes.data,
            self.u.ctypes.data,
            self.x.ctypes.data,
        )

    def __call__(self) -> None:
        self._fn(*self._args)


class LoopStep:
    """loop_pre / loop_post on fixed buffers: the caller writes `x`, `r` (and later `v_mpc`);
    `pre()` fills `xr`, `rr`, `du_s`; `post(fallback)` fills `v`, `w`."""

    def __init__(
        self,
        n: int,
        n_u: int,
        yaw: bool,
        pairs,
        Md=None,
        t_lo=None,
        t_hi=None,
        scaled_from: int = 0,
        omega_h: float | None = None,
        u_min: float = 0.0,
        u_max: float = 0.0,
        n_ref: int = 4,
    ):
        if max(n, n_u) > LOOP_MAX:
            raise ValueError(f"LoopStep: sizes up to {LOOP_MAX}")
        self.pairs = _c(np.asarray(pairs, dtype=np.intc).ravel(), np.intc)
        _check_pairs("LoopStep", self.pairs, n)
        n_d = 0 if Md is None else int(np.shape(Md)[1])
        self.Md = _c(np.zeros((n_u, 0)) if Md is None else Md)
        self.t_lo = _c(np.zeros(n_u) if t_lo is None else t_lo)
        self.t_hi = _c(np.zeros(n_u) if t_hi is None else t_hi)
        if (
            self.Md.shape != (n_u, n_d)
            or n_d > n
            or self.t_lo.shape != (n_u,)
            or self.t_hi.shape != (n_u,)
            or scaled_from < 0
            or (yaw and (n <= 10 or n_ref < 4))
        ):
            raise ValueError(
                f"LoopStep: Md {self.Md.shape} must be ({n_u}, n_d <= {n}), t_lo / t_hi ({n_u},), "
                f"scaled_from >= 0, and the yaw frame needs psi (index 10) and 4 references"
            )
        self.x, self.r, self.xr, self.rr = np.zeros(n), np.zeros(n_ref), np.zeros(n), np.zeros(n_ref)
        self.du_s, self.v_mpc, self.v, self.w = np.zeros(n_u), np.zeros(n_u), np.zeros(n_u), np.zeros(n_u)
        self._data = _LoopData(
            n,
            n_u,
            n_ref,
            int(bool(yaw)),
            self.pairs.size // 2,
            self.pairs.ctypes.data,
            n_d,
            self.Md.ctypes.data,
            self.t_lo.ctypes.data,
            self.t_hi.ctypes.data,
            scaled_from,
            float(omega_h or 0.0),
            float(u_min),
            float(u_max),
        )
        lib = library()
        self._pre, self._post = lib.loop_pre, lib.loop_post
        d = ctypes.addressof(self._data)
        self._pre_args = (
            d,
            self.x.ctypes.data,
            self.r.ctypes.data,
            self.xr.ctypes.data,
            self.rr.ctypes.data,
            self.du_s.ctypes.data,
        )
        self._post_args = [
            (d, self.v_mpc.ctypes.data, self.du_s.ctypes.data, fb, self.v.ctypes.data, self.w.ctypes.data)
            for fb in (0, 1)
        ]

    def pre(self) -> None:
        self._pre(*self._pre_args)

    def post(self, fallback: bool) -> None:
        self._post(*self._post_args[1 if fallback else 0])
