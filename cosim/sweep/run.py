"""Run the points of a sweep: `run_many` on a local process pool (default, cosim.sweep.pool) or a
Dask cluster (cosim.sweep.cluster), each finished point appended to DIR/sweep.csv at once; a
rerun skips finished points."""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

from cosim.sweep.file import Point
from cosim.sweep.table import TableWriter, finished_ids
from cosim.sweep.tasks import MAX_TIMEOUT, SweepStats, SweepStopped, _main_thread, _task


class Progress:
    """done / failed / remaining and an ETA on one line of stderr (tqdm) when enabled; called with
    each finished point's row."""

    def __init__(self, total: int, enabled: bool, already: int = 0):
        self.total, self.enabled, self.already = total, enabled, already
        self.done, self.failed = already, 0
        self.bar = None  # the tqdm bar while one is drawn

    def __call__(self, row: dict) -> None:
        self.done += 1
        self.failed += row.get("status") != "completed"
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.total,
                initial=self.done - 1,
                desc="sweep",
                unit="point",
                file=sys.stderr,
                dynamic_ncols=True,
                mininterval=0,
            )  # a point takes about a second: draw each
        self.bar.set_postfix_str(f"{self.failed} failed", refresh=False)
        self.bar.update(1)
        if self.done >= self.total:
            self.end_line()

    def end_line(self) -> None:
        """End a drawn bar, so that what is written next starts a line of its own."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def note(self, message: str) -> None:
        """A message for the user (the Dask dashboard, a wait for workers) on a line of its own."""
        self.end_line()  # the bar is drawn again, below it, by the next point
        print(f"quadmpc sweep: {message}", file=sys.stderr, flush=True)

    def close(self) -> None:
        """End a bar left unfinished (interrupted, points lost) so the next message starts a line."""
        self.end_line()


def _terminate_as_interrupt(signum, frame):
    raise KeyboardInterrupt


def run_many(
    points: Iterable[Point],
    fmu_path: str | Path,
    out: str | Path,
    axis_keys: list[str],
    workers: int = 1,
    dask: str | None = None,
    timeout: float | None = None,
    keep_runs: bool = False,
    progress: Callable[[dict], None] | None = None,
    retry: tuple[str, ...] = (),
    dask_batch: int | None = None,
    dask_wait: float | None = None,
    log: Callable[[str], None] | None = None,
) -> SweepStats:
    """Fly every point not yet in OUT/sweep.csv and append its row there as it finishes.
    The FMU is built or located once by the caller: workers receive its path. Ctrl-C or
    SIGTERM stops the workers and returns with stats.interrupted set; the table keeps every
    finished point and a rerun of the same call resumes; `retry` names statuses to fly again
    (their new rows follow the old ones; readers keep the last row of each id); `dask_batch`
    fixes the points per Dask task (default: falling sizes, see `batches`); `dask_wait` the
    seconds to wait for a Dask worker when the scheduler has none (default WORKER_WAIT); `log`
    receives messages for the user (the dashboard's address, a wait for workers). A cause that
    stops the whole run (the scheduler lost, no worker, the table's disk full) raises
    SweepStopped, with the run's `stats`, after every finished row is written."""
    if timeout is not None and not 0 < timeout <= MAX_TIMEOUT:
        raise ValueError(f"timeout = {timeout!r}: allowed (0, {MAX_TIMEOUT:g}] s")
    out = Path(out).absolute()  # the workers' working directory is not the caller's (--keep-runs)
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
        from cosim.sweep.cluster import WORKER_WAIT, DaskRunner

        runner = DaskRunner(dask, workers, dask_batch, WORKER_WAIT if dask_wait is None else dask_wait, log)
    else:
        from cosim.sweep.pool import LocalPool

        runner = LocalPool(workers)
    # SIGTERM as Ctrl-C, unless the caller (a CLI signal guard) already handles it
    default = _main_thread() and signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None)
    old_term = signal.signal(signal.SIGTERM, _terminate_as_interrupt) if default else None
    try:
        with TableWriter(table, axis_keys) as writer:

            def on_row(row: dict) -> None:
                try:
                    writer.append(row)
                except OSError as exc:  # the line was taken back: the table holds every row before it
                    raise SweepStopped(
                        f"cannot append to {table} ({exc.strerror or exc}): it ends with the last "
                        "whole row, and the rerun flies this point again"
                    ) from None
                stats.counts[row["status"]] = stats.counts.get(row["status"], 0) + 1
                if progress:
                    progress(row)

            try:
                runner.run(tasks, on_row, stats)
            except KeyboardInterrupt:
                stats.interrupted = True
            except SweepStopped as exc:
                exc.stats = stats
                raise
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return stats
