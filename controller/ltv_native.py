"""The compiled side of prediction = "ltv": one C library from ctrl_src/ (ltv_model.c: RK4 of eq. 1
and its directional derivatives carried through the stages, hand-written; ltv.c: the Jacobians
along a trajectory, the full MPC's sensitivities and condensed cost; ltv_step.c: the parametrized
MPC's whole real-time iteration, solved by qp.c's dual active-set QP). Built on first use into the
cache like the other controller libraries (controller.native: keyed by the sources' hash, carrying
its key, checked as a whole ELF file before it is loaded and rebuilt when it is not)."""

from __future__ import annotations

import ctypes
import re

import numpy as np

from controller.ltv_model import PARAMETERS

SOURCES = ("ltv_model.c", "ltv.c", "ltv_step.c", "ltv_qp.c", "qp.c")
HEADERS = ("ltv_model.h", "ltv_step.h", "ltv_qp.h", "qp.h")
USER = 'prediction = "ltv" (its compiled model and step)'
_lib: ctypes.CDLL | None = None


def c_parameter_order() -> list[str]:
    """The parameter vector's order as ctrl_src/ltv_model.h reads it (its enum LTV_M, LTV_L, ...),
    spelled as PARAMETERS' names are, lower case without underscores."""
    from controller.native import source_dir

    text = (source_dir() / "ltv_model.h").read_text()
    body = re.search(r"enum\s*\{([^}]*)\}", text).group(1)
    return [n.strip()[4:].lower() for n in body.split(",") if n.strip() and n.strip() != "LTV_NP"]


def check_parameter_order() -> None:
    """RuntimeError when the C header's order is not controller.ltv_model.PARAMETERS' (a field
    added to QuadrotorParameters without the C side)."""
    ours = [n.lower().replace("_", "") for n in PARAMETERS]
    if c_parameter_order() != ours:
        raise RuntimeError(
            f"ctrl_src/ltv_model.h reads the parameters as {c_parameter_order()}, "
            f"controller.ltv_model.PARAMETERS gives {ours}"
        )


def library_path():
    """The library in the cache, built on first use (NativeUnavailable says why not)."""
    from controller.native import ensure_library

    return ensure_library("ltv", SOURCES, HEADERS, user=USER, other="")


def library() -> ctypes.CDLL:
    """The loaded library with its functions' types (once per process)."""
    global _lib
    if _lib is None:
        from controller.native import open_library

        check_parameter_order()
        lib = open_library("ltv", SOURCES, HEADERS, user=USER, other="")
        p, i, dbl = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
        for name, res, args in (
            ("ltv_linearise", i, [i, p, p, p, p, dbl, i, p, p, p]),
            ("ltv_propagate", None, [i, i, p, p, p, p, p, p]),
            ("ltv_propagate_full", None, [i, p, p, p, p, p, p]),
            ("ltv_condense_full", None, [i, p, p, p, p, p, p, p, p, p]),
            ("ltv_step_new", p, [p, p, dbl, i, p, p, p, p, p]),
            ("ltv_step_free", None, [p]),
            ("ltv_step_reset", None, [p]),
            ("ltv_step_bind", None, [p] * 12),
            ("ltv_step_run", i, [p, i]),
        ):
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = res, args
        _lib = lib
    return _lib


def _a(x: np.ndarray) -> int:
    return x.ctypes.data


class CompiledLinearisation:
    """`linearise` and `propagate` of one horizon in C, on preallocated buffers."""

    def __init__(self, N: int, p: np.ndarray, tau_s: float, substeps: int, n_columns: int | None):
        """n_columns: the parametrized MPC's sensitivity columns (1 + n_p); None: the full MPC's."""
        self.lib = library()
        self.N, self.p, self.tau, self.substeps = N, np.ascontiguousarray(p, dtype=float), float(tau_s), int(substeps)
        self.Fx = np.zeros((N, 12))
        self.A = np.zeros((N, 12, 12))
        self.B = np.zeros((N, 12, 4))
        self.nc = 1 + 4 * N if n_columns is None else n_columns
        self.G = np.zeros((N, 12, self.nc))
        self._X, self._U, self._d = np.zeros((N, 12)), np.zeros((N, 4)), np.zeros(6)
        self._E = np.zeros((N, 4, self.nc))
        self._du, self._g0, self._c = np.zeros((N, 4)), np.zeros(12), np.zeros((N, 12))
        self._addr = tuple(map(_a, (self._X, self._U, self._d, self.p, self.Fx, self.A, self.B)))

    def linearise(self, X: np.ndarray, U: np.ndarray, d: np.ndarray, jacobians: bool = True) -> int:
        """Fx_i = F(X_i, U_i, d) and (jacobians) A_i, B_i at the N points; 0, or 1 + the first
        non-finite point."""
        self._X[:], self._U[:], self._d[:] = X, U, d
        X_, U_, d_, p_, F_, A_, B_ = self._addr
        return self.lib.ltv_linearise(
            self.N, X_, U_, d_, p_, self.tau, self.substeps, F_, A_ if jacobians else None, B_ if jacobians else None
        )

    def propagate(self, E: np.ndarray, g0: np.ndarray, c: np.ndarray) -> np.ndarray:
        """G (N, 12, nc) for the input columns E (N, 4, nc); column 0 from g0 with the defects c."""
        self._E[:], self._g0[:], self._c[:] = E, g0, c
        self.lib.ltv_propagate(
            self.N, self.nc, _a(self.A), _a(self.B), _a(self._E), _a(self._g0), _a(self._c), _a(self.G)
        )
        return self.G

    def propagate_full(self, du: np.ndarray, g0: np.ndarray, c: np.ndarray) -> np.ndarray:
        """G (N, 12, 1 + 4 N): column 0 the affine response (du (N, 4), g0, c), then each move's."""
        self._du[:], self._g0[:], self._c[:] = du, g0, c
        self.lib.ltv_propagate_full(self.N, _a(self.A), _a(self.B), _a(self._du), _a(self._g0), _a(self._c), _a(self.G))
        return self.G

    def condense_full(self, W: np.ndarray, P: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Half the full MPC's tracking Hessian (4N x 4N) and gradient (4N) from the last
        `propagate_full`: stage weight W, terminal weight P (12 x 12), gradient weights q (N, 12)."""
        if not hasattr(self, "_H"):
            n = 4 * self.N
            self._H, self._f, self._work = np.zeros((n, n)), np.zeros(n), np.zeros(2 * 144 + 12)
            self._W, self._P, self._q = np.zeros((12, 12)), np.zeros((12, 12)), np.zeros((self.N, 12))
        self._W[:], self._P[:], self._q[:] = W, P, q
        self.lib.ltv_condense_full(
            self.N,
            _a(self.A),
            _a(self.B),
            _a(self.G),
            _a(self._W),
            _a(self._P),
            _a(self._q),
            _a(self._H),
            _a(self._f),
            _a(self._work),
        )
        return self._H, self._f
