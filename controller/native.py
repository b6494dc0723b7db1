"""The controller's C libraries from ctrl_src/ (the controller FMU's own code) compiled at first
use into the cache (QUADMPC_CACHE, else ~/.cache/quadmpc), keyed by the sources' hash; parallel
processes are safe (a lock, a temporary file, an atomic rename). Here the QP back-end solver =
"native" (qp.c + native.c); controller.loop_native builds the estimator loop (loop.c) the same way."""
from __future__ import annotations

import ctypes
import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

SOURCES = ("qp.c", "native.c")
HEADERS = ("qp.h",)
CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-fPIC", "-shared")
_loaded: dict[Path, ctypes.CDLL] = {}


class NativeUnavailable(RuntimeError):
    """A C library of the controller cannot be built here (no C compiler, or the build failed):
    the message says why and what needs it."""


def source_dir() -> Path:
    import ctrl_src

    return Path(list(ctrl_src.__path__)[0])


def cache_dir() -> Path:
    """The same cache as the FMUs' (cosim.fmu.cache_dir; controller/ does not import cosim/)."""
    return Path(os.environ.get("QUADMPC_CACHE", Path.home() / ".cache" / "quadmpc"))


def compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


_keys: dict[tuple, str] = {}


def library_path(name: str = "native", sources: tuple[str, ...] = SOURCES, headers: tuple[str, ...] = HEADERS) -> Path:
    """Where the library `name` of the installed sources lives once built (the sources' hash is
    taken once per process: every MPC and every scenario check asks)."""
    key = (name, sources, headers, str(source_dir()))
    if key not in _keys:
        h = hashlib.sha256(" ".join(CFLAGS).encode())
        for f in (*sources, *headers):
            h.update(f.encode() + b"\0" + (source_dir() / f).read_bytes())
        _keys[key] = h.hexdigest()[:16]
    return cache_dir() / f"libquadmpc_{name}-{_keys[key]}.so"


def _build(out: Path, sources: tuple[str, ...], user: str, other: str) -> None:
    cc = compiler()
    if not cc:
        raise NativeUnavailable(f'{user} needs a C compiler to build its library on first use: '
                                f'install gcc (Debian/Ubuntu: apt-get install gcc) or set CC{other}')
    src = source_dir()
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".part", dir=out.parent)
    os.close(fd)
    try:
        cmd = [cc, *CFLAGS, "-I", str(src), *(str(src / f) for f in sources), "-o", tmp, "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as exc:
            raise NativeUnavailable(f'{user}: the C compiler {cc!r} cannot run ({exc}): install gcc or set CC '
                                    f'to a working compiler{other}') from None
        if proc.returncode != 0:
            raise NativeUnavailable(f'{user}: compiling its library failed:\n{" ".join(cmd)}\n{proc.stderr}')
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def ensure_library(name: str = "native", sources: tuple[str, ...] = SOURCES, headers: tuple[str, ...] = HEADERS,
                   user: str = 'solver = "native"', other: str = ', or choose solver = "daqp"') -> Path:
    """The compiled library of the installed sources, built on first use (one builder at a time);
    `user` names what needs it in the errors, `other` the way around it."""
    path = library_path(name, sources, headers)
    if path.is_file():
        return path
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path.with_name(path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                if not path.is_file():
                    _build(path, sources, user, other)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
    except OSError as exc:
        raise NativeUnavailable(f'{user}: cannot write its library into the cache {path.parent} '
                                f'({exc.strerror or exc}): set QUADMPC_CACHE to a writable directory') from None
    return path


def open_library(name: str = "native", sources: tuple[str, ...] = SOURCES, headers: tuple[str, ...] = HEADERS,
                 user: str = 'solver = "native"', other: str = ', or choose solver = "daqp"') -> ctypes.CDLL:
    """`ensure_library`'s library loaded; a cached file the loader refuses (truncated or corrupt) is
    removed and built once more, so a damaged cache heals instead of failing every run."""
    path = ensure_library(name, sources, headers, user, other).absolute()   # a bare name would be searched for
    try:
        return ctypes.CDLL(str(path))
    except OSError as exc:
        first = exc
    try:
        with open(path.with_name(path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                path.unlink(missing_ok=True)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
    except OSError as exc:
        raise NativeUnavailable(f"{user}: the cached library {path} cannot be loaded ({first}) nor removed "
                                f"({exc.strerror or exc}): delete it or set QUADMPC_CACHE to another directory") from None
    path = ensure_library(name, sources, headers, user, other).absolute()
    try:
        return ctypes.CDLL(str(path))
    except OSError as exc:
        raise NativeUnavailable(f"{user}: its freshly built library {path} cannot be loaded ({exc}){other}") from None


_said: set[str] = set()


def fall_back(what: str, exc: NativeUnavailable) -> None:
    """Say once per process that `what` runs without its C library, and why (first line)."""
    if what not in _said:
        _said.add(what)
        import warnings

        warnings.warn(f"{what} ({str(exc).splitlines()[0]})", RuntimeWarning, stacklevel=3)


def available() -> NativeUnavailable | None:
    """None when the native solver's library loads here, else why not (built on first call)."""
    try:
        load()
    except NativeUnavailable as exc:
        return exc
    return None


def load() -> ctypes.CDLL:
    """The library with its argument types declared (once per process)."""
    path = ensure_library()
    lib = _loaded.get(path)
    if lib is None:
        lib = open_library()
        p, i, d = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
        lib.native_new.restype = p
        lib.native_new.argtypes = [i, i, i, d, p, p, p, p, p, p, p, p, p]
        lib.native_bind.restype = i
        lib.native_bind.argtypes = [p, i, i, i, i, p, p, p, p, p, i, p, p, i, p, p]
        lib.native_free.restype = None
        lib.native_free.argtypes = [p]
        lib.native_reset.restype = None
        lib.native_reset.argtypes = [p]
        lib.native_solve.restype = i
        lib.native_solve.argtypes = [p, p]
        lib.native_step.restype = i
        lib.native_step.argtypes = [p, p, p]
        lib.native_step_hard_first.restype = i
        lib.native_step_hard_first.argtypes = [p, p, p, p]
        lib.native_active_set.restype = i
        lib.native_active_set.argtypes = [p, p, p]
        _loaded[path] = lib
    return lib
