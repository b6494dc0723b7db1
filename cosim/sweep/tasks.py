"""What the sweep's runners share: a point as a task for a worker, the row of a point that was lost,
the statistics of a run, the hard time limit of a point, and the environment of started workers."""

from __future__ import annotations

import os
import signal
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from cosim.sweep.file import MAX_TIMEOUT, Point  # noqa: F401  (MAX_TIMEOUT: for the runners)

GRACE = 5.0  # s beyond a point's timeout before its worker is killed (the loop cuts itself first)


class SweepStopped(RuntimeError):
    """The sweep could not go on for a reason outside its points (the Dask scheduler went away,
    no worker joined, the table's disk is full): every row written is kept, the table is whole,
    and the same call resumes once the cause is gone."""


def hard_limit(timeout: float) -> float:
    """When a hung point's worker is killed: the timeout plus a grace of at most GRACE."""
    return timeout + min(GRACE, max(1.0, 0.5 * timeout))


@dataclass
class SweepStats:
    """What a run_many call did: counts by status, the points it skipped, and its timing."""

    total: int = 0
    skipped: int = 0
    counts: dict = field(default_factory=dict)
    startup_s: float = 0.0  # until every worker was ready
    run_s: float = 0.0  # from then to the last row written
    run_cpu_s: float = 0.0  # CPU time of this (the coordinating) process over run_s, all its threads
    interrupted: bool = False
    where: list = field(default_factory=list)  # Dask: the scheduler's and the workers' addresses

    @property
    def done(self) -> int:
        return sum(self.counts.values())

    @property
    def failed(self) -> int:
        return sum(v for k, v in self.counts.items() if k != "completed")


def _task(p: Point, fmu_path: Path, timeout: float | None, keep_dir: Path | None) -> dict:
    return {
        "id": p.id,
        "index": p.index,
        "controller": p.controller,
        "settings": dict(p.settings),
        "data": p.data,
        "fmu": str(fmu_path),
        "timeout": timeout,
        "keep_dir": str(keep_dir) if keep_dir else None,
    }


def _lost_row(task: dict, status: str, reason: str) -> dict:
    return {
        "id": task["id"],
        "index": task["index"],
        "controller": task["controller"],
        **task["settings"],
        "status": status,
        "verdict": "stopped",
        "stop_reason": reason,
    }


@contextmanager
def _child_env(extra: dict[str, str]):
    """Environment for processes started inside the block (the parent's own libraries are
    already loaded and keep their settings); SIGINT ignored there, so Ctrl-C reaches only the
    parent, which stops the workers itself."""
    old = {k: os.environ.get(k) for k in extra}
    os.environ.update(extra)
    old_int = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
    try:
        yield
    finally:
        if old_int is not None:
            signal.signal(signal.SIGINT, old_int)
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
