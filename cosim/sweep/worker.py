"""What a sweep worker does with one point: keep its plant FMU instance (fmi2Reset between
points), reuse a controller whose settings did not change, fly the point, return its table row.

This module imports nothing numeric at the top, so a pool worker can pin the BLAS/OpenMP
thread pools to one thread before numpy loads (two workers on two cores must not each start
a pool of threads).

What a Dask worker runs around this (the FMU's copy, batches, events) is cosim.sweep.dask_tasks.

Test-only hooks, read by the worker only and never set in normal use:
QUADMPC_SWEEP_TEST_HANG=<point id>[,<id>...] makes that point sleep for an hour (a hang the timeout
must cut); QUADMPC_SWEEP_TEST_KILL=<point id>[,...] makes the worker SIGKILL itself 0.2 s into that
point; with QUADMPC_SWEEP_TEST_ONCE=<dir> each fires only the first time (a marker file in dir)."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from collections import OrderedDict

THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)
HANG_ENV, KILL_ENV, ONCE_ENV = "QUADMPC_SWEEP_TEST_HANG", "QUADMPC_SWEEP_TEST_KILL", "QUADMPC_SWEEP_TEST_ONCE"
CONTROLLER_CACHE = 4  # controllers kept per worker (least recently used dropped)


def one_thread_env() -> dict[str, str]:
    return {k: "1" for k in THREAD_ENV}


class PointTimeout(Exception):
    """The point ran past its timeout (raised inside the master loop, which records it)."""


class _Worker:
    """One thread's state: one plant instance per FMU path and a small controller cache. A Dask
    worker runs a task in each of its threads at once (two by default on two cores), and an FMU
    instance or a controller (its QP workspace, its warm start) must never serve two points in
    flight, so every thread has its own (see `state`)."""

    def __init__(self):
        self.plants: dict = {}
        self.controllers: OrderedDict = OrderedDict()
        self.busy = threading.Lock()  # held while a point flies (so a clean-up never closes a plant in use)
        self.retired: set = set()  # FMU paths whose plants are closed once the running point ends

    def controller(self, scenario, kind: str, fmu_path: str):
        """The cached controller for these settings, or a new one (the QP build is the costly part)."""
        from cosim.build import build_controller

        key = controller_key(scenario.raw, kind, fmu_path)
        if key in self.controllers:
            self.controllers.move_to_end(key)
            return self.controllers[key], True
        with _BUILD_LOCK:
            setup = build_controller(scenario, kind, fmu_path)
        self.controllers[key] = setup
        while len(self.controllers) > CONTROLLER_CACHE:
            self.controllers.popitem(last=False)
        return setup, False

    def plant(self, scenario, fmu_path: str):
        """The loaded plant, reset to the point's parameters and initial state."""
        from cosim.fmu import Plant

        self.retired.discard(fmu_path)
        p = self.plants.get(fmu_path)
        if p is not None:
            try:
                p.reset(scenario.plant, scenario.initial_state)
                return p
            except Exception:  # an instance that cannot be reset is replaced
                p.close()
                del self.plants[fmu_path]
        with _BUILD_LOCK:
            p = Plant(fmu_path, parameters=scenario.plant, initial_state=scenario.initial_state)
        self.plants[fmu_path] = p
        return p

    def close_plants(self, paths=None) -> None:
        """Free the plant instances (of these FMU paths, or all) and remove their extraction folders."""
        for path in [k for k in self.plants if paths is None or k in paths]:
            self.plants.pop(path).close()


_STATES: dict[int, _Worker] = {}  # thread ident -> that thread's state
_STATES_LOCK = threading.Lock()
# Threads of one worker take turns to build a controller or load a plant: CasADi (the
# linearisation) is not safe to drive from two threads at once, and fmpy changes the process's
# working directory while it loads an FMU's library. Both take milliseconds; the flights that
# follow run side by side.
_BUILD_LOCK = threading.Lock()


def state() -> _Worker:
    """The calling thread's worker state, created on its first point; the states of threads that
    have ended are closed then (a thread pool that shrinks leaves no FMU instance behind)."""
    me = threading.get_ident()
    st = _STATES.get(me)
    if st is None:
        with _STATES_LOCK:
            alive = {t.ident for t in threading.enumerate()}
            for gone in [k for k in _STATES if k not in alive]:
                _STATES.pop(gone).close_plants()
            st = _STATES[me] = _Worker()
    return st


def all_states() -> list[_Worker]:
    with _STATES_LOCK:
        return list(_STATES.values())


# What the plant, the references and the run length read; everything else in a scenario
# (controller, model, tau_s, and sections added later such as an estimator) keys the cache,
# so a new section can cost a rebuild but never a wrongly reused controller.
PLANT_SIDE = ("plant", "initial_state", "disturbance", "reference")
RUN_SIDE = ("name", "description", "duration", "preview")


def controller_key(data: dict, kind: str, fmu_path: str) -> str:
    """The controller-relevant settings of a scenario's TOML data, as canonical JSON."""
    rest = {k: v for k, v in data.items() if k not in PLANT_SIDE}
    if isinstance(rest.get("scenario"), dict):
        rest["scenario"] = {k: v for k, v in rest["scenario"].items() if k not in RUN_SIDE}
    return json.dumps({"kind": kind, "fmu": fmu_path, "scenario": rest}, sort_keys=True)


def _first_time(point_id: str) -> bool:
    """With QUADMPC_SWEEP_TEST_ONCE=<dir>, a hook fires once per point id (a marker file there)."""
    once = os.environ.get(ONCE_ENV)
    if not once:
        return True
    try:
        os.close(os.open(os.path.join(once, point_id), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


def _test_hooks(point_id: str) -> None:
    if point_id in os.environ.get(KILL_ENV, "").split(",") and _first_time(point_id):
        time.sleep(0.2)  # mid-point: the previous point's row has left (a Dask worker ships events every few ms)
        os.kill(os.getpid(), signal.SIGKILL)
    if point_id in os.environ.get(HANG_ENV, "").split(",") and _first_time(point_id):
        time.sleep(3600)


def _metrics(res) -> dict:
    """The summary metrics of one run as flat table cells."""
    import numpy as np

    from cosim.results import summarize
    from cosim.sweep.table import STEADY_WINDOW

    s = summarize(res, detail=False)
    row = {"steps": s["steps"], "stop_time": s["stop_time"], "wall_time": s["wall_time_s"]}
    if not len(res):
        return row
    for k in (
        "max_abs_phi_deg",
        "max_abs_theta_deg",
        "max_angle_violation_deg",
        "constraints_held",
        "min_rotor_speed",
        "max_rotor_speed",
        "max_rate_per_step",
        "soft_constraint_steps",
        "fallback_steps",
    ):
        row[k] = s[k]
    for c, v in s["rms_error"].items():
        row[f"rms_error_{c}"] = v
    last = res.t >= res.t[-1] - STEADY_WINDOW + 1e-9
    for i, c in ((0, "x"), (2, "y"), (4, "z")):
        row[f"steady_error_{c}"] = float(np.mean(res.x[last, i] - res.ref[last, "xyz".index(c)]))
        steps = s["steps_response"][c]
        if steps:
            st = [e["settling_time"] for e in steps]
            row[f"settling_time_{c}"] = float("nan") if any(v != v for v in st) else max(st)
            row[f"overshoot_{c}"] = max(e["overshoot"] for e in steps)
    row["step_time_median"] = s["step_time_s"]["median"]
    row["step_time_p99"] = s["step_time_s"]["p99"]
    row["step_time_max"] = s["step_time_s"]["max"]
    row["solve_time_median"] = s["solve_time_s"]["median"]
    return row


def _watchdog(t0: float, timeout: float):
    """A master-loop progress callback that stops the loop once the point is past its timeout."""
    deadline = t0 + timeout

    def check(k: int, n: int) -> None:
        if time.perf_counter() > deadline:
            raise PointTimeout(f"still running after {timeout:g} s (at step {k} of {n})")

    return check


def run_point(task: dict) -> dict:
    """Fly one point (task: id, index, controller, settings, data, fmu, timeout, keep_dir) and
    return its row; every failure becomes a status and a reason, never an exception. The plant
    and the controllers are the calling thread's own."""
    t0, c0 = time.perf_counter(), time.process_time()
    row = {
        "id": task["id"],
        "index": task["index"],
        "controller": task["controller"],
        **task["settings"],
        "worker": f"{os.uname().nodename}:{os.getpid()}",
    }
    try:
        _test_hooks(task["id"])
        from cosim.scenario import parse_scenario

        sc = parse_scenario(task["data"], f"point {task['id']}")
        st = state()
        with st.busy:
            try:
                row.update(_fly(st, sc, task, t0))
            finally:
                if st.retired:  # a sweep ended meanwhile and asked for its plants to be closed
                    st.close_plants(st.retired)
                    st.retired.clear()
    except Exception as exc:
        row["status"], row["stop_reason"] = "error", f"{type(exc).__name__}: {exc}"
        row["verdict"] = "stopped"
    row["point_time"] = time.perf_counter() - t0
    row["point_cpu"] = time.process_time() - c0  # all threads of the worker: below point_time when it waits for a core
    return row


def _fly(st: _Worker, sc, task: dict, t0: float) -> dict:
    """The point's metrics, status and stop reason, flown with this thread's plant and controller."""
    from cosim.master import MasterAlgorithm

    setup, _ = st.controller(sc, task["controller"], task["fmu"])
    plant = st.plant(sc, task["fmu"])
    timeout = task.get("timeout")
    progress = _watchdog(t0, timeout) if timeout else None
    loop = getattr(setup, "controller", None) or setup.mpc  # what run_scenario flies (a wrapper, or the MPC)
    res = MasterAlgorithm(plant, loop, sc, name=task["controller"], estimator=setup.estimator, progress=progress).run()
    row = _metrics(res)
    from cosim.results import verdict

    row["verdict"] = verdict(res)[0]  # completed, completed with violations, lost, stopped
    if res.completed:
        row["status"], row["stop_reason"] = "completed", "completed"
    elif res.stop_reason.startswith(PointTimeout.__name__):
        row["status"], row["stop_reason"] = "timeout", f"timeout: {res.stop_reason.split(': ', 1)[1]}"
    else:
        row["status"], row["stop_reason"] = "stopped", res.stop_reason
    if task.get("keep_dir"):
        from pathlib import Path

        from cosim.results import write_results

        write_results([res], Path(task["keep_dir"]) / task["id"], Path(task["fmu"]))
    return row


def pool_main(conn) -> None:
    """A process-pool worker: one thread per BLAS, Ctrl-C left to the parent; run each task
    received on `conn` and send its row back; None ends the worker."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.update(one_thread_env())  # also set by the parent: before numpy is imported here
    try:
        conn.send(("ready", warm_up()))
        while True:
            task = conn.recv()
            if task is None:
                break
            conn.send(("start", task["id"]))
            conn.send(("row", run_point(task)))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass
    finally:
        for st in all_states():
            st.close_plants()
        sys.stdout.flush()


def warm_up() -> int:
    """Import what a point needs (a pool worker does this before it reports ready)."""
    import cosim.build  # noqa: F401  (loaded now rather than during the first point)
    import cosim.master  # noqa: F401
    import cosim.results  # noqa: F401

    return os.getpid()


if __name__ == "__main__":  # started by cosim.sweep.LocalPool with the socket's descriptor
    from multiprocessing.connection import Connection

    from cosim.sweep.worker import pool_main as _pool_main  # the importable module's state, not __main__'s

    _pool_main(Connection(int(sys.argv[1])))
