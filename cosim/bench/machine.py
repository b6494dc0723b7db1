"""The machine a benchmark ran on: CPU, cores, Python, and the BLAS threads numpy uses."""
from __future__ import annotations

import os
import platform

import numpy as np


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "system": platform.system(),
            "machine": platform.machine(), "blas_threads": blas_threads()}


def blas_threads() -> int | None:
    """Threads of the BLAS numpy loaded, asked from the library itself (OpenBLAS, as bundled with
    numpy's wheels or system-wide); None when it is another BLAS or cannot be found."""
    import ctypes
    import glob

    libs = glob.glob(os.path.join(os.path.dirname(np.__file__) + ".libs", "*openblas*"))
    for path in [*libs, None]:            # None: the symbols already loaded into this process
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
                     "openblas_get_num_threads64_", "openblas_get_num_threads"):
            if hasattr(lib, name):
                return int(getattr(lib, name)())
    return None
