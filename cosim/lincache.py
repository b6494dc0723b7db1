"""The hover linearisation + zero-order hold (eq. 2) of QuadrotorModel, kept in the FMU cache.

It is a pure function of the plant parameters (read from the FMU, with the scenario's [model]
overrides), tau_s and the code and libraries that compute it: the key hashes all of them, so a
changed FMU, setting, model.py or CasADi/SciPy/NumPy installation computes it afresh. A hit costs one
small .npz read instead of loading CasADi and SciPy (0.15-0.2 s of a 1.5 s `quadmpc run paper`);
the arrays are stored bit for bit, so a cached run writes the same files as an uncached one."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from controller import model as model_module
from controller.model import LinearModel, QuadrotorModel

ARRAYS = ("A", "B", "x_eq", "u_eq", "Ac", "Bc")
SHAPES = {"A": (12, 12), "B": (12, 4), "x_eq": (12,), "u_eq": (4,), "Ac": (12, 12), "Bc": (12, 4)}


def _read(path: Path) -> dict[str, np.ndarray] | None:
    """The cached arrays, or None when the entry is missing, unreadable (truncated, emptied,
    random bytes: any error of the archive) or not the hover linearisation (shapes, float64,
    finite): then it is computed and written again."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.array(z[k]) for k in ARRAYS}
    except Exception:  # whatever a damaged archive raises (OSError, BadZipFile, EOFError, zlib.error, ...)
        return None
    for k, a in arrays.items():
        if a.shape != SHAPES[k] or a.dtype != np.float64 or not np.all(np.isfinite(a)):
            return None
    return arrays


@functools.lru_cache(maxsize=1)
def _fingerprint() -> str:
    """The code and libraries the linearisation depends on: model.py's bytes, and where each
    library is installed with its __init__'s size and time (changed by any reinstall or upgrade;
    found without importing it, and 100x cheaper than asking importlib.metadata for versions)."""
    parts = [hashlib.sha256(Path(model_module.__file__).read_bytes()).hexdigest()]
    for name in ("casadi", "scipy", "numpy"):
        spec = importlib.util.find_spec(name)
        origin = getattr(spec, "origin", None)
        try:
            st = os.stat(origin) if origin else None
        except OSError:
            st = None
        parts.append(f"{name}:{origin}:{st.st_size if st else '?'}:{st.st_mtime_ns if st else '?'}")
    return ";".join(parts)


def key(model: QuadrotorModel, tau_s: float) -> str:
    """A hash of everything `model.discretize(tau_s)` depends on."""
    data = {
        "params": {k: repr(v) for k, v in dataclasses.asdict(model.params).items()},
        "tau_s": repr(float(tau_s)),
        "code": _fingerprint(),
    }
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:32]


def hover_linearisation(model: QuadrotorModel, tau_s: float, cache: Path | None = None) -> LinearModel:
    """`model.discretize(tau_s)` (hover), from the cache directory when it was computed before
    with the same inputs; stored there otherwise. An unreadable entry is computed again."""
    if cache is None:
        from cosim.fmu import cache_dir

        cache = cache_dir()
    path = Path(cache) / f"lin-{key(model, tau_s)}.npz"
    arrays = _read(path)
    if arrays is not None:
        return LinearModel(**arrays, tau_s=float(tau_s), params=model.params)
    lin = model.discretize(tau_s)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".lin-", suffix=".npz.part")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **{k: getattr(lin, k) for k in ARRAYS})
            os.chmod(tmp, 0o644)  # readable like the cache's FMUs and libraries (mkstemp makes 0600)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except OSError:
        pass  # a read-only cache only costs the recomputation next time
    return lin
