"""``meshgpt-data stats``: histograms of a dataset's meshes per category, as one PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .info import mesh_table


def plot_stats(path: str | Path, out_png: str | Path) -> Path:
    """Histograms per category: faces and vertices per mesh, chosen angle, Hausdorff distance,
    and source faces against selected faces (log-log scatter). Writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = mesh_table(path)
    cats = sorted(set(t["category"].tolist()))
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    panels = [
        ("faces", "faces per mesh (selected variant)", axes[0, 0]),
        ("vertices", "vertices per mesh (selected variant)", axes[0, 1]),
        ("angle", "chosen dissolve angle (degrees; 0 = original)", axes[0, 2]),
        ("hausdorff", "Hausdorff distance of the selection", axes[1, 0]),
    ]
    for key, title, ax in panels:
        values = t[key]
        bins = np.histogram_bin_edges(values, bins=30) if len(values) else 10
        for c in cats:
            ax.hist(values[t["category"] == c], bins=bins, alpha=0.55, label=c)
        ax.set_title(title)
        ax.set_ylabel("models")
    ax = axes[1, 1]
    for c in cats:
        m = t["category"] == c
        ax.scatter(t["source_faces"][m], t["faces"][m], s=12, alpha=0.7, label=c)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("faces before decimation (source)")
    ax.set_ylabel("faces after (selected)")
    ax.set_title("faces before vs after decimation")
    ax = axes[1, 2]
    ax.hist(t["all_faces"], bins=30, color="gray")
    ax.set_title("faces per stored mesh (all variants)")
    for ax in axes.flat[:5]:
        if cats:
            ax.legend(fontsize=8)
    fig.suptitle(f"{Path(path).name}: {len(t['id'])} models")
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
    return out_png
