"""Build and validate the quadrotor plant FMU, and a lean fmpy slave for the master loop.

The FMU (FMI 2.0 or 3.0) is compiled from ``fmu_src/`` against the FMI headers that the installed fmpy
ships, and carries its sources so that ``fmpy compile`` can rebuild it elsewhere.
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.fmu_model import kept_cwd
from cosim.interrupts import held
from fmu_src import generate
from fmu_src.variables import DISTURBANCE_NAMES, INPUT_NAMES, STATE_NAMES  # the one table

HEADER_FILES = ("model.h",)  # hand-written; variables.h/.c and the XML are generated
MODEL_IDENTIFIER = "Quadrotor"
FMI_VERSIONS = (2, 3)
DEFAULT_FMI_VERSION = 2
CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-fPIC", "-fvisibility=hidden")


class FMUBuildError(RuntimeError):
    """The C compiler or the packaging of the FMU failed."""


class PlantError(RuntimeError):
    """An FMI call on the plant returned an error status (its log says why)."""


def source_dir() -> Path:
    """The directory holding the plant's C sources and modelDescription.xml."""
    import fmu_src  # a data package: the C sources installed with the project

    return Path(list(fmu_src.__path__)[0])


def fmi_headers_dir() -> Path:
    """FMI 2.0 and 3.0 headers shipped by the installed fmpy (fmpy/c-code)."""
    import fmpy

    d = Path(fmpy.__file__).parent / "c-code"
    if not ((d / "fmi2Functions.h").is_file() and (d / "fmi3Functions.h").is_file()):
        raise FMUBuildError(f"fmpy at {d.parent} ships no FMI 2.0 / 3.0 headers in c-code/")
    return d


def _hand_written(fmi_version: int) -> tuple[str, ...]:
    """The C files of fmu_src/ in the FMU of this version (the rest is generated)."""
    return (*(f for f in generate.sources(fmi_version) if f != "variables.c"), *HEADER_FILES)


def sources_digest(fmi_version: int = DEFAULT_FMI_VERSION) -> str:
    """Hash of the sources, the variable table, its generator and the build flags: names the
    cached FMU, so edits force a rebuild."""
    h = hashlib.sha256()
    src = source_dir()
    for name in (*_hand_written(fmi_version), "variables.py", "generate.py"):
        h.update(name.encode())
        h.update((src / name).read_bytes())
    h.update(" ".join(CFLAGS).encode())
    h.update(str(fmi_version).encode())
    return h.hexdigest()[:16]


def platform_dir(fmi_version: int = DEFAULT_FMI_VERSION) -> str:
    """binaries/ folder of this platform: 'linux64' in FMI 2.0, 'x86_64-linux' in FMI 3.0."""
    import fmpy

    return fmpy.platform if fmi_version == 2 else fmpy.platform_tuple


def build_fmu(output: str | os.PathLike, cc: str | None = None, fmi_version: int = DEFAULT_FMI_VERSION) -> Path:
    """Generate the variable files, compile the plant and write a co-simulation + model-exchange
    FMU of FMI version 2 or 3 that carries its sources."""
    if fmi_version not in FMI_VERSIONS:
        raise ValueError(f"fmi_version = {fmi_version!r}: allowed {', '.join(map(str, FMI_VERSIONS))}")
    output = Path(output)
    src = source_dir()
    cc = cc or os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise FMUBuildError("no C compiler found: install gcc or set CC")
    with tempfile.TemporaryDirectory() as tmp:
        gen = generate.write(tmp, fmi_version)
        lib = Path(tmp) / f"{MODEL_IDENTIFIER}.so"
        c_files = [gen["sources/variables.c"] if f == "variables.c" else src / f for f in generate.sources(fmi_version)]
        cmd = [
            cc,
            *CFLAGS,
            "-shared",
            "-I",
            str(Path(tmp) / "sources"),
            "-I",
            str(src),
            "-I",
            str(fmi_headers_dir()),
            *map(str, c_files),
            "-o",
            str(lib),
            "-lm",
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise FMUBuildError(f"compiling the plant failed:\n{' '.join(cmd)}\n{proc.stderr}")
        output.parent.mkdir(parents=True, exist_ok=True)
        # a name no other process uses, in the target directory (same file system), then an
        # atomic rename: a concurrent reader sees the old FMU or the new one, never half of one
        fd, partial_name = tempfile.mkstemp(prefix=f".{output.name}.", suffix=".part", dir=output.parent)
        os.close(fd)
        partial = Path(partial_name)
        try:
            with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
                for rel, path in gen.items():
                    z.write(path, rel)
                z.write(lib, f"binaries/{platform_dir(fmi_version)}/{MODEL_IDENTIFIER}.so")
                for f in _hand_written(fmi_version):
                    z.write(src / f, f"sources/{f}")
            os.chmod(partial, 0o644)
            os.replace(partial, output)
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
    return output


def build_c_host(fmu_path: str | os.PathLike, workdir: str | os.PathLike) -> tuple[Path, Path, str]:
    """Compile the small C importer of the FMU's version (cosim/host/fmu_host.c for FMI 2.0,
    fmu_host3.c for 3.0: dlopen + FMI calls, no Python) and unpack the FMU next to it.
    Returns (executable, shared library, GUID or instantiation token)."""
    from fmpy import read_model_description

    workdir = Path(workdir)
    md = read_model_description(str(fmu_path))
    version = int(md.fmiVersion.split(".")[0])
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise FMUBuildError("no C compiler found: install gcc or set CC")
    with zipfile.ZipFile(fmu_path) as z:
        z.extractall(workdir)
    exe = workdir / ("fmu_host" if version == 2 else "fmu_host3")
    src = Path(__file__).parent / "host" / f"{exe.name}.c"
    # value references come from the FMU's own sources/variables.h
    cmd = [
        cc,
        "-std=c99",
        "-D_POSIX_C_SOURCE=199309L",
        "-O2",
        "-Wall",
        "-Wextra",
        "-Werror",
        "-I",
        str(fmi_headers_dir()),
        "-I",
        str(workdir / "sources"),
        str(src),
        "-o",
        str(exe),
        "-ldl",
        "-lm",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise FMUBuildError(f"compiling the C host failed:\n{' '.join(cmd)}\n{proc.stderr}")
    so = workdir / "binaries" / platform_dir(version) / f"{MODEL_IDENTIFIER}.so"
    return exe, so, md.guid


def cache_dir() -> Path:
    """QUADMPC_CACHE, else (unset or empty) ~/.cache/quadmpc: controller.native.cache_dir, the one rule."""
    from controller.native import cache_dir as controller_cache

    return controller_cache()


def default_fmu_path(fmi_version: int = DEFAULT_FMI_VERSION) -> Path:
    """Where the FMU for the installed sources lives once built (keyed by their hash)."""
    tag = "" if fmi_version == 2 else f"fmi{fmi_version}-"
    return cache_dir() / f"{MODEL_IDENTIFIER}-{tag}{sources_digest(fmi_version)}.fmu"


def ensure_fmu(path: str | os.PathLike | None = None, fmi_version: int = DEFAULT_FMI_VERSION) -> Path:
    """The given FMU, or the cached build of the installed sources, built on first use."""
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"FMU not found: {p}")
        return p
    from controller.native import cache_problem

    p = default_fmu_path(fmi_version)
    try:  # a damaged cached FMU (truncated, emptied, overwritten) is built again in its place
        return locked_build(p, lambda q: build_fmu(q, fmi_version=fmi_version), lambda q: intact(q, fmi_version))
    except OSError as exc:
        if exc.filename is not None and not str(exc.filename).startswith(str(p.parent)):
            raise  # not the cache's (e.g. CC naming no program)
        raise cache_problem(exc) from None


def binary_problem(path: str | os.PathLike, fmi_version: int, identifier: str = MODEL_IDENTIFIER) -> str | None:
    """Why the FMU's co-simulation library for this platform cannot be loaded here (missing,
    damaged in the archive, not a whole ELF shared library of this machine: a cut-off one would
    crash the process in the loader), or None. Reading the member whole checks its CRC."""
    from controller import elf

    binary = f"binaries/{platform_dir(fmi_version)}/{identifier}.so"
    try:
        with zipfile.ZipFile(path) as z:
            if binary not in z.namelist():
                return f"it has no {binary} (no binary for this platform)"
            data = z.read(binary)
    except Exception as exc:  # whatever a damaged archive raises (BadZipFile, OSError, EOFError, zlib.error, ...)
        return f"its archive is damaged ({type(exc).__name__}: {str(exc)[:80]})"
    why = elf.problem(data)
    return f"its {binary} is {why}" if why else None


def intact(path: str | os.PathLike, fmi_version: int = DEFAULT_FMI_VERSION) -> bool:
    """A cached FMU is whole: a zip with a modelDescription of this FMI version naming Quadrotor
    and this platform's binary for this machine, both passing their CRC."""
    try:
        with zipfile.ZipFile(path) as z:
            md = z.read("modelDescription.xml")
    except Exception:  # whatever a damaged archive raises
        return False
    return (
        f'fmiVersion="{fmi_version}.0"'.encode() in md
        and f'"{MODEL_IDENTIFIER}"'.encode() in md
        and binary_problem(path, fmi_version) is None
    )


def locked_build(path: Path, build, usable) -> Path:
    """ensure_fmu's mechanism for any cached artefact: `path` when `usable(path)`, else built by
    `build(path)` (which must write it atomically, as build_fmu does) by one process at a time per
    entry: the others wait on the lock, then find the finished file. An unusable file (truncated,
    empty, foreign) is rebuilt."""
    if path.is_file() and usable(path):
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not (path.is_file() and usable(path)):
                build(path)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return path


def validate(path: str | os.PathLike, hover_seconds: float = 2.0) -> list[str]:
    """fmpy's validation of the model description plus a short hover simulation.

    Returns the problems found; an empty list means the FMU is usable."""
    from fmpy.validation import validate_fmu

    problems = [str(p) for p in validate_fmu(str(path))]
    if problems:
        return problems
    try:
        with Plant(path) as plant:
            x0 = plant.state().copy()
            hover = plant.get_real(["omega_hover"])[0]
            u = np.full(4, hover)
            for _ in range(int(round(hover_seconds / 0.05))):
                plant.step(u, 0.05)
            drift = float(np.max(np.abs(plant.state() - x0)))
            if drift > 1e-9:
                problems.append(f"hover at omega_hover drifts by {drift:.3g} in {hover_seconds} s")
    except Exception as exc:  # any failure to load or step is a problem to report
        problems.append(f"hover simulation failed: {exc}")
    return problems


@dataclass
class LogRecord:
    status: int
    category: str
    message: str


class Plant:
    """The FMU (FMI 2.0 or 3.0, read from its modelDescription) as a co-simulation slave, with
    the per-step calls made through preallocated ctypes arrays (fmpy's convenience calls cost
    about twice as much per step). Both versions behind one interface.

    Messages the FMU logs are kept in ``log``; an error status raises ``PlantError`` with
    the FMU's last message."""

    def __init__(
        self,
        path: str | os.PathLike,
        parameters: Mapping[str, float] | None = None,
        initial_state: Sequence[float] | Mapping[str, float] | None = None,
        start_time: float = 0.0,
        instance_name: str = "plant",
    ):
        from fmpy import read_model_description

        self.path = Path(path)
        self.md = read_model_description(str(self.path))
        self.fmi_version = int(self.md.fmiVersion.split(".")[0])
        if self.fmi_version not in FMI_VERSIONS:
            raise PlantError(f"{self.path}: FMI version {self.md.fmiVersion} (supported: 2.0, 3.0)")
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.log: list[LogRecord] = []
        self._unzipdir, self._slave, self._c, self._freed = None, None, None, False
        try:  # from here on, any exit (error, Ctrl-C, SIGTERM) frees what exists and removes the folder
            self._open(parameters, initial_state, start_time, instance_name)
        except BaseException:
            self.close()
            raise

    def _open(self, parameters, initial_state, start_time: float, instance_name: str) -> None:
        """Extract, load, instantiate and initialise (parameters, initial state) the FMU."""
        from fmpy import extract

        with held():  # the folder exists only once self._unzipdir names it
            self._unzipdir = tempfile.mkdtemp(prefix="quadmpc-fmu-")
        extract(str(self.path), unzipdir=self._unzipdir)
        try:
            with kept_cwd():
                self._instantiate(instance_name)
        except Exception as exc:
            raise PlantError(f"cannot instantiate {self.path}: {exc}; {self.last_message()}") from None
        self._c = self._slave.component
        dp = ctypes.POINTER(ctypes.c_double)
        self._vr_u = (ctypes.c_uint * 4)(*[self.vr[n] for n in INPUT_NAMES])
        self._vr_d = (ctypes.c_uint * 6)(*[self.vr[n] for n in DISTURBANCE_NAMES])
        self._vr_x = (ctypes.c_uint * 12)(*[self.vr[n] for n in STATE_NAMES])
        self._u = np.zeros(4)
        self._dist = np.zeros(6)
        self._x = np.zeros(12)
        self._u_p = self._u.ctypes.data_as(dp)
        self._d_p = self._dist.ctypes.data_as(dp)
        self._x_p = self._x.ctypes.data_as(dp)
        self._initialise(parameters, initial_state, start_time)

    def _initialise(self, parameters, initial_state, start_time: float) -> None:
        """Set up the experiment, set parameters and initial state, enter and exit initialisation."""
        self.time = start_time
        if self.fmi_version == 2:
            self._check(self._setup_experiment(start_time), "fmi2SetupExperiment")
        if parameters:
            self.set_real(dict(parameters))
        if initial_state is not None:
            if isinstance(initial_state, Mapping):
                self.set_real(dict(initial_state))
            else:
                x0 = np.asarray(initial_state, dtype=float)
                if x0.shape != (12,):
                    raise ValueError(
                        f"initial_state must have 12 entries ({', '.join(STATE_NAMES)}), got shape {x0.shape}"
                    )
                self.set_real(dict(zip(STATE_NAMES, x0)))
        if self.fmi_version == 2:
            self._check(self._call("fmi2EnterInitializationMode"), "fmi2EnterInitializationMode")
        else:
            f = self._slave.dll["fmi3EnterInitializationMode"]
            f.argtypes = [
                ctypes.c_void_p,
                ctypes.c_bool,
                ctypes.c_double,
                ctypes.c_double,
                ctypes.c_bool,
                ctypes.c_double,
            ]
            f.restype = ctypes.c_int
            self._check(f(self._c, False, 0.0, start_time, False, 0.0), "fmi3EnterInitializationMode")
        exit_init = f"fmi{self.fmi_version}ExitInitializationMode"
        self._check(self._call(exit_init), exit_init)

    def _instantiate(self, instance_name: str) -> None:
        """Load the library, instantiate, and bind the per-step calls of this FMI version."""
        vrp, dp = ctypes.POINTER(ctypes.c_uint), ctypes.POINTER(ctypes.c_double)
        ident = self.md.coSimulation.modelIdentifier
        if self.fmi_version == 2:
            from fmpy.fmi2 import (
                FMU2Slave,
                calloc,
                fmi2CallbackAllocateMemoryTYPE,
                fmi2CallbackFreeMemoryTYPE,
                fmi2CallbackFunctions,
                fmi2CallbackLoggerTYPE,
                free,
            )

            def _logger(env, instance, status, category, message):
                self._record(status, category, message)

            self._callbacks = fmi2CallbackFunctions()
            self._callbacks.logger = fmi2CallbackLoggerTYPE(_logger)
            self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
            self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
            self._slave = FMU2Slave(
                guid=self.md.guid, unzipDirectory=self._unzipdir, modelIdentifier=ident, instanceName=instance_name
            )
            self._slave.instantiate(callbacks=self._callbacks)
            dll = self._slave.dll
            self._setReal, self._getReal, self._doStep = dll["fmi2SetReal"], dll["fmi2GetReal"], dll["fmi2DoStep"]
            self._setReal.argtypes = [ctypes.c_void_p, vrp, ctypes.c_size_t, dp]
            self._getReal.argtypes = [ctypes.c_void_p, vrp, ctypes.c_size_t, dp]
            self._doStep.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
        else:
            from fmpy.fmi3 import FMU3Slave

            def _log3(env, status, category, message):
                self._record(status, category, message)

            self._slave = FMU3Slave(
                guid=self.md.guid, unzipDirectory=self._unzipdir, modelIdentifier=ident, instanceName=instance_name
            )
            self._slave.instantiate(logMessage=_log3)
            dll = self._slave.dll
            self._setReal, self._getReal, self._doStep = (
                dll["fmi3SetFloat64"],
                dll["fmi3GetFloat64"],
                dll["fmi3DoStep"],
            )
            self._setReal.argtypes = [ctypes.c_void_p, vrp, ctypes.c_size_t, dp, ctypes.c_size_t]
            self._getReal.argtypes = [ctypes.c_void_p, vrp, ctypes.c_size_t, dp, ctypes.c_size_t]
            bp = ctypes.POINTER(ctypes.c_bool)
            self._doStep.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_bool, bp, bp, bp, dp]
            self._flags = (ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool())
            self._last_time = ctypes.c_double()
        for f in (self._setReal, self._getReal, self._doStep):
            f.restype = ctypes.c_int
        self._n_set, self._n_get, self._n_step = (f.__name__ for f in (self._setReal, self._getReal, self._doStep))

    def _record(self, status, category, message) -> None:
        self.log.append(
            LogRecord(
                int(status), (category or b"").decode(errors="replace"), (message or b"").decode(errors="replace")
            )
        )

    def _set(self, vrs, n: int, values) -> int:
        if self.fmi_version == 2:
            return self._setReal(self._c, vrs, n, values)
        return self._setReal(self._c, vrs, n, values, n)

    def _get(self, vrs, n: int, values) -> int:
        if self.fmi_version == 2:
            return self._getReal(self._c, vrs, n, values)
        return self._getReal(self._c, vrs, n, values, n)

    def _step(self, t: float, h: float) -> int:
        if self.fmi_version == 2:
            return self._doStep(self._c, t, h, 1)
        e, term, early = self._flags
        return self._doStep(
            self._c, t, h, True, ctypes.byref(e), ctypes.byref(term), ctypes.byref(early), ctypes.byref(self._last_time)
        )

    def _setup_experiment(self, start_time: float) -> int:
        f = self._slave.dll["fmi2SetupExperiment"]
        f.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_double, ctypes.c_double, ctypes.c_int, ctypes.c_double]
        f.restype = ctypes.c_int
        return f(self._c, 0, 0.0, start_time, 0, 0.0)

    def _call(self, name: str) -> int:
        """A call that takes only the instance (enter/exit initialisation mode)."""
        f = self._slave.dll[name]
        f.argtypes = [ctypes.c_void_p]
        f.restype = ctypes.c_int
        return f(self._c)

    def last_message(self) -> str:
        errs = [r.message for r in self.log if r.status >= 3]
        return errs[-1] if errs else (self.log[-1].message if self.log else "no message logged")

    def _check(self, status: int, call: str) -> None:
        if status > 1:  # discard, error or fatal
            raise PlantError(f"{call} returned status {status} at t = {self.time:g} s: {self.last_message()}")

    def set_real(self, values: Mapping[str, float]) -> None:
        """Set variables by name (parameters and initial state before initialisation)."""
        unknown = [k for k in values if k not in self.vr]
        if unknown:
            raise KeyError(f"the FMU has no variable {unknown[0]!r}")
        n = len(values)
        vrs = (ctypes.c_uint * n)(*[self.vr[k] for k in values])
        vals = (ctypes.c_double * n)(*[float(v) for v in values.values()])
        self._check(self._set(vrs, n, vals), self._n_set)

    def get_real(self, names: Iterable[str]) -> np.ndarray:
        names = list(names)
        n = len(names)
        vrs = (ctypes.c_uint * n)(*[self.vr[k] for k in names])
        vals = (ctypes.c_double * n)()
        self._check(self._get(vrs, n, vals), self._n_get)
        return np.array(vals[:])

    def parameters(self) -> dict[str, float]:
        names = [v.name for v in self.md.modelVariables if v.causality in ("parameter", "calculatedParameter")]
        return dict(zip(names, self.get_real(names)))

    def state(self) -> np.ndarray:
        """The 12 states in the paper's order (a view refreshed by each call)."""
        self._check(self._get(self._vr_x, 12, self._x_p), self._n_get)
        return self._x

    def set_disturbance(self, d: np.ndarray) -> None:
        self._dist[:] = d
        self._check(self._set(self._vr_d, 6, self._d_p), self._n_set)

    def step(self, u: np.ndarray, h: float) -> None:
        """Hold the rotor commands u over [t, t + h] and advance the plant."""
        self.step_to(u, self.time + h)

    def step_to(self, u: np.ndarray, t_next: float) -> None:
        """Hold u from the current time to the communication point t_next (a grid time k tau_s:
        stepping to absolute points keeps the time base free of accumulated rounding, and is
        what fmpy's own master does, so both give the FMU the very same step sizes)."""
        self._u[:] = u
        self._check(self._set(self._vr_u, 4, self._u_p), self._n_set)
        self._check(self._step(self.time, t_next - self.time), self._n_step)
        self.time = t_next

    def reset(
        self,
        parameters: Mapping[str, float] | None = None,
        initial_state: Sequence[float] | Mapping[str, float] | None = None,
        start_time: float = 0.0,
    ) -> None:
        """A new experiment on the loaded instance (sweeps): fmi2Reset / fmi3Reset back to the
        start values, then the same initialisation as a new Plant (parameters, initial state)."""
        name = f"fmi{self.fmi_version}Reset"
        self._check(self._call(name), name)
        self._dist[:] = 0.0  # the start values again: no external force or torque
        self._initialise(parameters, initial_state, start_time)

    def close(self) -> None:
        """Free the instance and the library and remove the extraction folder (whatever of them exists)."""
        if self._freed:
            return
        self._freed = True
        try:
            if self._slave is not None:
                try:
                    if self._c:
                        getattr(self._slave, f"fmi{self.fmi_version}FreeInstance")(self._c)
                finally:
                    self._slave.freeLibrary()
        finally:
            if self._unzipdir:
                with held():
                    shutil.rmtree(self._unzipdir, ignore_errors=True)

    def __enter__(self) -> Plant:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
