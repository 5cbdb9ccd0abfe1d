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


class TaskProgress:
    """The part of ``rich.progress.Progress`` the evaluation commands use (``add_task``,
    ``advance``, ``update``, a context manager), for a log: a line when a task starts, one every
    ``every`` seconds while one runs (from a background thread), one when it completes."""

    def __init__(self, every: float = 30.0, stream=None):
        self.every = every
        self.stream = stream if stream is not None else sys.stderr
        self.tasks: list[dict] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _line(self, task: dict) -> str:
        done, total = task["completed"], task["total"]
        elapsed = time.monotonic() - task["started"]
        text = f"{task['description']}: {done:,.0f}" + (f"/{total:,.0f} ({100 * done / total:.1f}%)" if total else "")
        if total and done and done < total:
            text += f", eta {duration(elapsed * (total - done) / done)}"
        return text + f" [{duration(elapsed)}]"

    def _print(self, text: str) -> None:
        self.stream.write(text + "\n")
        self.stream.flush()

    def add_task(self, description: str, total: float | None = None, completed: float = 0, **fields) -> int:
        task = {"description": description, "total": total, "completed": completed, "started": time.monotonic(),
                "finished": False}
        with self._lock:
            self.tasks.append(task)
            self._print(self._line(task))
        return len(self.tasks) - 1

    def update(self, task_id: int, completed: float | None = None, advance: float | None = None,
               total: float | None = None, **fields) -> None:
        with self._lock:
            task = self.tasks[task_id]
            if total is not None:
                task["total"] = total
            if completed is not None:
                task["completed"] = completed
            if advance:
                task["completed"] += advance
            if task["total"] and task["completed"] >= task["total"] and not task["finished"]:
                task["finished"] = True
                self._print(self._line(task))

    def advance(self, task_id: int, advance: float = 1) -> None:
        self.update(task_id, advance=advance)

    def __enter__(self) -> "TaskProgress":
        if self.every > 0:
            self._thread = threading.Thread(target=self._tick, daemon=True, name="progress")
            self._thread.start()
        return self

    def _tick(self) -> None:
        while not self._stop.wait(self.every):
            with self._lock:
                for task in self.tasks:
                    if not task["finished"]:
                        self._print(self._line(task))

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)


def task_progress(enabled: bool, every: float = 30.0, description: str = "{task.description}"):
    """rich's progress bar on a terminal; :class:`TaskProgress` lines anywhere else; a disabled
    bar (same methods, no output) when ``enabled`` is False."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    console = Console(stderr=True)
    if enabled and not console.is_terminal:
        return TaskProgress(every)
    return Progress(TextColumn(f"[bold]{description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), console=console, disable=not enabled)
