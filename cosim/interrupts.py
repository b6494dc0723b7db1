"""SIGINT and SIGTERM as one kind of interruption: the CLI turns both into KeyboardInterrupt
(so every `finally` and the master's partial-result path run), remembers which arrived, and
holds them off around the few steps that must not be cut in half."""

from __future__ import annotations

import contextlib
import signal
import threading

HANDLED = (signal.SIGINT, signal.SIGTERM)
EXIT_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}  # 128 + the signal number, as shells report

_active: SignalGuard | None = None


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be; its text names the signal for the run's stop reason."""


def _interruption(signum: int) -> KeyboardInterrupt:
    return Terminated("SIGTERM") if signum == signal.SIGTERM else KeyboardInterrupt("SIGINT")


class SignalGuard:
    """While active, SIGINT raises KeyboardInterrupt and SIGTERM raises Terminated (inside a
    `held()` section: at its end); `received` is the first signal seen. The previous handlers
    are restored on exit."""

    def __init__(self):
        self.received: int | None = None
        self.pending: int | None = None
        self.holding = 0
        self._previous: dict = {}
        self._outer: SignalGuard | None = None

    def _handle(self, signum, frame):
        if self.received is None:
            self.received = signum
        if self.holding:
            self.pending = signum
            return
        raise _interruption(signum)

    def __enter__(self) -> SignalGuard:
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
    """A short critical section (creating or removing a temporary folder, writing a result file):
    a SIGINT or SIGTERM arriving meanwhile is raised at its end. Python runs signal handlers in
    the main thread whichever thread the signal hits, so this holds in threaded processes too;
    without an active guard (library use) it does nothing."""
    guard = _active
    if guard is None:
        yield
        return
    guard.holding += 1
    try:
        yield
    finally:
        guard.holding -= 1
        if not guard.holding and guard.pending is not None:
            signum, guard.pending = guard.pending, None
            raise _interruption(signum)
