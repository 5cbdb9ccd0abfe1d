"""Where a codes-GPT training step spends its time on the user's path: the augmentation (dataset
item + collate), the frozen encoder (one mesh at a time, as a cold code cache does, or the whole
batch at once), and the GPT's forward + backward + AdamW step. Prints one JSON.

    python bench/gpt_step_profile.py --data DATA --autoencoder AE_RUN [--batches 6] [--threads 2]

``gpt_step`` is the training step as it runs (examples in length groups, ``length_groups``);
``gpt_step_one_padded_batch`` the same batch padded to its longest example in one call;
``..._all_logits`` that with the output layer at every position (padding included), as before
``GPT.forward(logits=False)``.
Batches are the trainer's own: the training split, augmented, ``collate_meshes`` of
``--batch-size`` items in the dataset's epoch order. Seconds are medians over ``--batches``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from meshgpt_model.nn.autoencoder import MeshAutoencoder
from meshgpt_model.nn.gpt import GPTConfig
from meshgpt_model.train.autoencoder_run import checkpoint_of
from meshgpt_model.train.data import MeshTokenDataset, batch_item, collate_meshes
from meshgpt_model.train.gpt_run import MeshGPTRun


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True)
    parser.add_argument("--autoencoder", required=True)
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    ae = MeshAutoencoder.load(checkpoint_of(args.autoencoder), "cpu")
    run = MeshGPTRun(ae, GPTConfig.preset(args.preset).with_autoencoder(ae.config)).train()
    opt = torch.optim.AdamW(run.gpt.parameters(), lr=1e-3)
    dataset = MeshTokenDataset(args.data, split=["train"], augment=True, seed=0)
    order = dataset.epoch_order(0, 0)
    times: dict[str, list[float]] = {k: [] for k in ("augment", "encode_one_by_one", "encode_batched", "gpt_step",
                                                     "gpt_step_one_padded_batch", "gpt_step_one_padded_batch_all_logits")}
    tokens = []
    for k in range(args.batches):
        s = time.perf_counter()
        batch = collate_meshes([dataset[int(i)] for i in order[k * args.batch_size:(k + 1) * args.batch_size]])
        times["augment"].append(time.perf_counter() - s)
        with torch.no_grad():
            s = time.perf_counter()
            for b in range(len(batch["face_mask"])):
                ae.encode(collate_meshes([batch_item(batch, b)]))
            times["encode_one_by_one"].append(time.perf_counter() - s)
            s = time.perf_counter()
            ae.encode(batch)
            times["encode_batched"].append(time.perf_counter() - s)
        batch["draw"] = torch.full((len(batch["face_mask"]),), k, dtype=torch.int64)
        run.sequences(batch, cache=True)  # fills the code cache: the step below reads it
        variants = (("gpt_step", run.group_overhead, False), ("gpt_step_one_padded_batch", lambda _: 10 ** 9, False),
                    ("gpt_step_one_padded_batch_all_logits", lambda _: 10 ** 9, True))
        for name, overhead, all_logits in variants:
            run.group_overhead = overhead  # 10**9: length_groups keeps the batch whole
            if all_logits:  # the output layer at every position, padding included
                run.gpt.forward = lambda *a, **kw: type(run.gpt).forward(run.gpt, *a, **{**kw, "logits": True})
            s = time.perf_counter()
            out = run(batch)
            opt.zero_grad(set_to_none=True)
            out["loss"].backward()
            opt.step()
            times[name].append(time.perf_counter() - s)
            del run.group_overhead  # back to the method
            if all_logits:
                del run.gpt.forward
        tokens.append(out["tokens"])
    med = {k: round(statistics.median(v), 4) for k, v in times.items()}
    print(json.dumps({"seconds_median": med, "tokens_per_batch_median": statistics.median(tokens),
                      "batch_size": args.batch_size, "threads": args.threads, "batches": args.batches,
                      "gpt_step_tokens_per_s": round(statistics.median(tokens) / med["gpt_step"]),
                      "one_padded_batch_tokens_per_s": round(statistics.median(tokens) / med["gpt_step_one_padded_batch"])}))


if __name__ == "__main__":
    main()
