"""SIGTERM as an exception: a batch scheduler stopping the job (or ``kill``) unwinds a command as
Ctrl-C does, so that workers stop and finished work is kept; and signals noted, so that a long
loop stops even when a library swallowed the exception. Shared by both CLIs."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager


class Stopped(KeyboardInterrupt):
    """A stop by signal ``signum``, unwinding as Ctrl-C does."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__()
        self.signum = signum


class Terminated(Stopped):
    """SIGTERM, raised in the main thread by :func:`sigterm_stops` (and :func:`noted_signals`)."""

    def __init__(self):
        super().__init__(signal.SIGTERM)


def _stopped(signum: int) -> Stopped:
    return Terminated() if signum == signal.SIGTERM else Stopped(signum)


@contextmanager
def sigterm_stops():
    """Turn SIGTERM into :class:`Terminated` while the block runs (main thread only: signal
    handlers cannot be set elsewhere, and the block then runs unchanged)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated()

    before = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


@contextmanager
def noted_signals():
    """Note every SIGINT / SIGTERM while the block runs, then let the handler in place act as
    before (Python's Ctrl-C, :func:`sigterm_stops`). Yields ``check``: call it at points where
    stopping is safe; it raises :class:`Stopped` (:class:`Terminated` for SIGTERM) when a
    signal came and its exception did not reach the caller (a library's ``except
    BaseException`` can swallow one), so a long loop stops at the next such point instead of
    running on. Main thread only, as signal handlers."""
    noted: list[int] = []

    def check() -> None:
        if noted:
            raise _stopped(noted[0])

    if threading.current_thread() is not threading.main_thread():
        yield check
        return
    before = {}

    def handler(signum, frame):
        noted.append(signum)
        previous = before[signum]
        if callable(previous):
            previous(signum, frame)
        elif previous != signal.SIG_IGN:
            raise _stopped(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        before[sig] = signal.signal(sig, handler)
    try:
        yield check
    finally:
        for sig, previous in before.items():
            signal.signal(sig, previous)
