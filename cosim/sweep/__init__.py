"""Sweeps: many runs of one scenario family, on a local process pool or a Dask cluster.

file.py the sweep file (base scenario, axes, points); plan.py OUT/sweep.json and the one-plant
check; run.py `run_many`; tasks.py what the runners share; pool.py the local process pool;
cluster.py the Dask runner; worker.py one point in a worker process; table.py the appended
OUT/sweep.csv; figures.py its figures; packaged/*.toml the shipped examples.

Names are imported on first use: a pool worker (`python -m cosim.sweep.worker`) pins its BLAS
threads before numpy loads, so this package imports nothing numeric itself."""

from __future__ import annotations

import importlib

_NAMES = {
    "run_many": "run",
    "Progress": "run",
    "SweepStats": "tasks",
    "hard_limit": "tasks",
    "check_same_plant": "plan",
    "write_plan": "plan",
    "fmu_digest": "plan",
    "LocalPool": "pool",
    "DaskRunner": "cluster",
    "batches": "cluster",
    "BATCH": "cluster",
    "Sweep": "file",
    "Point": "file",
    "SweepError": "file",
    "load_sweep": "file",
    "parse_sweep": "file",
    "TableWriter": "table",
    "read_rows": "table",
    "finished_ids": "table",
}

__all__ = sorted(_NAMES)


def __getattr__(name: str):
    if name in _NAMES:
        return getattr(importlib.import_module(f"cosim.sweep.{_NAMES[name]}"), name)
    raise AttributeError(f"module 'cosim.sweep' has no attribute {name!r}")
