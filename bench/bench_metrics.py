"""Time of the full shape-metric pass (MMD, COV, 1-NNA) and its extrapolation to the paper's scale.

    python bench/bench_metrics.py                       # CPU, N x N for N in 25 50 100, -> 1000 x 1000
    python bench/bench_metrics.py --device cuda --sizes 100 300 1000

For each size N, N generated and N reference clouds of 2048 points are built by sampling the
bundled sample shapes (written to a temporary folder) with different seeds, and the whole pass is
timed: surface sampling of both sets, then the three Chamfer matrices (gen x ref, gen x gen,
ref x ref: N^2 + N(N-1) pairs) and the metrics. The time per pair from the largest measured size
gives the extrapolation to the target (the pair count grows quadratically; sampling linearly).
Peak resident memory of the process is reported (ru_maxrss), with what the pass added.

``--inception-images K`` also times the FID feature pass: K renders-like 256 px PNGs through the
Inception-v3 (randomly initialised: the cost is the same as with the real weights).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def scaled_items(shapes, n: int, tag: str, rng: np.random.Generator) -> list:
    """``n`` metric items cycling through ``shapes``, each scaled per axis by U(0.8, 1.2)."""
    out = []
    for i in range(n):
        v, f = shapes[i % len(shapes)]
        out.append((f"{tag}{i}", "x", v * rng.uniform(0.8, 1.2, size=3), f))
    return out


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[25, 50, 100])
    ap.add_argument("--target", type=int, default=1000, help="N to extrapolate to (N generated x N reference)")
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--inception-images", type=int, default=0, help="also time Inception features on this many images")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    from meshgpt_data.mesh.geometry import to_canonical_frame
    from meshgpt_data.mesh.reading import load_clean_mesh
    from meshgpt_data.toolkit.sample import write_sample_tree
    from meshgpt_model.evaluate import shape_metrics as sm

    with tempfile.TemporaryDirectory() as tmp:
        write_sample_tree(Path(tmp), count=4, seed=0)
        shapes = [load_clean_mesh(p, up_axis="y")[:2] for p in sorted(Path(tmp).rglob("*.obj"))]
    shapes = [(to_canonical_frame(v, "z"), f) for v, f in shapes]
    print(f"device {args.device}, torch threads {torch.get_num_threads()}, {args.points} points, "
          f"{len(shapes)} distinct sample shapes (scaled per item)")
    base_rss = rss_mb()
    rows = []
    for n in args.sizes:
        rng = np.random.default_rng(n)

        gen_items, ref_items = scaled_items(shapes, n, "g", rng), scaled_items(shapes, n, "r", rng)
        t0 = time.perf_counter()
        gen = sm.build_point_set(gen_items, args.points, progress=False)
        ref = sm.build_point_set(ref_items, args.points, progress=False)
        t1 = time.perf_counter()
        overall, _, _ = sm.evaluate_sets(gen, ref, args.device, progress=False)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        t2 = time.perf_counter()
        pairs = n * n + n * (n - 1)
        rows.append((n, t1 - t0, t2 - t1, pairs))
        print(f"N={n:5d}: sampling {t1 - t0:7.2f} s ({1e3 * (t1 - t0) / (2 * n):.2f} ms/shape), "
              f"chamfer+metrics {t2 - t1:8.2f} s for {pairs} pairs ({1e3 * (t2 - t1) / pairs:.3f} ms/pair), "
              f"peak RSS {rss_mb():.0f} MB (+{rss_mb() - base_rss:.0f})  [mmd {overall['mmd']:.3f} cov {overall['cov']:.1f}]")
    n, ts, tc, pairs = rows[-1]
    target_pairs = args.target * args.target + args.target * (args.target - 1)
    est = ts / n * args.target + tc / pairs * target_pairs
    print(f"extrapolated to {args.target} x {args.target}: {target_pairs} pairs -> {est:.0f} s "
          f"({est / 60:.1f} min) on this device (from N={n}: {1e3 * tc / pairs:.3f} ms/pair, "
          f"{1e3 * ts / (2 * n):.2f} ms/shape sampling); point clouds take "
          f"{2 * args.target * args.points * 3 * 4 / 2**20:.0f} MB")

    if args.inception_images:
        inception_rate(args.inception_images, args.device)


def inception_rate(count: int, device: str) -> None:
    from PIL import Image

    from meshgpt_model.evaluate.fid import image_features, random_inception

    rng = np.random.default_rng(0)
    model = random_inception(0).to(device)
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for i in range(count):
            img = np.full((256, 256, 3), 255, np.uint8)
            y, x = rng.integers(0, 128, 2)
            img[y:y + 100, x:x + 100] = rng.integers(0, 255, 3)
            paths.append(Path(tmp) / f"{i}.png")
            Image.fromarray(img).save(paths[-1])
        image_features(paths[:2], model, 2, device, progress=False)  # warm-up
        t = time.perf_counter()
        image_features(paths, model, 32, device, progress=False)
        dt = time.perf_counter() - t
    print(f"inception features: {count} images of 256 px in {dt:.1f} s = {count / dt:.1f} images/s "
          f"({device}, batch 32); 8 views x 1000 meshes x 2 sets -> {16000 / (count / dt) / 60:.1f} min")


if __name__ == "__main__":
    main()
