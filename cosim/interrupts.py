"""SIGINT and SIGTERM as one kind of interruption: the CLI turns both into KeyboardInterrupt
(so every `finally` and the master's partial-result path run), remembers which arrived, and
holds them off around the few steps that must not be cut in half."""
from __future__ import annotations

import contextlib
import signal
import threading

HANDLED = (signal.SIGINT, signal.SIGTERM)
EXIT_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}  # 128 + the signal number, as shells report


_active: "SignalGuard | None" = None


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be; its text names the signal for the run's stop reason."""


class SignalGuard:
    """While active, SIGINT raises KeyboardInterrupt and SIGTERM raises Terminated; `received`
    is the first signal seen. The previous handlers are restored on exit."""

    def __init__(self):
        self.received: int | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame):
        if self.received is None:
            self.received = signum
        if signum == signal.SIGTERM:
            raise Terminated("SIGTERM")
        raise KeyboardInterrupt("SIGINT")

    def __enter__(self) -> "SignalGuard":
        global _active
        if threading.current_thread() is threading.main_thread():
            for s in HANDLED:
                self._previous[s] = signal.signal(s, self._handle)
        self._outer, _active = _active, self
        return self

    def __exit__(self, *exc) -> None:
        global _active
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()
        _active = self._outer

    @property
    def exit_status(self) -> int:
        return EXIT_STATUS.get(self.received, 130)


def received() -> int | None:
    """The signal the active guard has seen (None: none, or no guard is active)."""
    return _active.received if _active is not None else None


@contextlib.contextmanager
def held():
    """Block SIGINT and SIGTERM for a short critical section (creating or removing a temporary
    folder, renaming a finished file); a signal that arrives meanwhile is delivered at the end."""
    if not hasattr(signal, "pthread_sigmask"):  # not POSIX: nothing to hold
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, HANDLED)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
