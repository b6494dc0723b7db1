"""The local process pool: N worker processes, each one point at a time, replaced when it dies
or hangs.

It is managed here rather than by concurrent.futures: the parent knows which point each worker
runs, so a worker that dies loses only its point (recorded as crashed and tried again by a
rerun), and a point that hangs past its timeout is cut by killing its worker (a hang inside the
FMU's C code cannot be interrupted any other way)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable
from multiprocessing.connection import Connection, wait

from cosim.sweep.tasks import SweepStats, _lost_row, hard_limit
from cosim.sweep.worker import one_thread_env

STARTUP_LIMIT = 300.0  # s for a worker process to import its modules and report ready
PREFETCH = 2  # tasks queued at each pool worker: the running one and the next


class LocalPool:
    """N worker processes (`python -m cosim.sweep.worker`: a fresh interpreter, no inherited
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
        env = {**os.environ, **one_thread_env()}  # before numpy loads in the worker
        group = {"process_group": 0} if sys.version_info >= (3, 11) else {"preexec_fn": os.setpgrp}
        proc = subprocess.Popen(
            [sys.executable, "-m", "cosim.sweep.worker", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            env=env,
            **group,
        )
        theirs.close()
        return {
            "proc": proc,
            "conn": Connection(ours.detach()),
            "sent": deque(),
            "running": False,
            "started": 0.0,
            "ready": False,
            "spawned": time.perf_counter(),
        }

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
                deadlines = [
                    s["started"] + hard_limit(s["sent"][0]["timeout"]) - now
                    for s in self.slots
                    if s["running"] and s["sent"][0]["timeout"]
                ]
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
                            on_row(
                                _lost_row(
                                    s["sent"].popleft(),
                                    "crashed",
                                    f"worker process died ({why}) while running this point; a rerun tries it again",
                                )
                            )
                        elif not s["ready"]:
                            raise RuntimeError(f"a sweep worker failed to start (exit status {code})")
                        pending.extendleft(reversed(s["sent"]))  # queued there, never started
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
                            on_row(
                                _lost_row(
                                    task,
                                    "timeout",
                                    f"timeout: no result {over:.0f} s after the start "
                                    f"(limit {task['timeout']:g} s); worker killed",
                                )
                            )
                            pending.extendleft(reversed(s["sent"]))
                            self.slots[i] = self._start()
        finally:
            stats.run_s = time.perf_counter() - (ready_at or t0)  # to the last row, not the workers' exit
            stats.run_cpu_s = time.process_time() - c0
            for s in self.slots:
                self._stop(s, kill=bool(s["sent"]))
            self.slots = []


# A point runs in a Dask worker's thread pool beside the worker's event loop, whose periodic
# callbacks need the GIL the co-simulation holds: the statistical profiler (every 10 ms) is
