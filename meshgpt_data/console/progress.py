"""Progress of the long commands of both CLIs on stderr: a live bar on a terminal, log lines
everywhere else (a batch job, ``nohup``, ``> log`` has no terminal, and a live bar then prints
nothing until it ends).

The data stages (decimate, tokenize): A batch job (SLURM, ``nohup``, ``> log``) has no terminal, and a live bar then prints nothing
until it ends. :class:`LineProgress` prints one plain line every ``every`` seconds instead:
done/total, models per second, ETA and the rejections by reason, plus a line for discovery and
one for the plan (what is reused, what is processed). :class:`BarProgress` draws rich's bar on a
terminal and prints the same discovery and plan lines above it. Both have the methods of
:class:`meshgpt_data.decimate.stage.ProgressHook` (the tokenize stage calls ``start(total,
done)`` and ``advance(n)``).

The model commands (train, sample, complete): :class:`Ticker` redraws one live line twice a
second on a terminal, and anywhere else prints one plain line every ``every`` seconds from a
background thread (a line comes even while a long step or a long mesh is under way), plus one at
the start and one at the end; events (a mesh written, a warning) are lines of their own in both
modes, and the line itself comes from a ``describe()`` callable, read whenever a line is due.
Counted work (evaluation, renders): :func:`task_progress`, rich's bar on a terminal and
:class:`TaskProgress` lines elsewhere.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable

from rich.console import Console


def duration(seconds: float) -> str:
    """``"2h05m"``, ``"4m12s"``, ``"9s"``."""
    seconds = max(0, int(round(seconds)))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    if h:
        return f"{h}h{m:02d}m"
    return f"{m}m{s:02d}s" if m else f"{s}s"


def plan_text(plan: dict) -> str:
    """The one line that says what a decimate run will do."""
    parts = [
        f"{plan['models']:,} models in {plan['shards']:,} shards",
        f"{plan['reused']:,} done earlier",
        f"{plan['to_process']:,} to process ({plan['new']:,} new, {plan['changed']:,} changed, "
        f"{plan['retry']:,} retried)",
    ]
    if plan.get("recorded_problems"):
        parts.append(f"{plan['recorded_problems']:,} unreadable by discovery")
    if plan.get("removed"):
        parts.append(f"{plan['removed']:,} removed (no longer in the source)")
    if plan.get("rehashed"):
        parts.append(f"{plan['rehashed']:,} sources re-hashed (mtime changed)")
    return "; ".join(parts)


class _Counts:
    """Models done, kept and rejected (by reason), and the rate of this run's models."""

    def __init__(self, label: str):
        self.label = label
        self.total = self.done = self.kept = self.rejected = 0
        self.reasons: dict[str, int] = {}
        self.started = time.monotonic()
        self.done_at_start = 0

    def start(self, total, done, kept=0, rejected=0):
        self.total, self.done, self.kept, self.rejected = total, done, kept, rejected
        self.done_at_start = done
        self.started = time.monotonic()

    def advance(self, result=None, n: int = 1):
        self.done += n
        if result is None:
            return
        if result.kept:
            self.kept += 1
        else:
            self.rejected += 1
            self.reasons[result.reason] = self.reasons.get(result.reason, 0) + 1

    def line(self) -> str:
        elapsed = time.monotonic() - self.started
        new = self.done - self.done_at_start
        rate = new / elapsed if elapsed > 0 else 0.0
        left = self.total - self.done
        share = 100.0 * self.done / self.total if self.total else 100.0
        eta = duration(left / rate) if rate > 0 else ("0s" if left == 0 else "unknown")
        text = f"{self.label}: {self.done:,}/{self.total:,} ({share:.1f}%), {rate:.2f} models/s, eta {eta}"
        if self.kept or self.rejected:
            text += f"; kept {self.kept:,}, rejected {self.rejected:,}"
            if self.reasons:
                text += " (" + ", ".join(f"{k} {v:,}" for k, v in sorted(self.reasons.items())) + ")"
        return text + f" [{duration(elapsed)}]"


class LineProgress:
    """Plain log lines on ``console``: one every ``every`` seconds while work goes on (from a
    background thread, so a line comes even while no model finishes), one when it starts and one
    when it ends."""

    def __init__(self, console: Console, every: float = 30.0, label: str = "decimate"):
        self.console, self.every = console, every
        self.counts = _Counts(label)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._discover_t0 = None
        self._discover_last = 0.0
        self._known: dict[str, int] = {}
        self._last = ""

    def print(self, text: str) -> None:
        with self._lock:
            self._last = text
            self.console.print(text, soft_wrap=True, highlight=False, markup=False)
            self.console.file.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=5)
        if exc[0] is None and self.counts.total:
            line = self.counts.line()
            if line.rsplit(" [", 1)[0] != self._last.rsplit(" [", 1)[0]:  # not the same numbers again
                self.print(line)

    # -- discovery and plan (decimate) ----------------------------------------------------------
    def discovering(self, found: int, where: str) -> None:
        now = time.monotonic()
        if self._discover_t0 is None:
            self._discover_t0 = self._discover_last = now
            self.print("discover: walking the source tree")
        if where == "":
            self.print(f"discover: {found:,} models found [{duration(now - self._discover_t0)}]")
        elif now - self._discover_last >= self.every:
            self._discover_last = now
            self.print(f"discover: {found:,} models so far, in {where}/ [{duration(now - self._discover_t0)}]")

    def planned(self, plan: dict) -> None:
        self._known = dict(plan.get("known_rejections", {}))
        self.print("plan: " + plan_text(plan))

    # -- models ---------------------------------------------------------------------------------
    def start(self, total, done, kept=0, rejected=0):
        self.counts.start(total, done, kept, rejected)
        self.counts.reasons = dict(self._known)
        self.print(self.counts.line())
        if self.every > 0:
            self._thread = threading.Thread(target=self._tick, daemon=True, name="progress-lines")
            self._thread.start()

    def _tick(self):
        while not self._stop.wait(self.every):
            self.print(self.counts.line())

    def advance(self, result=None):
        if isinstance(result, int):  # tokenize: a number of models
            self.counts.advance(None, result)
        else:
            self.counts.advance(result)


class BarProgress(LineProgress):
    """Rich's live bar on a terminal, with kept/rejected counts and an ETA; discovery and plan
    lines are printed above it."""

    def __init__(self, console: Console, label: str = "decimate"):
        super().__init__(console, every=30.0, label=label)
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn(f"[bold]{label}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("kept [green]{task.fields[kept]}[/] rejected [red]{task.fields[rejected]}[/]"),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            console=console,
            transient=False,
        )
        self.task = None

    def print(self, text: str) -> None:
        self.progress.console.print(text, soft_wrap=True, highlight=False, markup=False)

    def __enter__(self):
        self.progress.start()
        return self

    def __exit__(self, *exc):
        self.progress.stop()

    def start(self, total, done, kept=0, rejected=0):
        self.counts.start(total, done, kept, rejected)
        self.task = self.progress.add_task(
            self.counts.label, total=total, completed=done, kept=kept, rejected=rejected
        )

    def advance(self, result=None):
        super().advance(result)
        self.progress.update(
            self.task, completed=self.counts.done, kept=self.counts.kept, rejected=self.counts.rejected
        )


def make_progress(console: Console, enabled: bool, every: float, label: str):
    """The bar on a terminal, log lines elsewhere; None when progress is off."""
    if not enabled:
        return None
    if console.is_terminal:
        return BarProgress(console, label)
    return LineProgress(console, every, label)


# -------------------------------------------------------------------------------------------------
# The model commands
# -------------------------------------------------------------------------------------------------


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
        text += "".join(f", {k} {v:,}" for k, v in task["fields"].items() if isinstance(v, (int, float)))
        return text + f" [{duration(elapsed)}]"

    def _print(self, text: str) -> None:
        self.stream.write(text + "\n")
        self.stream.flush()

    def add_task(self, description: str, total: float | None = None, completed: float = 0, **fields) -> int:
        task = {"description": description, "total": total, "completed": completed, "started": time.monotonic(),
                "finished": False, "fields": dict(fields)}
        with self._lock:
            self.tasks.append(task)
            self._print(self._line(task))
        return len(self.tasks) - 1

    def update(self, task_id: int, completed: float | None = None, advance: float | None = None,
               total: float | None = None, **fields) -> None:
        with self._lock:
            task = self.tasks[task_id]
            task["fields"].update(fields)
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


def task_progress(enabled: bool, every: float = 30.0, description: str = "{task.description}",
                  fields: str | None = None):
    """rich's progress bar on a terminal; :class:`TaskProgress` lines anywhere else; a disabled
    bar (same methods, no output) when ``enabled`` is False. ``fields``: a rich column template of
    the task's numeric fields (``"failed {task.fields[failed]}"``), shown on the bar; the log lines
    list every numeric field."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    console = Console(stderr=True)
    if enabled and not console.is_terminal:
        return TaskProgress(every)
    columns = [TextColumn(f"[bold]{description}"), BarColumn(), MofNCompleteColumn()]
    columns += [TextColumn(fields)] if fields else []
    return Progress(*columns, TimeElapsedColumn(), TimeRemainingColumn(), console=console, disable=not enabled)
