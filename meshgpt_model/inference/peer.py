"""meshgpt-pytorch's samples written as ``meshgpt-model sample`` writes ours, so the same ``evaluate``
commands score both (the micro benchmark's peer row)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from meshgpt_data.mesh.structure import MERGE_FRACTION

from .sample import Manifest, write_soup


def write_peer_samples(soups: list[np.ndarray], ended: list[bool], levels: int, out: str | Path,
                       stem: str = "sample", seconds: list[float] | None = None,
                       merge_distance: float | None = None) -> int:
    """Write meshes meshgpt-pytorch sampled as ``meshgpt-model sample`` writes ours, so the same
    ``evaluate`` commands score them: ``out/<stem>-NNNN.obj`` (:func:`~meshgpt_model.inference.sample.write_soup`) and ``out/manifest.jsonl`` with
    each mesh's structure record. ``soups``: per mesh its faces' coordinate bins ``(F, 9)``
    (the peer's decoded positions, discretized by the peer); ``ended``: whether it emitted its end
    token. Returns the number of meshes written."""
    if len(soups) != len(ended):
        raise ValueError(f"{len(soups)} meshes but {len(ended)} ended flags")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    merge = MERGE_FRACTION if merge_distance is None else merge_distance
    with Manifest(out / "manifest.jsonl") as manifest:
        for i, (soup, done) in enumerate(zip(soups, ended)):
            coords = np.asarray(soup, dtype=np.int64).reshape(-1, 9)
            if len(coords) and (coords.min() < 0 or coords.max() >= levels):
                raise ValueError(f"mesh {i}: bins outside 0..{levels - 1}")
            written = write_soup(out / f"{stem}-{i:04d}.obj", coords, levels, bool(done), merge, f"meshgpt-pytorch sample {i}")
            structure = written.pop("structure")
            rec = {**written, "ended": bool(done), "decode": "meshgpt-pytorch",
                   **({"seconds": round(float(seconds[i]), 4)} if seconds else {}), "structure": structure}
            manifest.write(rec)
    return len(soups)
