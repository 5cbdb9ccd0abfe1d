"""A run's log: ``metrics.csv`` (one row per logged step, the held-out columns last) and, where
TensorBoard is installed, its event files; the cells it writes and the rows a resumed run drops."""

from __future__ import annotations

import csv
import math
from pathlib import Path


class MetricsLog:
    """Appends rows to ``path`` (``metrics.csv``), its columns those of the first row with
    ``eval_fields`` last, or the file's own when it already has a header (a resumed run), and
    mirrors every number to TensorBoard under ``tensorboard_dir`` when TensorBoard is importable."""

    def __init__(self, path: Path, eval_fields: list[str], tensorboard_dir: Path | None = None):
        self.path, self.eval_fields = Path(path), list(eval_fields)
        self._writer: csv.DictWriter | None = None
        self._file = open(self.path, "a", newline="")
        self._tb = None
        if tensorboard_dir is not None:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(tensorboard_dir))
            except Exception:  # TensorBoard is optional
                self._tb = None

    def write(self, row: dict, step: int) -> None:
        """One row (missing columns empty, unknown ones dropped), flushed at once."""
        if self._writer is None:
            fields = [k for k in row if k not in self.eval_fields] + self.eval_fields
            if self.path.stat().st_size:  # a resumed run keeps the file's columns
                with open(self.path, newline="") as existing:
                    fields = next(csv.reader(existing), None) or fields
            self._writer = csv.DictWriter(self._file, fieldnames=fields, extrasaction="ignore")
            if self.path.stat().st_size == 0:
                self._writer.writeheader()
        self._writer.writerow({k: metric_text(row.get(k, "")) for k in self._writer.fieldnames})
        self._file.flush()
        if self._tb:
            for k, v in row.items():
                if k != "step" and v != "":
                    self._tb.add_scalar(k, v, step)

    def close(self) -> None:
        self._file.close()
        if self._tb:
            self._tb.close()


def metric_text(value) -> str | int:
    """A metrics.csv cell: integers as they are, floats with 7 significant digits (``0.0009``,
    not ``0.0009000000000000001``), empty cells empty."""
    if isinstance(value, bool) or value == "" or value is None:
        return "" if value is None else value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.7g}"
    return value


def trim_metrics(path: Path, step: int) -> None:
    """Drop the rows of ``metrics.csv`` logged after ``step`` (the checkpoint a run resumes from):
    those steps are trained again, and the file keeps one row per step in order."""
    if not path.is_file() or not path.stat().st_size:
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    keep = [r for r in body if not r or not r[0] or _as_number(r[0]) <= step]
    if len(keep) != len(body):
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            csv.writer(f).writerows([header, *keep])
        tmp.replace(path)


def _as_number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return -math.inf
