"""What a Dask worker runs for a sweep: a batch of points with each row sent back as an event,
the FMU's copy on its host, and the clean-up at a sweep's end, at exit and after a kill.

The FMU arrives as bytes (the client's file need not be on a shared file system) and is written
to this process's own folder under the temp directory, quadmpc-worker-<pid>-XXXXXXXX/, which is
removed at the end of every sweep (with the plant instances made from it: their extraction
folders too), when the process exits, and, should the process have been killed, by the next
sweep worker on the host that finds the folder of a process that no longer exists."""

from __future__ import annotations

import atexit
import hashlib
import os
import shutil
import tempfile
import threading
from pathlib import Path

from cosim.sweep.worker import all_states, run_point

START_TOPIC = "quadmpc-sweep-start"  # Dask event: a batch's first point started on a worker (its hard timeout)
ROW_TOPIC = "quadmpc-sweep-row"  # Dask event: a point's row, and which point of its batch starts next
DIR_PREFIX = "quadmpc-worker-"

_dir: Path | None = None
_lock = threading.Lock()
_exit_hook = False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove_stale(tmp: Path) -> None:
    """Folders of sweep worker processes that no longer exist (killed: no exit hook ran)."""
    for d in tmp.glob(f"{DIR_PREFIX}*"):
        head = d.name[len(DIR_PREFIX) :].split("-", 1)[0]
        if head.isdigit() and int(head) != os.getpid() and not _alive(int(head)):
            shutil.rmtree(d, ignore_errors=True)


def own_dir() -> Path:
    """This process's folder for the FMUs sent to it (created on first use)."""
    global _dir, _exit_hook
    with _lock:
        if _dir is None or not _dir.is_dir():
            tmp = Path(tempfile.gettempdir())
            _remove_stale(tmp)
            _dir = Path(tempfile.mkdtemp(prefix=f"{DIR_PREFIX}{os.getpid()}-", dir=tmp))
            if not _exit_hook:
                atexit.register(_at_exit)
                _exit_hook = True
        return _dir


def local_fmu(blob: bytes) -> str:
    """The FMU sent by the client as a file of this process (named by its hash, written once:
    to a side file, then renamed, so no thread ever reads half of it)."""
    d = own_dir()
    path = d / f"{hashlib.sha256(blob).hexdigest()[:16]}.fmu"
    with _lock:
        if not path.is_file():
            part = path.with_name(path.name + ".part")
            part.write_bytes(blob)
            part.replace(path)
    return str(path)


def forget_fmus() -> int:
    """The end of a sweep: close the plants made from this process's FMU copies (those of idle
    threads now, a busy thread's once its point ends) and remove the folder. Returns the number
    of FMU files removed."""
    global _dir
    with _lock:
        d, _dir = _dir, None
    if d is None:
        return 0
    paths = {str(p) for p in d.glob("*.fmu")}
    for st in all_states():
        if st.busy.acquire(blocking=False):
            try:
                st.close_plants(paths)
            finally:
                st.busy.release()
        else:
            st.retired |= paths
    shutil.rmtree(d, ignore_errors=True)
    return len(paths)


def _remove_files() -> None:
    """Remove the FMU copies and the plants' extraction folders without touching the instances
    (a hung point may be inside one): the process is about to end."""
    for st in all_states():
        for p in list(st.plants.values()):
            folder = getattr(p, "_unzipdir", None)
            if folder:
                shutil.rmtree(folder, ignore_errors=True)
    if _dir is not None:
        shutil.rmtree(_dir, ignore_errors=True)


def _at_exit() -> None:
    for st in all_states():
        try:
            st.close_plants()
        except Exception:  # exiting: remove the files whatever the instances say
            pass
    _remove_files()


def end_soon() -> None:
    """End this Dask worker process a moment after answering (a point in it hung): its files
    removed first; its nanny starts a fresh process."""

    def end() -> None:
        _remove_files()
        os._exit(1)

    threading.Timer(0.2, end).start()


def warm_up() -> dict:
    """Import what a point needs, before the clock starts (as the pool's workers do), and say
    whether the controller's native solver loads here (without it, solver = "auto" flies the
    parametrized MPC on DAQP: other digits than the client's own)."""
    from controller import native
    from cosim.sweep.worker import warm_up as imports

    why = native.available()
    return {"pid": imports(), "host": os.uname().nodename, "native": None if why is None else str(why).splitlines()[0]}


def _plain(row: dict) -> dict:
    """The row with numpy scalars as Python numbers (Dask events travel as msgpack)."""
    return {k: v.item() if hasattr(v, "item") else v for k, v in row.items()}


def fmu_bytes(blob: bytes) -> bytes:
    """The FMU's bytes as a Dask task's result (recomputed from the graph if its holders die)."""
    return blob


def _cancelled(worker, key: str) -> bool:
    """Has the client cancelled this task while it runs (its worker went on with it otherwise)?"""
    try:
        ts = worker.state.tasks.get(key)
    except AttributeError:  # another distributed layout: fly the batch to its end
        return False
    return ts is not None and ts.state in ("cancelled", "released", "forgotten")


def dask_batch(tasks: list[dict], key: str, fmu_blob: bytes) -> list[dict]:
    """A few consecutive points as one Dask task (fewer scheduler round trips than a task per
    point); each row is sent to the client as an event the moment its point is done, so the
    table grows point by point and a worker that dies loses only the point it was flying. Each
    thread of the worker keeps its own plant and controllers between tasks; the FMU travels with
    the tasks, so a remote worker needs no shared file system. `key` (the task's own) tags the
    events, so the client can tell a rerun's from the current task's; a batch the client
    cancelled stops before its next point."""
    from distributed import get_worker

    worker = get_worker()
    fmu = local_fmu(fmu_blob)
    worker.log_event(START_TOPIC, {"id": tasks[0]["id"], "worker": worker.address, "key": key})
    rows = []
    for i, task in enumerate(tasks):
        if i and _cancelled(worker, key):
            break
        rows.append(_plain(run_point({**task, "fmu": fmu})))
        nxt = tasks[i + 1]["id"] if i + 1 < len(tasks) else None
        worker.log_event(ROW_TOPIC, {"row": rows[-1], "next": nxt, "worker": worker.address, "key": key})
    return rows
