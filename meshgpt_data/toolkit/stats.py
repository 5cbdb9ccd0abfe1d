"""``meshgpt-data stats``: histograms of a dataset's meshes per category, as one PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .info import mesh_table


def plot_stats(path: str | Path, out_png: str | Path) -> Path:
    """Histograms per category: faces and vertices per mesh, chosen angle, Hausdorff distance,
    and source faces against selected faces (log-log scatter). Writes a PNG."""
    import matplotlib.pyplot as plt

    fig = stats_figure(path)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
    return out_png


def stats_figure(path: str | Path):
    """The figure :func:`plot_stats` writes (matplotlib, Agg). Axes that count (models,
    meshes, faces, vertices) carry whole-number ticks only."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    whole = lambda: MaxNLocator(integer=True)  # noqa: E731  (a locator per axis)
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
        ax.yaxis.set_major_locator(whole())
        if key in ("faces", "vertices"):
            ax.xaxis.set_major_locator(whole())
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
    ax.set_ylabel("meshes")
    ax.yaxis.set_major_locator(whole())
    ax.xaxis.set_major_locator(whole())
    for ax in axes.flat[:5]:
        if cats:
            ax.legend(fontsize=8)
    fig.suptitle(f"{Path(path).name}: {len(t['id'])} models")
    fig.tight_layout()
    return fig


def run_report(path: str | Path, slowest: int = 10) -> dict:
    """Where a decimated dataset's processing time went, and what the selection rule cost.

    From the shards' ``run_records`` (per model: the seconds of each step) and ``rejections``:
    ``time_by_stage`` (seconds summed over models, per step, and their shares), the ``slowest``
    models, and ``selection``: models rejected ``too_many_faces`` by the paper's rule although a
    variant within delta had at most max_faces faces (``within_delta``), and kept models whose
    stored variants include one with fewer faces than the selected one (all stored variants are
    within delta). A tokenized dataset reports on the decimated dataset it was made from, if that
    is still at its recorded path, and adds its quantization face counts.
    """
    from ..formats import spec as fmt
    from ..formats.decimated import Shard

    path = Path(path)
    index = fmt.read_index(path)
    report: dict = {"path": str(path), "format": index["format"]}
    if index["format"] == fmt.TOKENIZED_FORMAT_NAME:
        totals = index.get("totals", {})
        faces = totals.get("faces", 0)
        report["quantization"] = {
            key: totals.get(key) for key in ("faces", "faces_distinct", "faces_zero_area", "faces_flipped", "faces_dropped")
        } | {"drop_faces": index.get("config", {}).get("drop_faces", [])}
        if faces and totals.get("faces_distinct"):
            report["quantization"]["zero_area_share"] = totals["faces_zero_area"] / totals["faces_distinct"]
            report["quantization"]["flipped_share"] = totals["faces_flipped"] / totals["faces_distinct"]
        source = Path(index.get("source", ""))
        try:
            decimated = fmt.read_index(source, fmt.FORMAT_NAME)
        except fmt.FormatError:
            report["timings"] = f"the decimated source {source} is not there: no timings"
            return report
        path, index = source, decimated
        report["decimated"] = str(source)
    stages: dict[str, float] = {}
    models: list[tuple[float, str, str]] = []
    within_delta = 0
    kept = kept_fewer = 0
    untimed = 0
    for entry in index["shards"]:
        shard = Shard(path / entry["path"])
        outcome = {r["id"]: r["reason"] for r in shard.attrs["rejections"]}
        within_delta += sum("within_delta" in r for r in shard.attrs["rejections"])
        for record in shard.attrs.get("run_records", []):
            seconds = record["seconds"]
            if "total" not in seconds:
                untimed += 1  # recorded by discovery: no worker ran
                continue
            for step, s in seconds.items():
                if step != "total":
                    stages[step] = stages.get(step, 0.0) + s
            models.append((seconds["total"], record["id"], outcome.get(record["id"], "kept")))
        a = shard.arrays
        vo = a["model_variant_offsets"]
        faces = np.diff(a["variant_face_offsets"])
        for m in range(len(vo) - 1):
            kept += 1
            own = faces[vo[m] : vo[m + 1]]
            kept_fewer += bool(len(own) > 1 and own[1:].min() < own[0])
    total = sum(s for s, _, _ in models)
    staged = sum(stages.values())
    report["time_by_stage"] = {
        step: {"seconds": round(s, 3), "share": round(s / staged, 4) if staged else 0.0}
        for step, s in sorted(stages.items(), key=lambda kv: -kv[1])
    }
    report["models_timed"] = len(models)
    report["models_without_worker"] = untimed
    report["seconds_total"] = round(total, 3)
    report["seconds_per_model_mean"] = round(total / len(models), 4) if models else None
    report["slowest"] = [
        {"id": i, "seconds": round(s, 3), "outcome": o} for s, i, o in sorted(models, reverse=True)[:slowest]
    ]
    report["selection"] = {
        "rule": index.get("config", {}).get("selection", "paper"),
        "kept": kept,
        "rejected_with_variant_within_delta_and_limit": within_delta,
        "kept_with_fewer_faces_variant_within_delta": kept_fewer,
    }
    if index.get("version", 1) < 2:
        report["timings"] = "format version 1: no per-model timings recorded"
    return report
