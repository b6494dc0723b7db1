"""One sweep at a time per result directory: an exclusive lock on OUT/.sweep.lock, taken before
anything in OUT is read or written (its plan, its table) and held until the figures are drawn, so
a second sweep started on the same OUT is refused before it changes a byte of the first's."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK_NAME = ".sweep.lock"


class OutBusy(RuntimeError):
    """OUT is held by another running sweep; the message names the directory and its pid."""


class OutLock:
    """`with OutLock(out):` holds OUT for this process (the operating system drops the lock when
    the process ends, however it ends: a killed sweep leaves no stale lock). The file stays
    (removing it would let two processes lock two different files); it holds the holder's pid."""

    def __init__(self, out: str | Path):
        self.out = Path(out)
        self.path = self.out / LOCK_NAME
        self._f = None

    def __enter__(self) -> OutLock:
        f = open(self.path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip()
            f.close()
            pid = f" (pid {holder})" if holder.isdigit() else ""
            raise OutBusy(
                f"{self.out}: another quadmpc sweep{pid} is writing there: wait for it to end, or choose another --out"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        self._f = f
        return self

    def __exit__(self, *exc) -> None:
        if self._f is not None:
            try:
                self._f.seek(0)
                self._f.truncate()
            except OSError:
                pass
            self._f.close()  # closing releases the lock
            self._f = None
