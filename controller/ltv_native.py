"""The compiled linearisation of prediction = "ltv": CasADi generates C for the discrete model and
its Jacobians (controller.ltv_model.rk4_functions) into the cache, where it is compiled with
ctrl_src/ltv.c into one library (QUADMPC_CACHE, keyed by the generator's and ltv.c's sources, the
CasADi version and the sub-steps: the generated code is never committed, and its parameters are
inputs, so one library serves every vehicle). Built on first use under a lock, then renamed into
place atomically, like controller.native's libraries."""
from __future__ import annotations

import ctypes
import fcntl
import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from controller.native import CFLAGS, NativeUnavailable, cache_dir, compiler, source_dir

GENERATED_CFLAGS = ("-std=c99", "-O2", "-fPIC", "-w")   # the generator's code: its unused temporaries are not ours
USER = 'prediction = "ltv" (compiled linearisation)'
_libs: dict[Path, ctypes.CDLL] = {}


def library_path(substeps: int) -> Path:
    import casadi

    h = hashlib.sha256(" ".join((*CFLAGS, *GENERATED_CFLAGS, casadi.__version__, str(substeps))).encode())
    for f in (source_dir() / "ltv.c", Path(__file__).with_name("ltv_model.py")):
        h.update(f.read_bytes())
    return cache_dir() / f"libquadmpc_ltv-{h.hexdigest()[:16]}.so"


def _run(cmd: list[str]) -> None:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as exc:
        raise NativeUnavailable(f"{USER}: the C compiler cannot run ({exc}): install gcc or set CC") from None
    if proc.returncode != 0:
        raise NativeUnavailable(f"{USER}: compiling its library failed:\n{' '.join(cmd)}\n{proc.stderr}")


def _build(out: Path, substeps: int) -> None:
    from controller.ltv_model import rk4_functions

    cc = compiler()
    if not cc:
        raise NativeUnavailable(f"{USER} needs a C compiler to build its library on first use: install gcc "
                                "(Debian/Ubuntu: apt-get install gcc) or set CC")
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=out.name + ".") as tmp:
        _, FJ = rk4_functions(substeps)
        gen = "ltv_gen.c"
        cwd = os.getcwd()
        try:                                   # CasADi writes into the working directory
            os.chdir(tmp)
            FJ.generate(gen, {"with_header": False, "casadi_int": "long long"})
        finally:
            os.chdir(cwd)
        obj = str(Path(tmp) / "ltv_gen.o")
        _run([cc, *GENERATED_CFLAGS, "-c", str(Path(tmp) / gen), "-o", obj])
        part = str(Path(tmp) / "lib.so")
        _run([cc, *CFLAGS, str(source_dir() / "ltv.c"), obj, "-o", part, "-lm"])
        os.replace(part, out)


def load(substeps: int) -> ctypes.CDLL:
    """The library for `substeps` RK4 sub-steps, built on first use (NativeUnavailable says why not)."""
    path = library_path(substeps).absolute()
    lib = _libs.get(path)
    if lib is not None:
        return lib
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.is_file():
            with open(path.with_name(path.name + ".lock"), "a") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                try:
                    if not path.is_file():
                        _build(path, substeps)
                finally:
                    fcntl.flock(lock, fcntl.LOCK_UN)
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        raise NativeUnavailable(f"{USER}: cannot build or load its library in the cache {path.parent} "
                                f"({exc.strerror or exc}): set QUADMPC_CACHE to a writable directory") from None
    p, i, dbl = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    lib.ltv_work_ok.restype = i
    lib.ltv_linearise.restype = i
    lib.ltv_linearise.argtypes = [i, p, p, p, p, dbl, p, p, p]
    lib.ltv_propagate.restype = None
    lib.ltv_propagate.argtypes = [i, i, p, p, p, p, p, p]
    lib.ltv_propagate_full.restype = None
    lib.ltv_propagate_full.argtypes = [i, p, p, p, p, p, p]
    lib.ltv_condense_full.restype = None
    lib.ltv_condense_full.argtypes = [i, p, p, p, p, p, p, p, p, p]
    if not lib.ltv_work_ok():
        raise NativeUnavailable(f"{USER}: the generated function needs larger work vectors than ctrl_src/ltv.c has")
    _libs[path] = lib
    return lib


def _a(x: np.ndarray) -> int:
    return x.ctypes.data


class CompiledLinearisation:
    """`linearise` and `propagate` of one horizon in C, on preallocated buffers."""

    def __init__(self, N: int, p: np.ndarray, tau_s: float, substeps: int, n_columns: int | None):
        """n_columns: the parametrized MPC's sensitivity columns (1 + n_p); None: the full MPC's."""
        self.lib = load(substeps)
        self.N, self.p, self.tau = N, np.ascontiguousarray(p, dtype=float), float(tau_s)
        self.Fx = np.zeros((N, 12))
        self.A = np.zeros((N, 12, 12))
        self.B = np.zeros((N, 12, 4))
        self.nc = 1 + 4 * N if n_columns is None else n_columns
        self.G = np.zeros((N, 12, self.nc))
        self._X, self._U, self._d = np.zeros((N, 12)), np.zeros((N, 4)), np.zeros(6)
        self._E = np.zeros((N, 4, self.nc))
        self._du, self._g0, self._c = np.zeros((N, 4)), np.zeros(12), np.zeros((N, 12))

    def linearise(self, X: np.ndarray, U: np.ndarray, d: np.ndarray) -> int:
        """Fx_i = F(X_i, U_i, d), A_i, B_i at the N points; 0, or 1 + the first non-finite point."""
        self._X[:], self._U[:], self._d[:] = X, U, d
        return self.lib.ltv_linearise(self.N, _a(self._X), _a(self._U), _a(self._d), _a(self.p), self.tau,
                                      _a(self.Fx), _a(self.A), _a(self.B))

    def propagate(self, E: np.ndarray, g0: np.ndarray, c: np.ndarray) -> np.ndarray:
        """G (N, 12, nc) for the input columns E (N, 4, nc); column 0 from g0 with the defects c."""
        self._E[:], self._g0[:], self._c[:] = E, g0, c
        self.lib.ltv_propagate(self.N, self.nc, _a(self.A), _a(self.B), _a(self._E), _a(self._g0), _a(self._c),
                               _a(self.G))
        return self.G

    def propagate_full(self, du: np.ndarray, g0: np.ndarray, c: np.ndarray) -> np.ndarray:
        """G (N, 12, 1 + 4 N): column 0 the affine response (du (N, 4), g0, c), then each move's."""
        self._du[:], self._g0[:], self._c[:] = du, g0, c
        self.lib.ltv_propagate_full(self.N, _a(self.A), _a(self.B), _a(self._du), _a(self._g0), _a(self._c),
                                    _a(self.G))
        return self.G

    def condense_full(self, W: np.ndarray, P: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Half the full MPC's tracking Hessian (4N x 4N) and gradient (4N) from the last
        `propagate_full`: stage weight W, terminal weight P (12 x 12), gradient weights q (N, 12)."""
        if not hasattr(self, "_H"):
            n = 4 * self.N
            self._H, self._f, self._work = np.zeros((n, n)), np.zeros(n), np.zeros(2 * 144 + 12)
            self._W, self._P, self._q = np.zeros((12, 12)), np.zeros((12, 12)), np.zeros((self.N, 12))
        self._W[:], self._P[:], self._q[:] = W, P, q
        self.lib.ltv_condense_full(self.N, _a(self.A), _a(self.B), _a(self.G), _a(self._W), _a(self._P), _a(self._q),
                                   _a(self._H), _a(self._f), _a(self._work))
        return self._H, self._f
