"""The controller's C libraries from ctrl_src/ (the controller FMU's own code) compiled at first
use into the cache (QUADMPC_CACHE, else ~/.cache/quadmpc), keyed by the sources' hash; parallel
processes are safe (a lock, a temporary file, an atomic rename). Each build carries its key as
the string `quadmpc_library_key`: a cached file that is not the build of the installed sources
(truncated, another library copied over it) is rebuilt instead of loaded. Here the QP back-end
solver = "native" (qp.c + native.c); controller.loop_native builds the estimator loop (loop.c)."""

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


CACHE_VARIABLE = "QUADMPC_CACHE"
STAMP = "quadmpc_library_key"  # the string in every library built here: its file name's key


class CacheError(RuntimeError):
    """The cache directory cannot be created or written: the message names QUADMPC_CACHE and the fix."""


def cache_dir() -> Path:
    """The build cache of the FMUs, the controller's libraries and the linearisations: the
    directory QUADMPC_CACHE names (made absolute), else, when it is unset or empty (as
    XDG_CACHE_HOME is read), ~/.cache/quadmpc. cosim.fmu.cache_dir is this one."""
    value = os.environ.get(CACHE_VARIABLE, "")
    if value:
        return Path(value).expanduser().absolute()
    try:
        return Path.home() / ".cache" / "quadmpc"
    except RuntimeError:  # no HOME and no user database entry
        raise CacheError(
            f"no home directory for the default cache ~/.cache/quadmpc: set {CACHE_VARIABLE} to a writable directory"
        ) from None


def cache_problem(exc: OSError) -> CacheError:
    """A CacheError for `exc`, met while creating or writing the cache: names QUADMPC_CACHE and the fix."""
    d = cache_dir()
    value = os.environ.get(CACHE_VARIABLE, "")
    where = f"{CACHE_VARIABLE}={value}" if value else f"the cache {d} ({CACHE_VARIABLE} unset)"
    what = (
        "is a file, not a directory"
        if d.is_file()
        else f"cannot be {'written' if d.is_dir() else 'created'} ({exc.strerror or exc})"
    )
    return CacheError(f"{where}: {what}; set {CACHE_VARIABLE} to a writable directory")


def usable_cache() -> Path:
    """The cache directory, created if need be and checked to be writable: CacheError otherwise."""
    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        if not os.access(d, os.W_OK | os.X_OK):
            raise PermissionError(13, "Permission denied", str(d))
    except OSError as exc:
        raise cache_problem(exc) from None
    return d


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
        raise NativeUnavailable(
            f"{user} needs a C compiler to build its library on first use: "
            f"install gcc (Debian/Ubuntu: apt-get install gcc) or set CC{other}"
        )
    src = source_dir()
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".part", dir=out.parent)
    os.close(fd)
    stamp = tmp[: -len(".part")] + ".key.c"
    try:
        with open(stamp, "w") as f:  # the library's key, checked by every process that loads it
            f.write(f'const char {STAMP}[] = "{out.stem}";\n')
        cmd = [cc, *CFLAGS, "-I", str(src), *(str(src / f) for f in sources), stamp, "-o", tmp, "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as exc:
            raise NativeUnavailable(
                f"{user}: the C compiler {cc!r} cannot run ({exc}): install gcc or set CC to a working compiler{other}"
            ) from None
        if proc.returncode != 0:
            raise NativeUnavailable(f"{user}: compiling its library failed:\n{' '.join(cmd)}\n{proc.stderr}")
        os.chmod(tmp, 0o755)
        os.replace(tmp, out)
    finally:
        for f in (tmp, stamp):
            if os.path.exists(f):
                os.unlink(f)


def ensure_library(
    name: str = "native",
    sources: tuple[str, ...] = SOURCES,
    headers: tuple[str, ...] = HEADERS,
    user: str = 'solver = "native"',
    other: str = ', or choose solver = "daqp"',
) -> Path:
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
        raise NativeUnavailable(f"{user}: cannot write its library into the cache: {cache_problem(exc)}") from None
    return path


def _intact(path: Path) -> bool:
    """The file is a whole shared library of this machine holding this build's key: checked
    before the loader maps it (a cut-off library crashes the process there, a foreign one has
    other symbols)."""
    from controller import elf

    try:
        data = path.read_bytes()
    except OSError:
        return False
    return path.stem.encode() in data and elf.problem(data) is None


def _load(path: Path) -> tuple[ctypes.CDLL | None, str]:
    """The library at `path` if it loads and is the build of the installed sources, else (None, why)."""
    if not _intact(path):
        return None, "not a build of the installed sources (truncated or another file)"
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        return None, str(exc)
    want = path.stem.encode()
    try:  # a char array (not a pointer): read as many bytes as the key has, and its terminator
        key = (ctypes.c_char * (len(want) + 1)).in_dll(lib, STAMP).value
    except ValueError:
        key = None
    if key != want:
        import _ctypes

        _ctypes.dlclose(lib._handle)  # unmapped, so that the rebuilt file is loaded, not this one again
        return None, f"its {STAMP} is {key!r}, not {path.stem!r}"
    return lib, ""


def open_library(
    name: str = "native",
    sources: tuple[str, ...] = SOURCES,
    headers: tuple[str, ...] = HEADERS,
    user: str = 'solver = "native"',
    other: str = ', or choose solver = "daqp"',
) -> ctypes.CDLL:
    """`ensure_library`'s library loaded; a cached file the loader refuses (truncated or corrupt) is
    removed and built once more, so a damaged cache heals instead of failing every run."""
    path = ensure_library(name, sources, headers, user, other).absolute()  # a bare name would be searched for
    lib, first = _load(path)
    if lib is not None:
        return lib
    try:
        with open(path.with_name(path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                if not _intact(path):  # another process may have rebuilt it meanwhile
                    path.unlink(missing_ok=True)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
    except OSError as exc:
        raise NativeUnavailable(
            f"{user}: the cached library {path} cannot be loaded ({first}) nor removed "
            f"({exc.strerror or exc}): delete it or set QUADMPC_CACHE to another directory"
        ) from None
    path = ensure_library(name, sources, headers, user, other).absolute()
    lib, why = _load(path)
    if lib is None:
        raise NativeUnavailable(f"{user}: its freshly built library {path} cannot be loaded ({why}){other}")
    return lib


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
