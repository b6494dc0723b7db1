"""The same tasks on a Dask distributed cluster: a LocalCluster or a running scheduler's workers."""
from __future__ import annotations

import math
import queue
import time
import uuid
from pathlib import Path
from typing import Callable

from cosim.sweep import worker as sweepworker
from cosim.sweep.tasks import SweepStats, _child_env, _lost_row, hard_limit
from cosim.sweep.worker import one_thread_env

RESEND = 2  # more tries of the first point of a Dask task that failed before flying any
BATCH = 8  # points per Dask task at most (a worker that dies mid-batch: Dask may fly its finished points again; their rows are dropped)

# callbacks need the GIL the co-simulation holds: the statistical profiler (every 10 ms) is
# switched off, the event-loop tick (20 ms) and the memory and system monitors slowed.
QUIET_WORKERS = {"distributed.worker.profile.enabled": False, "distributed.admin.tick.interval": "1s",
                 "distributed.worker.memory.monitor-interval": "1s",
                 "distributed.admin.system-monitor.interval": "2s"}
# The LocalCluster's scheduler fails a task at once when its worker dies (as the local pool
# records the point as crashed), rather than flying the same batch on up to three more workers:
# the runner sends the batch's unflown points again itself.
LOCAL_SCHEDULER = {"distributed.scheduler.allowed-failures": 0}


def batches(tasks: list[dict], workers: int, size: int | None = None) -> list[list[dict]]:
    """Consecutive points cut into Dask tasks of `size` points, or by default of falling size
    (guided self-scheduling: half of what is left per worker, at most BATCH): long tasks
    while there is plenty of work, single points at the end so the workers finish together."""
    out, i = [], 0
    while i < len(tasks):
        n = size or max(1, min(BATCH, math.ceil((len(tasks) - i) / (2 * workers))))
        out.append(tasks[i:i + n])
        i += n
    return out


class DaskRunner:
    """The same tasks on a Dask distributed cluster: 'local' starts a LocalCluster on 127.0.0.1
    (N worker processes, one thread each); an address joins an existing scheduler, whose workers
    need quadmpc installed (the FMU is sent to them). Points go out in small batches (one Dask
    task each); every finished point comes back at once as an event, so rows are appended point
    by point. A point's timeout is enforced inside its co-simulation loop; a point hung beyond
    that (inside C code) is cut here: its batch cancelled, its worker restarted, the batch's
    points not yet flown sent again."""

    def __init__(self, address: str, workers: int, batch: int | None = None):
        if batch is not None and batch < 1:
            raise ValueError(f"batch = {batch}: need at least 1 point per Dask task")
        self.address, self.n, self.batch = address, workers, batch

    def run(self, tasks: list[dict], on_row: Callable[[dict], None], stats: SweepStats) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise RuntimeError("--dask needs the optional extra: pip install -e \".[dask]\"") from None

        t0 = time.perf_counter()
        cluster = None
        import dask

        with _child_env(one_thread_env()), dask.config.set({**QUIET_WORKERS, **LOCAL_SCHEDULER}):
            if self.address == "local":
                cluster = LocalCluster(n_workers=self.n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address="127.0.0.1:0", env=one_thread_env())
                client = Client(cluster)
            else:
                try:
                    client = Client(self.address, timeout="10s")
                except (OSError, TimeoutError) as exc:
                    raise RuntimeError(f"--dask {self.address}: no Dask scheduler answers there ({exc})") from None
        try:
            if cluster is not None:
                client.wait_for_workers(self.n)
            stats.where = [client.scheduler.address, *client.scheduler_info()["workers"]]
            client.run(sweepworker.warm_up)   # imports before the clock starts, as the pool's workers do
            sweep = _DaskSweep(client, tasks, on_row, max(1, len(client.scheduler_info()["workers"])), self.batch)
            sweep.place_fmu()
            stats.startup_s = time.perf_counter() - t0
            t1, c1 = time.perf_counter(), time.process_time()
            sweep.run()
            stats.run_s = time.perf_counter() - t1
            stats.run_cpu_s = time.process_time() - c1   # the client and, for 'local', the scheduler
        finally:
            client.close()
            if cluster is not None:
                cluster.close()


class _DaskSweep:
    """One run_many call's points on a connected client. Everything the workers report (a
    batch started, a point's row, a batch finished) arrives through one queue, which the
    caller's thread waits on until the next hard deadline: no polling, and on_row is only ever
    called from that thread."""

    def __init__(self, client, tasks: list[dict], on_row: Callable[[dict], None], workers: int, batch: int | None):
        self.client, self.tasks, self.on_row, self.workers, self.size = client, tasks, on_row, workers, batch
        self.events: queue.Queue = queue.Queue()
        self.recorded: set = set()       # point ids with a row in the table (a rerun batch's repeats are dropped)
        self.running: dict = {}          # point id -> (time it started, worker address)
        self.batch_of: dict = {}         # point id -> key of the Dask task that holds it
        self.live: dict = {}             # task key -> (future, its points)
        self.by_id = {t["id"]: t for t in tasks}
        self.tries: dict = {}            # point id -> times its batch failed before flying any point
        self.blob = None

    def submit(self, batches: list[list[dict]]) -> None:
        """Send batches as Dask tasks in one message to the scheduler (one graph update)."""
        keys = [f"quadmpc-points-{b[0]['id']}-{uuid.uuid4().hex[:8]}" for b in batches]
        futs = self.client.map(sweepworker.dask_batch, batches, keys, fmu_blob=self.blob, key=keys, pure=False)
        for fut, batch in zip(futs, batches):
            self.live[fut.key] = (fut, batch)
            for t in batch:
                self.batch_of[t["id"]] = fut.key
            fut.add_done_callback(lambda f: self.events.put(("done", f.key)))

    def record(self, row: dict) -> None:
        if row["id"] in self.recorded:
            return
        self.recorded.add(row["id"])
        self.running.pop(row["id"], None)
        self.on_row(row)

    def place_fmu(self) -> None:
        """The FMU's bytes on every worker before the points go out (start-up, as the pool's
        workers find the file). A task's result rather than scattered data: the scheduler
        computes it again if every worker that held it died (scattered data would be lost, and
        with it every batch waiting for it), and the graph holds one copy, not one per batch."""
        data = Path(self.tasks[0]["fmu"]).read_bytes()
        self.blob = self.client.submit(sweepworker.fmu_bytes, data, key=f"quadmpc-fmu-{uuid.uuid4().hex[:8]}")
        self.client.replicate([self.blob])

    def run(self) -> None:
        client = self.client
        if self.blob is None:
            self.place_fmu()
        client.subscribe_topic(sweepworker.START_TOPIC, lambda ev: self.events.put(("start", ev[1])))
        client.subscribe_topic(sweepworker.ROW_TOPIC, lambda ev: self.events.put(("row", ev[1])))
        try:
            self.submit(batches(self.tasks, self.workers, self.size))
            while len(self.recorded) < len(self.tasks):
                try:
                    kind, msg = self.events.get(timeout=self.wait_s())
                except queue.Empty:
                    kind, msg = None, None
                now = time.perf_counter()
                # a start counts only from the task that now holds the point (not a late event
                # from a batch that failed and was sent again); a row is a row from any task
                if kind == "start" and msg["key"] in self.live and msg["id"] not in self.recorded:
                    self.running[msg["id"]] = (now, msg["worker"])
                elif kind == "row":
                    self.record(msg["row"])
                    if msg["next"] and msg["key"] in self.live and msg["next"] not in self.recorded:
                        self.running[msg["next"]] = (now, msg["worker"])
                elif kind == "done":
                    self.finished(msg)
                self.cut_hung()
        finally:
            client.unsubscribe_topic(sweepworker.START_TOPIC)
            client.unsubscribe_topic(sweepworker.ROW_TOPIC)
            client.cancel([f for f, _ in self.live.values()] + ([self.blob] if self.blob is not None else []))

    def wait_s(self) -> float:
        """Until the first running point passes its hard limit (at most a second)."""
        now, by_id = time.perf_counter(), self.by_id
        ends = [t0 + hard_limit(by_id[pid]["timeout"]) - now for pid, (t0, _) in self.running.items()
                if by_id[pid]["timeout"]]
        return min([1.0, *ends]) if ends else 1.0

    def finished(self, key: str) -> None:
        """A batch is over: its rows came as events (fetched now if any did not); a batch that
        failed (its worker died, KilledWorker) costs the point it was flying, and the points it
        never started are sent again (a batch that flew none: its first point is tried RESEND more
        times, then recorded with the batch's error)."""
        fut, batch = self.live.pop(key, (None, None))
        if fut is None:
            return   # cut for a hung point: recorded there
        if fut.status == "finished":
            if any(t["id"] not in self.recorded for t in batch):
                for row in fut.result():
                    self.record(row)
            return
        why = "dask: the cluster cancelled the task" if fut.cancelled() else \
            f"dask: {type(fut.exception()).__name__}: {fut.exception()}"
        started = [t for t in batch if t["id"] in self.running]
        for t in started:
            self.record(_lost_row(t, "crashed", why))
        rest = [t for t in batch if t["id"] not in self.recorded]
        if rest and not started:   # queued on a worker that died, or failing before its first point
            first = rest[0]["id"]
            self.tries[first] = self.tries.get(first, 0) + 1
            if self.tries[first] > RESEND:
                self.record(_lost_row(rest.pop(0), "crashed", why))
        if rest:
            self.submit([rest])

    def cut_hung(self) -> None:
        """A point past its hard limit (its loop did not stop itself: a hang inside C code):
        its batch is cancelled and its worker process told to exit (its nanny, where there is
        one, starts a new one; a ctypes call releases the GIL, so the worker still hears); the
        point is recorded as a timeout and the batch's points not yet flown are sent again."""
        now, by_id = time.perf_counter(), self.by_id
        for pid, (t0, worker) in list(self.running.items()):
            task = by_id[pid]
            if not task["timeout"] or now - t0 <= hard_limit(task["timeout"]):
                continue
            fut, batch = self.live.pop(self.batch_of[pid], (None, []))
            if fut is not None:
                self.client.cancel([fut])
            try:
                self.client.run(sweepworker.end_soon, workers=[worker])
            except Exception:  # it went already
                pass
            self.record(_lost_row(task, "timeout", f"timeout: no result {now - t0:.0f} s after the start "
                                                   f"(limit {task['timeout']:g} s); its Dask worker was ended"))
            rest = [t for t in batch if t["id"] not in self.recorded]
            for t in rest:
                self.running.pop(t["id"], None)
            if rest:
                self.submit([rest])
