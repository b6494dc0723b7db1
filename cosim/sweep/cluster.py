"""The same tasks on a Dask distributed cluster: a LocalCluster or a running scheduler's workers."""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from cosim.sweep import dask_tasks
from cosim.sweep.tasks import MAX_TIMEOUT, SweepStats, SweepStopped, _child_env, _lost_row, hard_limit
from cosim.sweep.worker import one_thread_env

RESEND = 2  # more tries of the first point of a Dask task that failed before flying any
# points per Dask task at most (a worker that dies mid-batch: Dask may fly its finished points
# again; their rows are dropped)
BATCH = 8
WORKER_WAIT = 60.0  # s a sweep waits for a Dask worker when the scheduler has none, at the start or later (--dask-wait)
CONNECT_S = 10.0  # s to reach the scheduler at the start
CLOSE_S = 5.0  # s at most to close the client and a LocalCluster (the scheduler may be gone)
LOCAL_START_S = 300.0  # s for a LocalCluster's worker processes to start
ALL_TOPIC = "all"  # the scheduler's own events: among them, a worker added or removed

# callbacks need the GIL the co-simulation holds: the statistical profiler (every 10 ms) is
# switched off, the event-loop tick (20 ms) and the memory and system monitors slowed.
QUIET_WORKERS = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
}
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
        out.append(tasks[i : i + n])
        i += n
    return out


class DaskRunner:
    """The same tasks on a Dask distributed cluster: 'local' starts a LocalCluster on 127.0.0.1
    (N worker processes, one thread each); an address joins an existing scheduler, whose workers
    need quadmpc installed (the FMU is sent to them) and may run several threads each (each
    thread has its own plant and controllers). Points go out in small batches (one Dask task
    each); every finished point comes back at once as an event, so rows are appended point by
    point. A point's timeout is enforced inside its co-simulation loop; a point hung beyond that
    (inside C code) is cut here: its batch cancelled, its worker restarted, the batch's points
    not yet flown sent again. A worker that dies costs the point it was flying (crashed); a
    scheduler that goes away, or a cluster left without workers for `wait` seconds, ends the
    run with SweepStopped (every row written is kept; the same call resumes)."""

    def __init__(
        self,
        address: str,
        workers: int,
        batch: int | None = None,
        wait: float = WORKER_WAIT,
        log: Callable[[str], None] | None = None,
    ):
        if batch is not None and batch < 1:
            raise ValueError(f"batch = {batch}: need at least 1 point per Dask task")
        if not 0 <= wait <= MAX_TIMEOUT:
            raise ValueError(f"wait = {wait!r}: allowed [0, {MAX_TIMEOUT:g}] s")
        self.address, self.n, self.batch, self.wait = address, workers, batch, wait
        self.log = log or (lambda msg: None)

    def run(self, tasks: list[dict], on_row: Callable[[dict], None], stats: SweepStats) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise RuntimeError('--dask needs the optional extra: pip install -e ".[dask]"') from None

        t0 = time.perf_counter()
        cluster = client = None
        where = self.address
        import dask

        try:
            with _child_env(one_thread_env()), dask.config.set({**QUIET_WORKERS, **LOCAL_SCHEDULER}):
                if self.address == "local":
                    cluster = LocalCluster(
                        n_workers=self.n,
                        threads_per_worker=1,
                        processes=True,
                        host="127.0.0.1",
                        dashboard_address="127.0.0.1:0",
                        env=one_thread_env(),
                        silence_logs=logging.ERROR,
                    )
                    client = Client(cluster)
                else:
                    try:
                        client = Client(self.address, timeout=f"{CONNECT_S:g}s")
                    except (OSError, TimeoutError) as exc:
                        raise RuntimeError(f"--dask {self.address}: no Dask scheduler answers there ({exc})") from None
            where = client.scheduler.address
            self.log(f"Dask scheduler {where}, dashboard {dashboard(client)}")
            slots = self._workers(client, cluster is not None)
            stats.where = [where, *client.scheduler_info()["workers"]]
            _warm_up(client, self.log)
            sweep = _DaskSweep(client, tasks, on_row, slots, self.batch, self.wait, self.log)
            sweep.place_fmu()
            stats.startup_s = time.perf_counter() - t0
            t1, c1 = time.perf_counter(), time.process_time()
            try:
                sweep.run()
            finally:
                stats.run_s = time.perf_counter() - t1
                stats.run_cpu_s = time.process_time() - c1  # the client and, for 'local', the scheduler
        except (SweepStopped, KeyboardInterrupt):
            raise
        except Exception as exc:
            if client is not None and not connected(client):
                raise SweepStopped(lost_scheduler(where, exc)) from None
            raise
        finally:
            _close(client, cluster)

    def _workers(self, client, local: bool) -> int:
        """Wait for the workers (a LocalCluster's to start; at least one of a scheduler's, for
        up to `wait` seconds, saying so), then the number of threads they offer."""
        if local:
            try:
                client.wait_for_workers(self.n, timeout=LOCAL_START_S)
            except TimeoutError:
                raise RuntimeError(
                    f"the LocalCluster's {self.n} workers did not start within {LOCAL_START_S:g} s"
                ) from None
        else:
            wait_for_a_worker(client, self.address, self.wait, self.log)
        return max(1, sum(client.nthreads().values()))


def dashboard(client) -> str:
    """The scheduler's dashboard address (its plots need bokeh on the scheduler's host)."""
    try:
        link = client.dashboard_link
    except Exception:  # a scheduler started without its HTTP server
        link = None
    return link or "none (the scheduler serves none)"


def connected(client, settle: float = 2.0) -> bool:
    """Is the client still connected to its scheduler? Asked after an error: the client may
    need a moment to notice a closed connection (it then tries to reconnect, then closes)."""
    deadline = time.monotonic() + settle
    while True:
        comm = getattr(client, "scheduler_comm", None)
        if client.status != "running" or comm is None or comm.comm is None or comm.comm.closed():
            return False
        if time.monotonic() >= deadline:
            return True
        time.sleep(0.1)


def lost_scheduler(address: str, exc: Exception | None = None) -> str:
    why = f" ({type(exc).__name__})" if exc is not None else ""
    return f"lost the connection to the Dask scheduler {address}{why}: it stopped or is unreachable"


def wait_for_a_worker(client, address: str, wait: float, log: Callable[[str], None]) -> None:
    """Return once the scheduler has a worker; say that it waits; SweepStopped after `wait` s."""
    if client.nthreads():
        return
    log(
        f"waiting up to {wait:g} s for a Dask worker to join {address} (start one with: dask worker {address}; "
        "--dask-wait S changes the wait)"
    )
    deadline = time.monotonic() + wait
    while not client.nthreads():
        if client.status != "running":
            raise SweepStopped(lost_scheduler(address))
        if time.monotonic() >= deadline:
            raise SweepStopped(
                f"no Dask worker joined the scheduler {address} within {wait:g} s (--dask-wait): "
                f"start workers with: dask worker {address}"
            )
        time.sleep(min(0.5, max(0.0, deadline - time.monotonic())))


def _warm_up(client, log: Callable[[str], None]) -> None:
    """Every worker imports what a point needs before the clock starts; a worker that cannot
    (no quadmpc installed there) is named, and one whose native solver does not load is told
    (its parametrized points fly on DAQP: the same answers to the solver's tolerance, not to the
    last digit)."""
    try:
        info = client.run(dask_tasks.warm_up)
    except (KeyboardInterrupt, SweepStopped):
        raise
    except Exception as exc:
        if not connected(client):
            raise
        raise RuntimeError(
            f"a Dask worker cannot run the sweep ({type(exc).__name__}: {str(exc)[:160]}): every "
            'worker host needs quadmpc installed (pip install "quadmpc[dask]" from this project), '
            "the same version as here"
        ) from None
    from controller import native

    if native.available() is None:
        for address, w in info.items():
            if isinstance(w, dict) and w.get("native"):
                log(
                    f"Dask worker {address}: the native solver does not load there ({w['native']}); its "
                    'solver = "auto" points fly on DAQP (install a C compiler on that host for the same digits)'
                )


def _quietly(call, *args, **kwargs) -> None:
    """A clean-up call on a client whose scheduler may be gone: its failure changes nothing."""
    try:
        call(*args, **kwargs)
    except Exception:
        pass


def _bounded(seconds: float, call, *args, **kwargs) -> None:
    """A clean-up call that must not hold up the sweep's end (a worker too busy to answer):
    made from a thread of its own and waited for at most `seconds`."""
    t = threading.Thread(target=_quietly, args=(call, *args), kwargs=kwargs, daemon=True)
    t.start()
    t.join(seconds)


def _close(client, cluster) -> None:
    """Close the client (and a LocalCluster) within CLOSE_S each. A client whose scheduler is
    gone is still trying to reconnect: closing it cuts that short, which distributed logs as an
    error with a traceback; the sweep has already said what happened, so its logs are held."""
    if client is not None:
        lost = client.status != "running"
        before = logging.root.manager.disable
        if lost:
            logging.disable(logging.ERROR)  # for the moment of the close only
        try:
            _quietly(client.close, timeout=CLOSE_S)
        finally:
            logging.disable(before)
    if cluster is not None:
        _quietly(cluster.close, timeout=CLOSE_S)


class _DaskSweep:
    """One run_many call's points on a connected client. Everything the workers and the
    scheduler report (a batch started, a point's row, a batch finished, a worker gone) arrives
    through one queue, which the caller's thread waits on until the next hard deadline: no
    polling, and on_row is only ever called from that thread."""

    def __init__(
        self,
        client,
        tasks: list[dict],
        on_row: Callable[[dict], None],
        slots: int,
        batch: int | None,
        wait: float = WORKER_WAIT,
        log: Callable[[str], None] | None = None,
    ):
        self.client, self.tasks, self.on_row, self.slots, self.size = client, tasks, on_row, slots, batch
        self.wait, self.log = wait, log or (lambda msg: None)
        self.events: queue.Queue = queue.Queue()
        self.recorded: set = set()  # point ids with a row in the table (a rerun batch's repeats are dropped)
        self.running: dict = {}  # point id -> (time it started, worker address)
        self.batch_of: dict = {}  # point id -> key of the Dask task that holds it
        self.live: dict = {}  # task key -> (future, its points)
        self.by_id = {t["id"]: t for t in tasks}
        self.tries: dict = {}  # point id -> times its batch failed before flying any point
        self.blob = None
        self.workers: set = set(client.nthreads())  # the scheduler's workers, kept up to date by its events
        self.empty_since = None if self.workers else time.monotonic()
        self.address = client.scheduler.address

    def submit(self, batches: list[list[dict]]) -> None:
        """Send batches as Dask tasks in one message to the scheduler (one graph update)."""
        keys = [f"quadmpc-points-{b[0]['id']}-{uuid.uuid4().hex[:8]}" for b in batches]
        futs = self.client.map(dask_tasks.dask_batch, batches, keys, fmu_blob=self.blob, key=keys, pure=False)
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
        self.blob = self.client.submit(dask_tasks.fmu_bytes, data, key=f"quadmpc-fmu-{uuid.uuid4().hex[:8]}")
        self.client.replicate([self.blob])

    def run(self) -> None:
        client = self.client
        if self.blob is None:
            self.place_fmu()
        topics = {dask_tasks.START_TOPIC: "start", dask_tasks.ROW_TOPIC: "row", ALL_TOPIC: "cluster"}
        for topic, kind in topics.items():
            client.subscribe_topic(topic, lambda ev, kind=kind: self.events.put((kind, ev[1])))
        try:
            self.submit(batches(self.tasks, self.slots, self.size))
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
                elif kind == "cluster":
                    self.cluster_event(msg)
                self.cut_hung()
                self.check_cluster()
        finally:
            if client.status == "running":
                for topic in topics:
                    _quietly(client.unsubscribe_topic, topic)
                _quietly(
                    client.cancel, [f for f, _ in self.live.values()] + ([self.blob] if self.blob is not None else [])
                )
                _bounded(CLOSE_S, client.run, dask_tasks.forget_fmus)  # the FMU copies and their plants, every worker

    def wait_s(self) -> float:
        """Until the first running point passes its hard limit (at most a second)."""
        now, by_id = time.perf_counter(), self.by_id
        ends = [
            t0 + hard_limit(by_id[pid]["timeout"]) - now
            for pid, (t0, _) in self.running.items()
            if by_id[pid]["timeout"]
        ]
        return max(0.0, min([1.0, *ends]))

    def check_cluster(self) -> None:
        """End the run when the scheduler is gone, or when it has had no worker for `wait` s."""
        if self.client.status != "running":
            raise SweepStopped(lost_scheduler(self.address))
        if self.empty_since is not None and time.monotonic() - self.empty_since > self.wait:
            raise SweepStopped(
                f"the Dask scheduler {self.address} has had no worker for {self.wait:g} s "
                f"(--dask-wait): start workers with: dask worker {self.address}"
            )

    def cluster_event(self, msg) -> None:
        """A worker joined or left the scheduler (its 'all' topic)."""
        if not isinstance(msg, dict) or "worker" not in msg:
            return
        if msg.get("action") == "add-worker":
            self.workers.add(msg["worker"])
            self.empty_since = None
        elif msg.get("action") == "remove-worker":
            self.workers.discard(msg["worker"])
            if not self.workers:
                self.empty_since = time.monotonic()
                self.log(
                    f"the Dask scheduler {self.address} has no worker left; waiting up to {self.wait:g} s "
                    "for one to join (--dask-wait)"
                )
            self.lost_worker(msg["worker"], bool(msg.get("expected")))

    def lost_worker(self, address: str, expected: bool) -> None:
        """A worker left: each point it was flying is recorded as crashed (a rerun flies it again),
        and the batches that held them are cancelled (the scheduler would fly them again from
        their first point) and their points not yet flown sent again."""
        gone = [pid for pid, (_, w) in self.running.items() if w == address]
        how = "closed" if expected else "was lost (its process died or was killed)"
        why = f"its Dask worker {address} {how} while it flew this point; a rerun tries it again"
        keys = dict.fromkeys(self.batch_of[pid] for pid in gone)
        for pid in gone:
            self.record(_lost_row(self.by_id[pid], "crashed", why))
        for key in keys:
            fut, batch = self.live.pop(key, (None, []))
            if fut is None:
                continue
            _quietly(self.client.cancel, [fut])
            self.resend(batch)

    def resend(self, batch: list[dict]) -> None:
        """A new task for the points of a batch that have no row yet."""
        rest = [t for t in batch if t["id"] not in self.recorded]
        for t in rest:
            self.running.pop(t["id"], None)
        if rest:
            self.submit([rest])

    def finished(self, key: str) -> None:
        """A batch is over: its rows came as events (fetched now if any did not); a batch that
        failed (its worker died, KilledWorker) costs the point it was flying, and the points it
        never started are sent again (a batch that flew none: its first point is tried RESEND more
        times, then recorded with the batch's error). A batch cancelled by anyone but this run
        means the scheduler dropped the sweep's tasks (it lost them, or its connection): the run
        ends, recording nothing for them."""
        fut, batch = self.live.pop(key, (None, None))
        if fut is None:
            return  # cut for a hung point or a lost worker: recorded there
        if fut.status == "finished":
            if any(t["id"] not in self.recorded for t in batch):  # an event lost: the result has every row
                try:
                    rows = fut.result(timeout=CLOSE_S)
                except Exception:  # the result went with its worker: those points fly again
                    rows = []
                for row in rows:
                    self.record(row)
                self.resend(batch)
            return
        if fut.cancelled():
            raise SweepStopped(
                lost_scheduler(self.address)
                if not connected(self.client)
                else f"the Dask scheduler {self.address} cancelled the sweep's tasks (was it restarted?)"
            )
        if fut.status == "error":
            exc = fut.exception(timeout=CLOSE_S)
            why = f"dask: {type(exc).__name__}: {exc}"
        else:  # 'lost' (its result gone with its worker before it was read)
            why = f"dask: the task ended {fut.status}"
        started = [t for t in batch if t["id"] in self.running]
        for t in started:
            self.record(_lost_row(t, "crashed", why))
        rest = [t for t in batch if t["id"] not in self.recorded]
        if rest and not started:  # queued on a worker that died, or failing before its first point
            first = rest[0]["id"]
            self.tries[first] = self.tries.get(first, 0) + 1
            if self.tries[first] > RESEND:
                self.record(_lost_row(rest.pop(0), "crashed", why))
        self.resend(rest)

    def cut_hung(self) -> None:
        """A point past its hard limit (its loop did not stop itself: a hang inside C code):
        its batch is cancelled and its worker process told to exit (its nanny, where there is
        one, starts a new one; a ctypes call releases the GIL, so the worker still hears); the
        point is recorded as a timeout and the batch's points not yet flown are sent again."""
        now, by_id = time.perf_counter(), self.by_id
        for pid, (t0, worker) in list(self.running.items()):
            task = by_id[pid]
            if pid not in self.running or not task["timeout"] or now - t0 <= hard_limit(task["timeout"]):
                continue
            fut, batch = self.live.pop(self.batch_of[pid], (None, []))
            if fut is not None:
                _quietly(self.client.cancel, [fut])
            if worker in self.workers:  # (a worker already gone cannot answer: no call to wait for)
                _quietly(self.client.run, dask_tasks.end_soon, workers=[worker])
            self.record(
                _lost_row(
                    task,
                    "timeout",
                    f"timeout: no result {now - t0:.0f} s after the start "
                    f"(limit {task['timeout']:g} s); its Dask worker was ended",
                )
            )
            self.resend(batch)
