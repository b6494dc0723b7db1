"""What every command shares: its two error kinds (bad input, exit 2; a failure outside the
user's input, exit 1), the checks of the files and folders it is given, and the progress bar."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path


class UsageError(Exception):
    """Bad input from the user: printed as one clear line, exit status 2."""


class Failure(Exception):
    """The command could not do its job for a reason outside the user's input (no C compiler,
    say): printed as one clear line, exit status 1."""


def fmu_file(arg: str | None, option: str = "--fmu", fmi_version: int | None = None) -> Path:
    """The FMU named on the command line, checked to be the quadrotor plant (or the cached build
    of that FMI version)."""
    import zipfile

    from cosim import fmu

    if arg is None:
        try:
            return fmu.ensure_fmu(fmi_version=fmi_version or fmu.DEFAULT_FMI_VERSION)
        except fmu.FMUBuildError as exc:
            raise Failure(f"cannot build the plant FMU: {str(exc).splitlines()[0]}") from None
    p = Path(arg)
    if not p.is_file():
        what = "is a directory, not an FMU" if p.is_dir() else "not a regular file" if p.exists() else "no such file"
        raise UsageError(f"{option} {p}: {what}")
    if not zipfile.is_zipfile(p):
        raise UsageError(f"{option} {p}: not an FMU (an FMU is a zip archive)")
    try:
        from fmpy import read_model_description

        md = read_model_description(str(p))
        causality = {v.name: v.causality for v in md.modelVariables}
    except Exception as exc:  # fmpy raises several kinds for a broken archive or XML
        why = " ".join(str(exc).split())  # fmpy's validation lists its problems one a line: one line here
        raise UsageError(f"{option} {p}: not a usable FMU ({type(exc).__name__}: {why[:160]})") from None
    missing = [n for n in (*fmu.STATE_NAMES, *fmu.INPUT_NAMES) if n not in causality]
    if missing:
        raise UsageError(f"{option} {p}: not the quadrotor plant FMU (it has no variable {missing[0]!r})")
    # the controller FMU has the same names the other way round: states in, rotor speeds out
    wrong = [
        n
        for n in (*fmu.STATE_NAMES, *fmu.INPUT_NAMES)
        if causality[n] != ("input" if n in fmu.INPUT_NAMES else "output")
    ]
    if wrong:
        raise UsageError(
            f"{option} {p}: not the quadrotor plant FMU ({wrong[0]!r} is an {causality[wrong[0]]}; "
            "the plant takes omega1..4 in and gives the states out)"
        )
    version = int(str(md.fmiVersion).split(".")[0]) if str(md.fmiVersion)[:1].isdigit() else 0
    if md.coSimulation is None or version not in fmu.FMI_VERSIONS:
        raise UsageError(f"{option} {p}: not a co-simulation FMU of FMI 2.0 or 3.0 (fmiVersion {md.fmiVersion})")
    why = fmu.binary_problem(p, version, md.coSimulation.modelIdentifier)
    if why:
        raise UsageError(f"{option} {p}: cannot be loaded here: {why}")
    return p


def regular_output(path: Path, option: str) -> Path:
    """An output file is written beside its name and renamed over it: refuse a name that is a
    device, FIFO or socket (as root the rename would replace /dev/null itself)."""
    if (path.exists() or path.is_symlink()) and not path.is_dir() and not path.is_file():
        raise UsageError(f"{option} {path}: not a regular file (a device, FIFO or socket is not replaced)")
    return path


def writable_dir(path: Path, option: str) -> Path:
    """Create `path` and prove a file can be written there, before anything long runs."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"{option} {path}: is a file, not a directory")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{option} {path}: {parent} is a file, not a directory")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".quadmpc-probe-"):
            pass
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot write there ({exc.strerror or exc})") from None
    return path


class Progress:
    """A run's progress bar on stderr (tqdm), drawn only when enabled (a terminal and no --quiet):
    called as progress(k, n) by the master, about a hundred times per run."""

    def __init__(self, label: str, enabled: bool = True):
        self.label, self.enabled = label, enabled
        self.bar = None  # the tqdm bar while one is drawn

    def __call__(self, k: int, n: int) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(
                total=n,
                desc=f"{self.label:<14}",
                unit="step",
                file=sys.stderr,
                leave=True,
                dynamic_ncols=True,
                mininterval=0.1,
            )
        self.bar.update(k - self.bar.n)
        if k >= n:
            self.end_line()

    def end_line(self) -> None:
        """End a bar (finished or cut short), so the next message starts a line of its own."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def native_available() -> None:
    """solver = "native" compiles its library on first use: without a compiler, say so before any work."""
    from controller.native import NativeUnavailable, ensure_library

    try:
        ensure_library()
    except NativeUnavailable as exc:
        raise UsageError(str(exc)) from None


def tolerance(value: float, option: str) -> float:
    """A tolerance given on the command line: finite and >= 0."""
    if not (value >= 0 and value < float("inf")):
        raise UsageError(f"{option} = {value!r} is out of range [0, inf)")
    return value
