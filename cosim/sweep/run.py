"""Run the points of a sweep: `run_many` on a local process pool (default, cosim.sweep.pool) or a
Dask cluster (cosim.sweep.cluster), each finished point appended to DIR/sweep.csv at once; a
rerun skips finished points."""
from __future__ import annotations

import signal
import sys
import time
from pathlib import Path
from typing import Callable, Iterable

from cosim.sweep.file import Point
from cosim.sweep.table import TableWriter, finished_ids
from cosim.sweep.tasks import SweepStats, _main_thread, _task


class Progress:
    """done / failed / remaining and an ETA on one line of stderr when it is a terminal."""

    def __init__(self, total: int, enabled: bool, already: int = 0):
        self.total, self.enabled, self.already = total, enabled, already
        self.t0 = time.perf_counter()
        self.done, self.failed = already, 0

    def __call__(self, row: dict) -> None:
        self.done += 1
        self.failed += row.get("status") != "completed"
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        left = self.total - self.done
        eta = el / (self.done - self.already) * left
        frac = self.done / max(self.total, 1)
        sys.stderr.write(f"\rsweep [{'#' * int(30 * frac):<30}] {self.done}/{self.total} done, {self.failed} failed, "
                         f"{left} left, ETA {eta:5.0f} s{chr(10) if left == 0 else ''}")
        sys.stderr.flush()

    def close(self) -> None:
        """End a bar left unfinished (interrupted, points lost) so the next message starts a line."""
        if self.enabled and self.already < self.done < self.total:
            sys.stderr.write("\n")


def _terminate_as_interrupt(signum, frame):
    raise KeyboardInterrupt


def run_many(points: Iterable[Point], fmu_path: str | Path, out: str | Path, axis_keys: list[str],
             workers: int = 1, dask: str | None = None, timeout: float | None = None, keep_runs: bool = False,
             progress: Callable[[dict], None] | None = None, retry: tuple[str, ...] = (),
             dask_batch: int | None = None) -> SweepStats:
    """Fly every point not yet in OUT/sweep.csv and append its row there as it finishes.
    The FMU is built or located once by the caller: workers receive its path. Ctrl-C or
    SIGTERM stops the workers and returns with stats.interrupted set; the table keeps every
    finished point and a rerun of the same call resumes; `retry` names statuses to fly again
    (their new rows follow the old ones; readers keep the last row of each id); `dask_batch`
    fixes the points per Dask task (default: falling sizes, see `batches`)."""
    out = Path(out)
    points = list(points)
    table = out / "sweep.csv"
    done = finished_ids(table, retry)
    todo = [p for p in points if p.id not in done]
    stats = SweepStats(total=len(points), skipped=len(points) - len(todo))
    if not todo:
        return stats
    keep_dir = out / "runs" if keep_runs else None
    tasks = [_task(p, Path(fmu_path).resolve(), timeout, keep_dir) for p in todo]
    if dask:
        from cosim.sweep.cluster import DaskRunner

        runner = DaskRunner(dask, workers, dask_batch)
    else:
        from cosim.sweep.pool import LocalPool

        runner = LocalPool(workers)
    # SIGTERM as Ctrl-C, unless the caller (a CLI signal guard) already handles it
    default = _main_thread() and signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None)
    old_term = signal.signal(signal.SIGTERM, _terminate_as_interrupt) if default else None
    try:
        with TableWriter(table, axis_keys) as writer:
            def on_row(row: dict) -> None:
                writer.append(row)
                stats.counts[row["status"]] = stats.counts.get(row["status"], 0) + 1
                if progress:
                    progress(row)
            try:
                runner.run(tasks, on_row, stats)
            except KeyboardInterrupt:
                stats.interrupted = True
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return stats
