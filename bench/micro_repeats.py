"""Where a learned-token GPT's duplicate faces come from: the face pairs that decode onto the same
three positions in its samples, and how often training sequences and samples hold a pair of faces
that share two vertex tuples while their third tuples agree on the first d residual levels.

    python bench/micro_repeats.py RUN DATA [--num 105] [--seed 0] [--temperature 0.5]

RUN: a learned-token GPT run (`meshgpt-model train gpt`); DATA: its tokenized dataset (the train
split is encoded by RUN's autoencoder). The samples are drawn as `meshgpt-model sample` draws them
with the same options (batches of 8, one generator), under each sampling rule given by
``--rules`` (``free``: --allow-repeated-faces; ``exact``: --near-repeats 0; ``near1``, ``near2``),
decoded by the per-vertex rule and checked by the benchmark's validity. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def near_pairs(codes: np.ndarray, shared: int) -> int:
    """Face pairs of one sequence's ``(F, 3, D)`` codes that share two corner tuples while the
    third tuples agree on their first ``shared`` levels and differ somewhere."""
    n = 0
    for k in range(len(codes)):
        for j in range(k):
            for order in itertools.permutations(range(3)):
                a, b = codes[j][list(order)], codes[k]
                if (a[:2] == b[:2]).all() and (a[2][:shared] == b[2][:shared]).all() and (a[2] != b[2]).any():
                    n += 1
                    break
    return n


def position_repeats(codes: np.ndarray, bins: np.ndarray) -> dict:
    """Face pairs of one decoded sequence on the same three bins: how many, how far apart, whether
    their tuples are the same, and which levels differ corner by corner."""
    out = collections.Counter()
    gaps = []
    first: dict = {}
    corners = bins.reshape(-1, 3, 3)
    for k in range(len(codes)):
        key = tuple(sorted(map(tuple, corners[k].tolist())))
        if key not in first:
            first[key] = k
            continue
        j = first[key]
        out["pairs"] += 1
        gaps.append(k - j)
        at = {tuple(corners[j][c].tolist()): tuple(codes[j][c].tolist()) for c in range(3)}
        for c in range(3):
            a, b = at.get(tuple(corners[k][c].tolist())), tuple(codes[k][c].tolist())
            if a == b:
                out["corners_same_tuple"] += 1
            elif a is None:
                out["corners_unmatched"] += 1
            else:
                out["corners_differing_in_levels_" + "".join(str(int(x != y)) for x, y in zip(a, b))] += 1
        if sorted(map(tuple, codes[j].tolist())) == sorted(map(tuple, codes[k].tolist())):
            out["pairs_same_tuples"] += 1
    return {"counts": out, "gaps": gaps}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path)
    p.add_argument("data", type=Path)
    p.add_argument("--num", type=int, default=105)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--temperature", type=float, default=0.5)
    p.add_argument("--rules", default="free,exact,near1", help="comma-separated: free, exact, near1, near2")
    args = p.parse_args()
    sys.path.insert(0, str(ROOT))
    import torch

    from meshgpt_data.mesh.quantize import dequantize
    from meshgpt_data.mesh.structure import soup_structure
    from meshgpt_model.train.data import MeshTokenDataset, collate_meshes
    from meshgpt_model.inference.sample import decode_tokens
    from meshgpt_model.train.gpt_run import MeshGPTRun

    model = MeshGPTRun.load(args.run, torch.device("cpu"))
    if model.gpt.config.tokens != "codes":
        raise SystemExit(f"{args.run} is a coordinates GPT: the analysis reads learned tokens")
    per_vertex = model.per_face // 3
    report: dict = {"run": str(args.run), "levels_per_vertex": per_vertex}
    train = MeshTokenDataset(args.data, split="train")
    counts = [[0, 0] for _ in range(per_vertex)]
    with torch.no_grad():
        for i in range(0, len(train), 32):
            batch = collate_meshes([train[j] for j in range(i, min(len(train), i + 32))])
            for seq in model.sequences(batch):
                c = seq.numpy().reshape(-1, 3, per_vertex)
                for d in range(per_vertex):
                    n = near_pairs(c, d)
                    counts[d][0] += n
                    counts[d][1] += int(n > 0)
    report["train"] = {"meshes": len(train), "pairs_by_shared_levels": counts}
    end = model.gpt.config.end_token
    for rule in args.rules.split(","):
        distinct, near = {"free": (False, 0), "exact": (True, 0), "near1": (True, 1), "near2": (True, 2)}[rule]
        generator = torch.Generator().manual_seed(args.seed)
        seqs = []
        for i in range(0, args.num, 8):
            seqs += model.gpt.generate(min(8, args.num - i), 10**6, temperature=args.temperature, generator=generator,
                                       distinct_faces=distinct, near=near)
        reasons, repeats, gaps = collections.Counter(), collections.Counter(), []
        counts = [[0, 0] for _ in range(per_vertex)]
        for seq in seqs:
            tokens = seq[: seq.index(end)] if end in seq else seq
            codes = np.array(tokens[: len(tokens) // model.per_face * model.per_face]).reshape(-1, 3, per_vertex)
            bins = decode_tokens(model, seq, "vertex")
            st = soup_structure(dequantize(bins.reshape(-1, 3), model.levels).reshape(-1, 3, 3), end in seq, model.levels)
            reasons[st.get("reason") or "valid"] += 1
            r = position_repeats(codes, bins)
            repeats.update(r["counts"])
            gaps += r["gaps"]
            for d in range(per_vertex):
                n = near_pairs(codes, d)
                counts[d][0] += n
                counts[d][1] += int(n > 0)
        report[rule] = {"samples": len(seqs), "outcomes": dict(reasons), "position_repeats": dict(repeats),
                        "gaps": dict(sorted(collections.Counter(gaps).items())), "pairs_by_shared_levels": counts}
    print(json.dumps(report))


if __name__ == "__main__":
    main()
