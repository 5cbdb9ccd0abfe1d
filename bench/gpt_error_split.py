"""Where a learned-token GPT's next-code predictions go wrong: teacher-forced argmax accuracy on
a split, by RQ level and by whether the corner's vertex appeared in an earlier face of the mesh
(its codes are then a copy of that vertex's) or is new; END apart.

    python bench/gpt_error_split.py RUN --data TOKENIZED [--split test]

Prints one JSON object: for each of "seen" and "new", per level, the accuracy and the share of
all targets; "end"; "overall" (the same figure as the run's test_token_accuracy).
"""

from __future__ import annotations

import argparse
import json


def main() -> None:
    import torch

    from meshgpt_model.nn.sequences import training_example
    from meshgpt_model.train.data import MeshTokenDataset, collate_meshes
    from meshgpt_model.train.gpt_run import MeshGPTRun

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="A GPT run on learned tokens (train gpt --tokens codes).")
    ap.add_argument("--data", required=True, help="The tokenized dataset it was trained on.")
    ap.add_argument("--split", default="test")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = MeshGPTRun.load(args.run)
    if model.gpt.config.tokens != "codes":
        ap.error(f"{args.run} is a coordinates GPT: its tokens have no RQ levels")
    depth = model.autoencoder.config.rq_depth
    data = MeshTokenDataset(args.data, split=args.split)
    right: dict = {}
    count: dict = {}
    for i in range(len(data)):
        batch = collate_meshes([data[i]])
        inputs, targets = training_example(model.sequences(batch)[0], model.gpt.config)
        if len(inputs) > model.gpt.config.context_length:
            continue  # longer than the context: not one teacher-forced pass
        with torch.no_grad():
            logits, _ = model.gpt(inputs[None], start_position=0)
        hit = (logits[0].argmax(-1) == targets).tolist()
        seen: set[int] = set()
        k = 0
        for face in batch["faces"][0][: batch["sizes"]["faces"][0]].tolist():
            for vertex in face:
                kind = "seen" if vertex in seen else "new"
                for level in range(depth):
                    key = (kind, level)
                    right[key] = right.get(key, 0) + hit[k]
                    count[key] = count.get(key, 0) + 1
                    k += 1
            seen.update(face)
        right["end"] = right.get("end", 0) + hit[k]
        count["end"] = count.get("end", 0) + 1
    total = sum(count.values())
    out = {kind: {f"level_{level + 1}": {"accuracy": right[(kind, level)] / count[(kind, level)],
                                         "share": count[(kind, level)] / total}
                  for level in range(depth) if count.get((kind, level))}
           for kind in ("seen", "new")}
    out["end"] = {"accuracy": right["end"] / count["end"], "share": count["end"] / total}
    out["overall"] = sum(right.values()) / total
    out["meshes"] = count["end"]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
