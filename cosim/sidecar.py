"""A forked helper process for `quadmpc run`: it flies one controller while the parent flies the
other, then loads matplotlib and waits to draw the figures, so on 2 cores the plotting library's
import and the shorter run hide behind the longer run. Results come back pickled over a pipe; the
parent writes every file, so the outputs are those of a run one after the other."""

from __future__ import annotations

import os
import pickle
import signal
import sys
import traceback
from collections.abc import Callable

# what the child sends back about its run: ("ok", RunResult), ("interrupted", RunResult | None) or
# ("error", one-line description, traceback text)


class SidecarError(Exception):
    """The child's run failed outside its loop; the message is the child's, `log` its traceback."""

    def __init__(self, message: str, log: str):
        super().__init__(message)
        self.log = log


class SidecarInterrupted(KeyboardInterrupt):
    """The child's run was interrupted (Ctrl-C reaches every process of the terminal's group)."""


def _read_all(fd: int) -> bytes:
    chunks = []
    while True:
        b = os.read(fd, 1 << 20)
        if not b:
            return b"".join(chunks)
        chunks.append(b)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


class Sidecar:
    """Fork now; the child calls `fly()` (returning a RunResult), sends the result, runs
    `prepare()` (e.g. importing matplotlib) and waits for `draw(job)`'s job: `drawer(**job)`.
    With fly = None the child only prepares and draws (one controller: matplotlib loads meanwhile)."""

    def __init__(
        self,
        fly: Callable[[], object] | None,
        prepare: Callable[[], None] | None = None,
        drawer: Callable[..., object] | None = None,
    ):
        res_r, res_w = os.pipe()  # child -> parent: the pickled outcome of the run
        job_r, job_w = os.pipe()  # parent -> child: the pickled figure job, or EOF for none
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            os.close(res_r)
            os.close(job_w)
            self._child(fly, prepare, drawer, res_w, job_r)  # never returns
        os.close(res_w)
        os.close(job_r)
        if fly is None:  # nothing will come back but the exit status
            os.close(res_r)
            res_r = -1
        self.pid, self._res, self._job = pid, res_r, job_w
        self._status: int | None = None

    @staticmethod
    def _child(fly, prepare, drawer, res_w: int, job_r: int) -> None:
        """Run, report, wait, draw; leave by os._exit only (no parent cleanup runs twice):
        status 0 = drew (or was not asked to), 1 = failed."""
        code = 1
        try:
            from cosim import interrupts

            if fly is None:
                os.close(res_w)
                if prepare is not None:
                    with interrupts.held():  # a signal during the import: at its end, not inside it
                        prepare()
                job = _read_all(job_r)
                if job and drawer is not None:
                    drawer(**pickle.loads(job))
                os._exit(0)
            try:
                outcome = ("ok", fly())
                if interrupts.received() is not None:
                    outcome = ("interrupted", outcome[1])
            except KeyboardInterrupt:
                outcome = ("interrupted", None)
            except Exception as exc:
                outcome = ("error", f"{type(exc).__name__}: {exc}", traceback.format_exc())
            data = pickle.dumps(outcome, protocol=pickle.HIGHEST_PROTOCOL)
            if outcome[0] == "ok" and prepare is not None:
                with interrupts.held():  # before sending: the parent is still flying
                    prepare()
            _write_all(res_w, data)
            os.close(res_w)
            job = _read_all(job_r)
            if job and drawer is not None:
                drawer(**pickle.loads(job))
            code = 0
        except BaseException:  # a broken pipe (the parent gave up) or a failed figure
            code = 1
        finally:
            os._exit(code)

    def result(self):
        """The child's RunResult; SidecarError if its run failed, SidecarInterrupted (carrying the
        partial result as args[0], or None) if a signal stopped it."""
        data = _read_all(self._res)
        os.close(self._res)
        self._res = -1
        if not data:
            self._wait()
            raise SidecarError(f"the helper process ended without a result (status {self._status})", "")
        outcome = pickle.loads(data)
        if outcome[0] == "error":
            raise SidecarError(outcome[1], outcome[2])
        if outcome[0] == "interrupted":
            raise SidecarInterrupted(outcome[1])
        return outcome[1]

    def draw(self, **job) -> bool:
        """Ask the child to draw; True if it did (exit status 0). If its result was never
        collected (the first run failed), the child is ended instead and this is False."""
        if self._res >= 0:  # a child blocked on sending a result nobody reads: let it go
            self.close()
            return False
        try:
            _write_all(self._job, pickle.dumps(job))
        except OSError:
            pass
        self._close_job()
        return self._wait() == 0

    def close(self) -> None:
        """End the child if it still runs (no figures wanted, or the parent was interrupted)."""
        if self._res >= 0:
            os.close(self._res)
            self._res = -1
        self._close_job()
        if self._status is None:
            try:
                if os.waitpid(self.pid, os.WNOHANG) == (0, 0):
                    os.kill(self.pid, signal.SIGTERM)
                else:
                    self._status = -1
            except ChildProcessError:
                self._status = -1
        self._wait()

    def _close_job(self) -> None:
        if self._job >= 0:
            os.close(self._job)
            self._job = -1

    def _wait(self) -> int:
        if self._status is None:
            while True:
                try:
                    _, st = os.waitpid(self.pid, 0)
                    break
                except InterruptedError:
                    continue
                except ChildProcessError:
                    st = -1
                    break
            self._status = os.waitstatus_to_exitcode(st) if st != -1 else -1
        return self._status
