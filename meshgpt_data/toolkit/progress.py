"""Progress of the long commands on stderr: a live bar on a terminal, log lines everywhere else.

A batch job (SLURM, ``nohup``, ``> log``) has no terminal, and a live bar then prints nothing
until it ends. :class:`LineProgress` prints one plain line every ``every`` seconds instead:
done/total, models per second, ETA and the rejections by reason, plus a line for discovery and
one for the plan (what is reused, what is processed). :class:`BarProgress` draws rich's bar on a
terminal and prints the same discovery and plan lines above it. Both have the methods of
:class:`meshgpt_data.decimate.stage.ProgressHook` (the tokenize stage calls ``start(total,
done)`` and ``advance(n)``).
"""

from __future__ import annotations

import threading
import time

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
