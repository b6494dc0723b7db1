"""Run the points of a sweep: `run_many` on a local process pool (default) or a Dask cluster,
each finished point appended to DIR/sweep.csv at once; a rerun skips finished points.

The local pool is managed here rather than by concurrent.futures: the parent knows which
point each worker runs, so a worker that dies loses only its point (recorded as crashed and
tried again by a rerun), and a point that hangs past its timeout is cut by killing its worker
(a hang inside the FMU's C code cannot be interrupted any other way)."""
from __future__ import annotations

import json
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Callable, Iterable

from cosim.sweepfile import Point, Sweep
from cosim.sweeptable import TableWriter, finished_ids
from cosim import sweepworker
from cosim.sweepworker import one_thread_env

GRACE = 5.0  # s beyond a point's timeout before its worker is killed (the loop cuts itself first)
STARTUP_LIMIT = 300.0  # s for a worker process to import its modules and report ready
PREFETCH = 2  # tasks queued at each pool worker: the running one and the next
RESEND = 2  # more tries of the first point of a Dask task that failed before flying any
BATCH = 8  # points per Dask task at most (a worker that dies mid-batch: Dask may fly its finished points again; their rows are dropped)


def hard_limit(timeout: float) -> float:
    """When a hung point's worker is killed: the timeout plus a grace of at most GRACE."""
    return timeout + min(GRACE, max(1.0, 0.5 * timeout))


@dataclass
class SweepStats:
    """What a run_many call did: counts by status, the points it skipped, and its timing."""
    total: int = 0
    skipped: int = 0
    counts: dict = field(default_factory=dict)
    startup_s: float = 0.0      # until every worker was ready
    run_s: float = 0.0          # from then to the last row written
    run_cpu_s: float = 0.0      # CPU time of this (the coordinating) process over run_s, all its threads
    interrupted: bool = False
    where: list = field(default_factory=list)   # Dask: the scheduler's and the workers' addresses

    @property
    def done(self) -> int:
        return sum(self.counts.values())

    @property
    def failed(self) -> int:
        return sum(v for k, v in self.counts.items() if k != "completed")


def _task(p: Point, fmu_path: Path, timeout: float | None, keep_dir: Path | None) -> dict:
    return {"id": p.id, "index": p.index, "controller": p.controller, "settings": dict(p.settings), "data": p.data,
            "fmu": str(fmu_path), "timeout": timeout, "keep_dir": str(keep_dir) if keep_dir else None}


def _lost_row(task: dict, status: str, reason: str) -> dict:
    return {"id": task["id"], "index": task["index"], "controller": task["controller"], **task["settings"],
            "status": status, "stop_reason": reason}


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


class LocalPool:
    """N worker processes (`python -m cosim.sweepworker`: a fresh interpreter, no inherited
    threads or FMU handles, no re-import of the caller's main script), each running one point
    at a time and replaced when it dies or hangs. Each is in its own process group, so a
    terminal's Ctrl-C reaches only the parent, but in the parent's session, so the scheduler
    treats it like the parent and a Dask cluster."""

    def __init__(self, workers: int):
        if workers < 1:
            raise ValueError(f"workers = {workers}: need at least 1")
        self.n = workers
        self.slots: list[dict] = []

    def _start(self) -> dict:
        ours, theirs = socket.socketpair()
        env = {**os.environ, **one_thread_env()}   # before numpy loads in the worker
        group = {"process_group": 0} if sys.version_info >= (3, 11) else {"preexec_fn": os.setpgrp}
        proc = subprocess.Popen([sys.executable, "-m", "cosim.sweepworker", str(theirs.fileno())],
                                pass_fds=(theirs.fileno(),), env=env, **group)
        theirs.close()
        return {"proc": proc, "conn": Connection(ours.detach()), "sent": deque(), "running": False, "started": 0.0,
                "ready": False, "spawned": time.perf_counter()}

    def _stop(self, slot: dict, kill: bool = False) -> None:
        proc = slot["proc"]
        if not kill:
            try:
                slot["conn"].send(None)
                proc.wait(2.0)
            except (BrokenPipeError, OSError, subprocess.TimeoutExpired):
                kill = True
        if kill and proc.poll() is None:
            proc.kill()
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
        slot["conn"].close()

    def run(self, tasks: list[dict], on_row: Callable[[dict], None], stats: SweepStats) -> None:
        """Keep PREFETCH tasks queued at each worker (so it never waits for the parent between
        points); the worker reports when it starts one, so the parent always knows which point
        is running where, for the timeout and for a crash."""
        t0, c0 = time.perf_counter(), time.process_time()
        pending = deque(tasks)
        self.slots = [self._start() for _ in range(min(self.n, max(1, len(tasks))))]
        ready_at = None
        try:
            while pending or any(s["sent"] for s in self.slots):
                for s in self.slots:
                    while s["ready"] and len(s["sent"]) < PREFETCH and pending:
                        s["sent"].append(pending.popleft())
                        s["conn"].send(s["sent"][-1])
                now = time.perf_counter()
                deadlines = [s["started"] + hard_limit(s["sent"][0]["timeout"]) - now
                             for s in self.slots if s["running"] and s["sent"][0]["timeout"]]
                deadlines += [s["spawned"] + STARTUP_LIMIT - now for s in self.slots if not s["ready"]]
                ready = wait([s["conn"] for s in self.slots], timeout=max(0.0, min(deadlines)) if deadlines else None)
                for i, s in enumerate(self.slots):
                    kind = None
                    if s["conn"] in ready:
                        try:
                            kind, payload = s["conn"].recv()
                        except (EOFError, OSError):
                            kind, payload = "dead", None
                        if kind == "ready":
                            s["ready"] = True
                            if ready_at is None and all(x["ready"] for x in self.slots):
                                ready_at, c0 = time.perf_counter(), time.process_time()
                                stats.startup_s = ready_at - t0
                            continue
                        if kind == "start":
                            s["running"], s["started"] = True, time.perf_counter()
                            continue
                        if kind == "row":
                            s["sent"].popleft()
                            s["running"] = False
                            on_row(payload)
                            continue
                    if kind == "dead":  # end of file on its socket: the worker is gone
                        try:
                            code = s["proc"].wait(5.0)
                        except subprocess.TimeoutExpired:
                            s["proc"].kill()
                            code = s["proc"].wait()
                        if s["running"]:
                            why = f"signal {-code}" if code is not None and code < 0 else f"exit status {code}"
                            on_row(_lost_row(s["sent"].popleft(), "crashed",
                                             f"worker process died ({why}) while running this point; "
                                             "a rerun tries it again"))
                        elif not s["ready"]:
                            raise RuntimeError(f"a sweep worker failed to start (exit status {code})")
                        pending.extendleft(reversed(s["sent"]))   # queued there, never started
                        s["conn"].close()
                        self.slots[i] = self._start()
                        continue
                    if not s["ready"] and time.perf_counter() - s["spawned"] > STARTUP_LIMIT:
                        raise RuntimeError(f"a sweep worker did not start within {STARTUP_LIMIT:g} s")
                    if s["running"] and s["sent"][0]["timeout"]:
                        over = time.perf_counter() - s["started"]
                        if over > hard_limit(s["sent"][0]["timeout"]):
                            task = s["sent"].popleft()
                            self._stop(s, kill=True)
                            on_row(_lost_row(task, "timeout", f"timeout: no result {over:.0f} s after the start "
                                                              f"(limit {task['timeout']:g} s); worker killed"))
                            pending.extendleft(reversed(s["sent"]))
                            self.slots[i] = self._start()
        finally:
            stats.run_s = time.perf_counter() - (ready_at or t0)   # to the last row, not the workers' exit
            stats.run_cpu_s = time.process_time() - c0
            for s in self.slots:
                self._stop(s, kill=bool(s["sent"]))
            self.slots = []


# A point runs in a Dask worker's thread pool beside the worker's event loop, whose periodic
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
    runner = DaskRunner(dask, workers, dask_batch) if dask else LocalPool(workers)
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


def fmu_digest(fmu_path: str | Path) -> str:
    """SHA-256 of the FMU's contents (each member's name and bytes, not the zip's timestamps, so
    a rebuild of the same sources matches): rows of one table must come from one plant."""
    import hashlib
    import zipfile

    h = hashlib.sha256()
    try:
        with zipfile.ZipFile(fmu_path) as z:
            for name in sorted(z.namelist()):
                h.update(name.encode() + b"\0" + z.read(name))
    except zipfile.BadZipFile:
        h.update(Path(fmu_path).read_bytes())
    return h.hexdigest()


def check_same_plant(out: Path, fmu_path: Path) -> None:
    """Refuse to add rows to OUT/sweep.csv flown on another FMU than its existing rows (the
    point ids hash the settings, not the plant): ValueError naming both."""
    plan, table = out / "sweep.json", out / "sweep.csv"
    if not (plan.is_file() and table.is_file() and table.stat().st_size):
        return
    try:
        before = json.loads(plan.read_text()).get("fmu_sha256")
    except (OSError, ValueError):
        return
    if before and before != fmu_digest(fmu_path):
        raise ValueError(f"{table} holds rows flown on another FMU (sha256 {before[:12]}, now "
                         f"{fmu_digest(fmu_path)[:12]} from {fmu_path}): choose another --out to fly this one")


def write_plan(sweep: Sweep, out: Path, fmu_path: Path) -> Path:
    """OUT/sweep.json: the sweep file, its axes, every point's id and settings, the FMU (and its
    hash) and the versions it ran with."""
    from cosim.results import versions

    out.mkdir(parents=True, exist_ok=True)
    plan = {"name": sweep.name, "description": sweep.description, "source": sweep.source, "fmu": str(fmu_path),
            "fmu_sha256": fmu_digest(fmu_path), "versions": versions("daqp"), "maps": list(sweep.maps),
            "axes": [{"key": a.key, "values": list(a.values), "group": a.group} for a in sweep.axes],
            "points": [{"index": p.index, "id": p.id, "controller": p.controller, "settings": p.settings}
                       for p in sweep.points]}
    path = out / "sweep.json"
    path.write_text(json.dumps(plan, indent=1))
    return path
