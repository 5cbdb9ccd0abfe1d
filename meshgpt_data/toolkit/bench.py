"""Benchmark of the decimate stage against the bare Blender dissolve sweep on the same meshes.

Two measurements, both printed as they were seen:

1. Per model, in one worker process: the bare sweep (``dissolve.dissolve_sweep`` over every
   angle, arrays out, nothing else) against the whole per-model stage
   (:func:`meshgpt_data.decimate.process.process_model`: read, clean, sweep, clean and de-duplicate the
   variants, Hausdorff, selection), with the stage split into its steps.
2. End to end: ``decimate_tree`` wall time for each worker count (process start, staging and
   shard writing included), and its speed-up.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..decimate.config import DecimateConfig
from ..decimate.discovery import ModelEntry, discover


@dataclass
class ModelTiming:
    id: str
    faces: int
    kept: bool
    sweep: float
    stage: float
    steps: dict[str, float]


@dataclass
class BenchReport:
    source: str
    models: list[ModelTiming]
    end_to_end: dict[int, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        sweep = sum(m.sweep for m in self.models)
        stage = sum(m.stage for m in self.models)
        steps: dict[str, float] = {}
        for m in self.models:
            for k, v in m.steps.items():
                steps[k] = steps.get(k, 0.0) + v
        one = self.end_to_end.get(1)
        return {
            "source": self.source,
            "models": len(self.models),
            "source_faces_median": statistics.median(m.faces for m in self.models) if self.models else 0,
            "bare_sweep_s": round(sweep, 3),
            "stage_s": round(stage, 3),
            "stage_over_sweep": round(stage / sweep, 3) if sweep else None,
            "stage_steps_s": {k: round(v, 3) for k, v in steps.items()},
            "end_to_end_s": {str(k): round(v, 3) for k, v in self.end_to_end.items()},
            "end_to_end_1_worker_over_sweep": round(one / sweep, 3) if one and sweep else None,
            "speedup": {
                str(k): round(one / v, 3) for k, v in self.end_to_end.items() if one and v
            },
            "per_model": [
                {
                    "id": m.id,
                    "faces": m.faces,
                    "kept": m.kept,
                    "sweep_s": round(m.sweep, 4),
                    "stage_s": round(m.stage, 4),
                }
                for m in self.models
            ],
        }


def _time_models(entries: list[ModelEntry], root: str, config: DecimateConfig) -> list[ModelTiming]:
    """Runs inside a worker process (bpy and pymeshlab loaded by the worker initializer)."""
    from ..blender import dissolve
    from ..decimate.process import process_model
    from ..mesh.reading import load_clean_mesh

    timings = []
    for entry in entries:
        if entry.problem:
            continue
        try:
            v, f, _ = load_clean_mesh(
                Path(root) / entry.path, config.up_axis, config.weld_tolerance, config.min_face_area
            )
        except Exception:
            continue  # unreadable input: nothing to compare
        t = time.perf_counter()
        for _ in dissolve.dissolve_sweep(
            v.astype("float32"), f.astype("int32"), config.angles, config.delimit,
            config.use_dissolve_boundaries, config.quad_method, config.ngon_method,
        ):
            pass
        sweep = time.perf_counter() - t
        t = time.perf_counter()
        result = process_model(entry, root, config)
        stage = time.perf_counter() - t
        steps = dict(result.timings)
        steps["other"] = stage - sum(steps.values())
        timings.append(ModelTiming(entry.id, int(len(f)), result.kept, sweep, stage, steps))
    return timings


def default_bench_tree(directory: Path, count: int = 3) -> Path:
    """The sample tree plus pymeshlab's real meshes (airplane, bone, cow, bunny10k) in one folder."""
    import pymeshlab

    from .sample import write_sample_tree

    root = directory / "bench-src"
    write_sample_tree(root / "sample", count=count, seed=0)
    real = Path(pymeshlab.__file__).parent / "tests" / "sample_meshes"
    (root / "real").mkdir(parents=True, exist_ok=True)
    for name in ("airplane.obj", "bone.ply", "cow.obj", "bunny10k_textured.obj"):
        if (real / name).is_file():
            shutil.copy(real / name, root / "real" / name)
    return root


def run_benchmark(
    source: str | Path | None = None,
    workers: tuple[int, ...] = (1, 2),
    config: DecimateConfig = DecimateConfig(),
    limit: int = 0,
) -> BenchReport:
    from ..decimate.stage import decimate_tree
    from ..decimate.worker import make_pool

    with tempfile.TemporaryDirectory(prefix="meshgpt-bench-") as tmp:
        root = Path(source) if source else default_bench_tree(Path(tmp))
        # The default tree (sample/ + real/) is read as a plain folder of mesh files.
        entries = discover(root)
        if limit:
            entries = entries[:limit]
        pool = make_pool(1, None)
        try:
            models = pool.schedule(_time_models, args=(entries, str(root), config)).result()
        finally:
            pool.stop()
            pool.join()
        report = BenchReport(str(root) if source else "sample tree + pymeshlab meshes", models)
        run_config = DecimateConfig(**{**config.__dict__, "limit": limit})
        for n in workers:
            out = Path(tmp) / f"out-{n}"
            t = time.perf_counter()
            decimate_tree(root, out, run_config, workers=n)
            report.end_to_end[n] = time.perf_counter() - t
            shutil.rmtree(out, ignore_errors=True)
    return report
