"""Progress of the long model commands (train, sample, complete) on stderr.

On a terminal one live line is redrawn twice a second; anywhere else (a log file, ``nohup``, a
batch job, a pipe) one plain line is printed every ``every`` seconds, from a background thread so
that a line comes even while a long step or a long mesh is under way, plus one at the start and
one at the end. Events (a mesh written, a warning) are printed as lines of their own in both
modes. The line itself comes from a ``describe()`` callable, read whenever a line is due.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable

from meshgpt_data.toolkit.progress import duration

__all__ = ["Ticker", "duration"]


class Ticker:
    """``with Ticker(describe, every=30): ...``; :meth:`note` prints an event line.

    ``enabled`` False prints nothing but the notes; ``terminal`` (default: whether stderr is a
    terminal) picks the live line over log lines; ``every`` 0 prints only the first and the last
    line without a terminal."""

    def __init__(self, describe: Callable[[], str], every: float = 30.0, enabled: bool = True,
                 terminal: bool | None = None, stream=None):
        self.describe = describe
        self.every = every
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.terminal = bool(getattr(self.stream, "isatty", lambda: False)()) if terminal is None else terminal
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._live = False  # a live line is drawn and must be cleared before other output
        self.started = time.monotonic()

    # -- output ----------------------------------------------------------------------------------
    def _line(self) -> str:
        try:
            return self.describe()
        except Exception as e:  # a display problem must never stop the work
            return f"(progress unavailable: {e})"

    def _write(self, text: str) -> None:
        self.stream.write(text)
        self.stream.flush()

    def _draw(self) -> None:
        with self._lock:
            if self.terminal:
                self._write("\r\x1b[2K" + self._line()[: self._width()])
                self._live = True
            else:
                self._write(self._line() + "\n")

    def _width(self) -> int:
        import shutil

        return max(20, shutil.get_terminal_size((100, 20)).columns - 1)

    def note(self, text: str) -> None:
        """An event line (printed even when progress is off)."""
        with self._lock:
            if self._live:
                self._write("\r\x1b[2K")
                self._live = False
            self._write(text + "\n")
        if self.enabled and self.terminal and self._thread is not None:
            self._draw()

    # -- lifetime --------------------------------------------------------------------------------
    def __enter__(self) -> "Ticker":
        self.started = time.monotonic()
        if self.enabled:
            self._draw()
            period = 0.5 if self.terminal else self.every
            if period > 0:
                self._thread = threading.Thread(target=self._tick, args=(period,), daemon=True, name="progress")
                self._thread.start()
        return self

    def _tick(self, period: float) -> None:
        while not self._stop.wait(period):
            self._draw()

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        if self.enabled:
            with self._lock:
                if self.terminal:
                    self._write("\r\x1b[2K" + self._line()[: self._width()] + "\n")
                    self._live = False
                else:
                    self._write(self._line() + "\n")

    def elapsed(self) -> float:
        return time.monotonic() - self.started
