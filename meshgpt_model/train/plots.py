"""Training curves from a run's ``metrics.csv``."""

from __future__ import annotations

import csv
from pathlib import Path


def read_metrics(run: str | Path) -> dict[str, list[float]]:
    """Columns of ``RUN/metrics.csv`` as float lists (missing cells skipped per column)."""
    path = Path(run) / "metrics.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {run} a training run directory?")
    columns: dict[str, list[float]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            for k, v in row.items():
                if v not in ("", None):
                    columns.setdefault(k, []).append(float(v))
    return columns


def plot_run(run: str | Path, out_png: str | Path | None = None) -> Path:
    """Loss (log scale) and triangle accuracy against the step; writes ``RUN/curves.png`` by
    default."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = read_metrics(run)
    steps = m.get("step", [])
    losses = [k for k in m if k.endswith("loss")]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for k in losses:
        a.plot(steps[: len(m[k])], m[k], label=k)
    a.set_yscale("log")
    a.set_xlabel("step")
    a.set_title("loss")
    a.legend()
    if "triangle_accuracy" in m:
        b.plot(steps[: len(m["triangle_accuracy"])], m["triangle_accuracy"], color="tab:green")
    b.set_ylim(0, 1)
    b.set_xlabel("step")
    b.set_title("triangle accuracy")
    fig.suptitle(Path(run).name)
    fig.tight_layout()
    out = Path(out_png) if out_png else Path(run) / "curves.png"
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
