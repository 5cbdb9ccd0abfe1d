"""SIGTERM as an exception: a batch scheduler stopping the job (or ``kill``) unwinds a command as
Ctrl-C does, so that workers stop and finished work is kept. Shared by both CLIs."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread by :func:`sigterm_stops`."""

    signum = signal.SIGTERM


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
