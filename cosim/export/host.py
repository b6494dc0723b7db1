"""A C host (no Python) for the controller FMU: dlopen + the FMI 2 calls, used to show the FMU
works outside any Python importer."""

import os
import shutil
import subprocess
import zipfile
from pathlib import Path

from cosim.export.controller_fmu import MODEL_IDENTIFIER
from cosim.fmu import FMUBuildError, fmi_headers_dir, platform_dir


def build_controller_host(controller_fmu: str | os.PathLike, workdir: str | os.PathLike) -> tuple[Path, Path, str]:
    """Compile cosim/host/ctrl_host.c (dlopen + FMI 2 calls, no Python) and unpack the controller
    FMU next to it. Returns (executable, shared library, GUID)."""
    from fmpy import read_model_description

    workdir = Path(workdir)
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise FMUBuildError("no C compiler found: install gcc or set CC")
    with zipfile.ZipFile(controller_fmu) as z:
        z.extractall(workdir)
    exe = workdir / "ctrl_host"
    src = Path(__file__).parent.parent / "host" / "ctrl_host.c"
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
        str(src),
        "-o",
        str(exe),
        "-ldl",
        "-lm",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise FMUBuildError(f"compiling the controller host failed:\n{' '.join(cmd)}\n{proc.stderr}")
    so = workdir / "binaries" / platform_dir(2) / f"{MODEL_IDENTIFIER}.so"
    return exe, so, read_model_description(str(controller_fmu)).guid
