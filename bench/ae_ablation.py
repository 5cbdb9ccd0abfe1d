"""Held-out autoencoder ablations: train one configuration for a fixed number of steps on a
tokenized dataset and print its held-out curve as one JSON line.

    python bench/ae_ablation.py --data runs/mini/tokenized --out /tmp/abl/k4096 --steps 1000 \
        --set codebook_size=4096 --set 'encoder_widths=[192,192,96]'
    python bench/ae_ablation.py --data runs/mini/tokenized --out /tmp/abl/noq --steps 1000 --no-quantizer

Training is the library's (:func:`meshgpt_model.train.autoencoder_run.train_autoencoder`): the
``tiny`` training preset (or ``--preset``), augmentation on unless ``--no-augment``, evaluation
of the test split and the first training meshes (un-augmented, eval mode) every
``--eval-every`` steps and at the end. ``--set FIELD=JSON`` replaces an
:class:`~meshgpt_model.nn.autoencoder.AutoencoderConfig` field of the preset.
``--no-quantizer`` is a diagnostic, not a model: the decoder reads the per-vertex averaged encoder
features directly (no codebook, no commitment loss), an upper bound on what quantization
leaves. Runs are compared at equal steps; the seconds depend on the machine's load (the JSON
holds the load average at the end).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from pathlib import Path


def _unquantized(self, corner_features, corner_vertex_ids, vertices=None):
    """VertexResidualQuantizer._forward without the codebook: the vertex means themselves."""
    import torch

    n_faces = corner_features.shape[0]
    z, corner_to_vertex = self.vertex_means(corner_features, corner_vertex_ids, vertices)
    codes = torch.zeros(n_faces, 3, self.depth, dtype=torch.long, device=z.device)
    return z[corner_to_vertex].reshape(n_faces, 3, self.dim), codes, z.sum() * 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="A tokenized dataset with a test split.")
    ap.add_argument("--out", type=Path, required=True, help="Run directory (metrics.csv, checkpoint).")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--minutes", type=float, default=None,
                    help="Also stop after this much training wall clock (the mini benchmark's AE_MINUTES).")
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON", help="A model field of the preset.")
    ap.add_argument("--lr", type=float, default=None, help="Learning rate (default: the preset's).")
    ap.add_argument("--batch-size", type=int, default=None, help="Meshes per step (default: the preset's).")
    ap.add_argument("--schedule", choices=("constant", "cosine"), default=None, help="LR schedule (default: the preset's).")
    ap.add_argument("--min-lr", type=float, default=None, help="Cosine floor (default: the preset's).")
    ap.add_argument("--no-augment", action="store_true")
    ap.add_argument("--no-quantizer", action="store_true", help="Diagnostic: decode unquantized features.")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default).")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--precision", choices=("auto", "bf16", "fp32"), default="auto",
                    help="bf16: autocast (see --precision of train autoencoder).")
    args = ap.parse_args()

    import torch

    from meshgpt_model.nn import quantizer
    from meshgpt_model.train.autoencoder_run import train_autoencoder
    from meshgpt_model.train.config import train_config

    if args.threads:
        torch.set_num_threads(args.threads)
    options = {}
    for item in args.set:
        field, _, value = item.partition("=")
        parsed = json.loads(value)
        options[field] = tuple(parsed) if isinstance(parsed, list) else parsed
    if args.no_quantizer:
        quantizer.VertexResidualQuantizer._forward = _unquantized
    config = train_config("autoencoder", args.preset, max_steps=args.steps, time_limit=args.minutes,
                          eval_every=args.eval_every,
                          checkpoint_every=10 ** 9, seed=args.seed, lr=args.lr,
                          batch_size=args.batch_size, schedule=args.schedule, min_lr=args.min_lr, device="cpu",
                          precision=args.precision)
    start = time.perf_counter()
    trainer = train_autoencoder(args.data, args.out, args.preset, config, augment=not args.no_augment,
                                progress=False, model_options=options)
    seconds = time.perf_counter() - start
    with open(args.out / "metrics.csv") as f:
        curve = [{k: float(v) for k, v in row.items() if v} for row in csv.DictReader(f) if row.get("test_coordinate_accuracy")]
    print(json.dumps({
        "options": {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()},
        "no_quantizer": args.no_quantizer, "augment": not args.no_augment, "steps": trainer.step,
        "parameters": trainer.model.num_parameters(),
        "seconds": round(seconds, 1), "load_average": os.getloadavg()[0], "precision": args.precision,
        "curve": [{k: row[k] for k in ("step", "test_triangle_accuracy", "test_coordinate_accuracy",
                                       "train_triangle_accuracy", "train_coordinate_accuracy") if k in row}
                  for row in curve],
    }))


if __name__ == "__main__":
    main()
