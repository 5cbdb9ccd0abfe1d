"""Which sampler should `meshgpt-model sample` use by default? Every candidate draws the same number
of meshes from the same trained GPT run, through the CLI, and is scored against the test split by
`evaluate generation` (validity, structure, COV / MMD / 1-NNA over valid samples and over all);
the face counts are compared with the test split's. One JSON object per sampler, one per line.

    python bench/sampler_sweep.py RUN --data TOKENIZED --out DIR [--num N] [--only NAME ...]

The candidates (the CLI options each adds to `sample`):
  ancestral     --beam 0 --temperature 1                 plain sampling, temperature 1
  authors-topp  --beam 0 --top-k 200 --top-p 0.95 --temperature 1   the authors' sampling
  t0.7          --beam 0 --temperature 0.7
  t0.5          --beam 0 --temperature 0.5               the CLI's default
  t0.3          --beam 0 --temperature 0.3
  t0.5-topp     --beam 0 --temperature 0.5 --top-p 0.95
  beam-gumbel   --beam 6 --temperature 1                 beam search with Gumbel noise on the kept beams
  beam-prompted --beam 6 --temperature 0 --prompt-from DATA   the authors' inference: each mesh
                prompted with the first 4 faces of a random training shape (conditional, not
                unconditional: its figures are reported, it is not a candidate for the default)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

SAMPLERS = {  # every option given, so that the CLI's defaults do not change what a name means
    "ancestral": ["--beam", "0", "--temperature", "1"],
    "authors-topp": ["--beam", "0", "--top-k", "200", "--top-p", "0.95", "--temperature", "1"],
    "t0.7": ["--beam", "0", "--temperature", "0.7"],
    "t0.5": ["--beam", "0", "--temperature", "0.5"],
    "t0.3": ["--beam", "0", "--temperature", "0.3"],
    "t0.5-topp": ["--beam", "0", "--temperature", "0.5", "--top-p", "0.95"],
    "beam-gumbel": ["--beam", "6", "--temperature", "1"],
    "beam-prompted": ["--beam", "6", "--temperature", "0", "--prompt-from", "{data}"],
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="a trained GPT run")
    p.add_argument("--data", type=Path, required=True, help="its tokenized dataset (test split = reference)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--num", type=int, default=0, help="meshes per sampler (0: as many as the test split)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", nargs="*", default=None, choices=sorted(SAMPLERS))
    args = p.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    import numpy as np

    from meshgpt_data.formats.tokenized import TokenizedDataset

    test = TokenizedDataset(args.data, split="test")
    num = args.num or len(test)
    test_faces = np.array([len(m.faces) for m in test])
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    for name in args.only or SAMPLERS:
        folder = args.out / name
        options = [o.replace("{data}", str(args.data)) for o in SAMPLERS[name]]
        start = time.perf_counter()
        subprocess.run(["meshgpt-model", "sample", str(args.run), "--out", str(folder), "--num", str(num),
                        "--seed", str(args.seed), "--device", "cpu", *options], check=True, env=env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        seconds = time.perf_counter() - start
        r = subprocess.run(["meshgpt-model", "evaluate", "generation", "--samples", str(folder), "--reference",
                            str(args.data), "--split", "test", "--device", "cpu", "--json"], check=True, env=env,
                           capture_output=True, text=True)
        g = json.loads(r.stdout)
        s = g["structure"]["generated"]
        faces = np.array([json.loads(line)["structure"]["faces"] for line in (folder / "manifest.jsonl").read_text().splitlines()])
        valid = g.get("valid") or {}
        print(json.dumps({
            "sampler": name, "options": options, "samples": num, "seconds_sampling": round(seconds, 1),
            "valid_share": s["valid_share"], "reasons": s["reasons"],
            "manifold_edge_share_median": (s.get("manifold_edge_share") or {}).get("median"),
            "faces_median": float(np.median(faces)), "test_faces_median": float(np.median(test_faces)),
            "faces_mean": float(faces.mean()), "test_faces_mean": float(test_faces.mean()),
            "valid_cov": valid.get("cov"), "valid_mmd": valid.get("mmd"), "valid_1nna": valid.get("1nna"),
            "all_cov": g["cov"], "all_mmd": g["mmd"], "all_1nna": g["1nna"],
        }), flush=True)


if __name__ == "__main__":
    main()
