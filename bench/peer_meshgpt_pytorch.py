"""meshgpt-pytorch (lucidrains) on our shards: the items of a tokenized dataset written for it,
and its MeshAutoencoder and MeshTransformer trained on them in its own environment.

    # 1. in this project's environment: a split's items in meshgpt-pytorch's format
    python bench/peer_meshgpt_pytorch.py export DATA --split train --out /tmp/items.npz
    # 2. in the peer's environment (bash bench/peer_venv.sh PEER): check the items against its own
    #    discretization and face graph, run one training step of each model, print a JSON line
    PEER/bin/python bench/peer_meshgpt_pytorch.py step /tmp/items.npz
    # 3. the micro benchmark's peer row (pipelines/micro_meshgpt.sh with PEER=1 runs these):
    #    train its autoencoder, then its transformer, for the given minutes on one core each,
    #    report the autoencoder's held-out triangle accuracy and sample; then, in this project's
    #    environment, write the samples as `meshgpt-model sample` writes its own
    PEER/bin/python bench/peer_meshgpt_pytorch.py train TRAIN.npz --test TEST.npz --out RUN --num 105
    python bench/peer_meshgpt_pytorch.py write-samples RUN/samples.npz --out SAMPLES

The items are :func:`meshgpt_model.train.peer.peer_item`'s: float vertices at our bin centres in
its range (-1, 1), which its ``discretize`` turns back into our bins with ``num_discrete_coors``
set to the dataset's levels; our faces in our order; face edges as its
``derive_face_edges_from_faces`` writes them. ``step`` needs numpy, torch and meshgpt-pytorch
only (not this project).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: The peer's models at the smallest size that still runs every part of them (``step``).
SMALL_AUTOENCODER = {"dim_codebook": 32, "codebook_size": 64, "num_quantizers": 2,
                     "encoder_dims_through_depth": (32, 32), "decoder_dims_through_depth": (32, 32),
                     "dim_coor_embed": 16, "dim_area_embed": 8, "dim_normal_embed": 16, "dim_angle_embed": 8}
SMALL_TRANSFORMER = {"dim": 32, "attn_depth": 1, "attn_heads": 2, "attn_dim_head": 16, "fine_attn_depth": 1,
                     "fine_attn_heads": 2, "fine_attn_dim_head": 16, "coarse_pre_gateloop_depth": 0,
                     "fine_pre_gateloop_depth": 0}


def export(args) -> None:
    """Write ``args.split``'s items (at most ``args.limit``) as ragged arrays in one npz."""
    sys.path.insert(0, str(ROOT))
    from meshgpt_model.train.peer import PeerDataset

    data = PeerDataset(args.data, split=None if args.split == "all" else args.split)
    n = min(len(data), args.limit) if args.limit else len(data)
    if n == 0:
        raise SystemExit(f"no meshes in {args.data} for split {args.split}")
    items = [data[i] for i in range(n)]
    arrays = {"levels": np.array(data.levels), "ids": np.array(data.ids[:n])}
    for key in ("vertices", "faces", "face_edges"):
        rows = [item[key].numpy() for item in items]
        arrays[key] = np.concatenate(rows)
        arrays[f"{key}_offsets"] = np.cumsum([0] + [len(r) for r in rows])
    arrays["bins"] = np.concatenate([data.dataset[i].vertices for i in range(n)]).astype(np.int64)
    np.savez(args.out, **arrays)
    print(json.dumps({"meshes": n, "levels": int(data.levels), "out": str(args.out)}))


def micro_sizes() -> tuple[dict, dict, dict]:
    """The peer at the micro benchmark's size: the widths, depths, codebook and batch sizes of
    our ``micro`` presets (:mod:`meshgpt_model.presets`, plain values, read without torch), as
    meshgpt-pytorch's ``MeshAutoencoder`` and ``MeshTransformer`` arguments, and the training
    settings; every other choice is meshgpt-pytorch's default (2 quantizers per vertex, residual
    LFQ, gateloop layers, its hierarchical coarse/fine transformer, its embeddings of area,
    normal and angle) and its trainers' learning rates, weight decay and clipping
    (``MeshAutoencoderTrainer``, ``MeshTransformerTrainer``)."""
    sys.path.insert(0, str(ROOT))
    from meshgpt_model import presets

    ae, gpt = presets.fields("autoencoder", "micro"), presets.fields("gpt", "micro")
    autoencoder = {"dim_codebook": ae["code_dim"], "codebook_size": ae["codebook_size"],
                   "encoder_dims_through_depth": tuple(ae["encoder_widths"]),
                   "decoder_dims_through_depth": tuple(ae["decoder_widths"])}
    transformer = {"dim": gpt["n_embd"], "attn_depth": gpt["n_layer"], "attn_heads": gpt["n_head"],
                   "attn_dim_head": gpt["n_embd"] // gpt["n_head"]}
    training = {"autoencoder": {"lr": 1e-4, "weight_decay": 0.0, "max_grad_norm": None,
                                "batch_size": presets.train_fields("autoencoder", "micro")["batch_size"]},
                "transformer": {"lr": 2e-4, "weight_decay": 0.0, "max_grad_norm": 0.5,
                                "batch_size": presets.train_fields("gpt", "micro")["batch_size"]}}
    return autoencoder, transformer, training


#: Warm-up steps of both (its 1,000 are a large share of a budget of minutes).
WARMUP_STEPS = 100


def _items(path: Path) -> tuple[list[dict], np.ndarray, int]:
    z = np.load(path)

    def rows(key):
        off = z[f"{key}_offsets"]
        return [z[key][off[i]:off[i + 1]] for i in range(len(off) - 1)]

    cols = {key: rows(key) for key in ("vertices", "faces", "face_edges")}
    items = [{k: cols[k][i] for k in cols} for i in range(len(cols["faces"]))]
    return items, z["bins"], int(z["levels"])


def _lucidrains():
    """meshgpt_pytorch, imported as bench/compare_lucidrains.py imports it (its unused text
    conditioning given a stand-in where torchvision is missing)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from compare_lucidrains import _lucidrains as imported

    return imported()


def step(args) -> None:
    """One optimizer step of the peer's autoencoder and of its transformer on the first
    ``args.meshes`` items, after checking them against the peer's own conventions."""
    import torch

    mp = _lucidrains()
    from meshgpt_pytorch.data import custom_collate, derive_face_edges_from_faces
    from meshgpt_pytorch.meshgpt_pytorch import discretize

    items, bins, levels = _items(args.items)
    items = items[: args.meshes]
    torch.manual_seed(0)
    tensors = [{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in item.items()} for item in items]
    # the peer's discretization gives back our bins; its face graph is the one we wrote
    n_vertices = sum(len(i["vertices"]) for i in items)
    same_bins = torch.equal(discretize(torch.cat([t["vertices"] for t in tensors]), continuous_range=(-1.0, 1.0),
                                       num_discrete=levels), torch.from_numpy(bins[:n_vertices]))
    same_edges = all(torch.equal(derive_face_edges_from_faces(t["faces"]), t["face_edges"]) for t in tensors)
    batch = custom_collate(tensors)
    ae = mp.MeshAutoencoder(num_discrete_coors=levels, **SMALL_AUTOENCODER)
    max_seq_len = 6 * max(len(i["faces"]) for i in items) + 6

    def transformer():  # built after the autoencoder's step: it freezes the autoencoder it is given
        return mp.MeshTransformer(ae.eval(), max_seq_len=max_seq_len, **SMALL_TRANSFORMER)

    report = {"meshes": len(items), "levels": levels, "same_bins": bool(same_bins), "same_face_edges": bool(same_edges),
              "meshgpt_pytorch": getattr(mp, "__version__", None) or _version(), "torch": torch.__version__}
    for name, build in (("autoencoder", lambda: ae), ("transformer", transformer)):
        model = build()
        params = [p for p in model.parameters() if p.requires_grad]
        before = [p.detach().clone() for p in params]
        opt = torch.optim.AdamW(params, lr=1e-3)
        t = time.perf_counter()
        loss = model(**batch)
        loss = loss[0] if isinstance(loss, tuple) else loss
        loss.backward()
        opt.step()
        moved = sum(int(not torch.equal(b, p.detach())) for b, p in zip(before, params))
        report[name] = {"loss": float(loss.detach()), "finite": bool(torch.isfinite(loss)), "parameters_moved": moved,
                        "parameters": len(params), "seconds": round(time.perf_counter() - t, 3)}
    print(json.dumps(report))


def _batches(items: list[dict], batch_size: int, rng: np.random.Generator):
    """Endless shuffled batches of ``items`` (an epoch at a time), collated as the peer's
    ``custom_collate`` pads them."""
    import torch
    from meshgpt_pytorch.data import custom_collate

    tensors = [{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in item.items()} for item in items]
    while True:
        order = rng.permutation(len(tensors))
        for i in range(0, len(order) - batch_size + 1 if len(order) >= batch_size else 1, batch_size):
            yield custom_collate([tensors[j] for j in order[i:i + batch_size]])


def _fit(model, items: list[dict], minutes: float, settings: dict, rng: np.random.Generator, label: str) -> dict:
    """Train ``model`` on ``items`` for ``minutes`` of wall clock: AdamW, linear warm-up then a
    constant rate (the peer's trainers), gradient clipping where the peer's trainer clips."""
    import torch

    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=settings["lr"], weight_decay=settings["weight_decay"])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / WARMUP_STEPS))
    model.train()
    start, step, losses, last_note = time.monotonic(), 0, [], 0.0
    for batch in _batches(items, settings["batch_size"], rng):
        loss = model(**batch)
        loss = loss[0] if isinstance(loss, tuple) else loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if settings["max_grad_norm"]:
            torch.nn.utils.clip_grad_norm_(params, settings["max_grad_norm"])
        opt.step()
        sched.step()
        step += 1
        losses.append(float(loss.detach()))
        elapsed = time.monotonic() - start
        if elapsed - last_note >= 60:
            last_note = elapsed
            print(f"[peer] {label}: step {step:,}, loss {np.mean(losses[-50:]):.4f} [{elapsed / 60:.1f} min]",
                  file=sys.stderr, flush=True)
        if elapsed >= minutes * 60:
            break
    model.eval()
    return {"steps": step, "seconds": round(time.monotonic() - start, 1), "loss_last_100": float(np.mean(losses[-100:])),
            "parameters": sum(p.numel() for p in params), **settings}


def _triangle_accuracy(ae, items: list[dict], levels: int) -> float:
    """Share of ``items``' faces whose 9 coordinates the peer's autoencoder gives back exactly
    (its codes of the true mesh, decoded), as `meshgpt-model evaluate autoencoder` counts ours."""
    import torch
    from meshgpt_pytorch.data import custom_collate
    from meshgpt_pytorch.meshgpt_pytorch import discretize

    right = total = 0
    with torch.no_grad():
        for i in range(0, len(items), 16):
            chunk = [{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in item.items()} for item in items[i:i + 16]]
            batch = custom_collate(chunk)
            codes = ae.tokenize(**batch)
            coords, mask = ae.decode_from_codes_to_faces(codes)
            bins = discretize(coords, continuous_range=(-1.0, 1.0), num_discrete=levels)
            for b, item in enumerate(chunk):
                n = len(item["faces"])
                truth = discretize(item["vertices"][item["faces"]], continuous_range=(-1.0, 1.0), num_discrete=levels)
                got = bins[b, :n]
                right += int((got == truth).reshape(n, -1).all(-1).sum())
                total += n
    return right / max(1, total)


def _sample(transformer, num: int, batch_size: int, levels: int, max_faces: int, seed: int) -> dict:
    """``num`` meshes from the peer's own ``generate`` (its defaults: temperature 1, top-k
    keeping the likeliest tenth), each its faces' bins ``(F, 9)``; a mesh counts as ended when
    it stopped before the generation cap of ``max_faces + 1`` faces (the transformer's
    ``max_seq_len``: one face more than the longest training mesh, so that a mesh that never
    emits its end token shows; the end token can follow face ``max_faces`` at the latest)."""
    import torch
    from meshgpt_pytorch.meshgpt_pytorch import discretize

    torch.manual_seed(seed)
    rows, ended, seconds = [], [], []
    cap = max_faces + 1
    with torch.no_grad():
        for i in range(0, num, batch_size):
            n = min(batch_size, num - i)
            t = time.perf_counter()
            codes = transformer.generate(batch_size=n, return_codes=True)
            coords, mask = transformer.autoencoder.decode_from_codes_to_faces(codes)
            spent = (time.perf_counter() - t) / n
            bins = discretize(coords, continuous_range=(-1.0, 1.0), num_discrete=levels)
            for b in range(n):
                faces = bins[b][mask[b]].reshape(-1, 9).numpy().astype(np.int64)
                rows.append(faces)
                ended.append(len(faces) < cap)
                seconds.append(spent)
    return {"faces": np.concatenate(rows) if rows else np.zeros((0, 9), np.int64),
            "offsets": np.cumsum([0] + [len(r) for r in rows]), "ended": np.array(ended), "seconds": np.array(seconds)}


def train(args) -> None:
    """The peer's autoencoder, then its transformer, each for its minutes; the autoencoder's
    held-out triangle accuracy; ``args.num`` samples. Writes ``args.out``: report.json,
    samples.npz, autoencoder.pt and transformer.pt (state dicts)."""
    import torch

    torch.set_num_threads(args.threads)
    mp = _lucidrains()
    micro_autoencoder, micro_transformer, micro_training = micro_sizes()
    items, _, levels = _items(args.items)
    test, _, _ = _items(args.test) if args.test else ([], None, levels)
    max_faces = max(len(i["faces"]) for i in items + test)
    args.out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)
    report = {"meshgpt_pytorch": _version(), "torch": torch.__version__, "threads": args.threads, "levels": levels,
              "train_meshes": len(items), "test_meshes": len(test), "seed": args.seed,
              "autoencoder_config": micro_autoencoder, "transformer_config": micro_transformer}
    ae = mp.MeshAutoencoder(num_discrete_coors=levels, **micro_autoencoder)
    report["autoencoder"] = _fit(ae, items, args.ae_minutes, micro_training["autoencoder"], rng, "autoencoder")
    torch.save(ae.state_dict(), args.out / "autoencoder.pt")
    if test:
        report["autoencoder"]["test_triangle_accuracy"] = _triangle_accuracy(ae, test, levels)
    report["autoencoder"]["train_triangle_accuracy"] = _triangle_accuracy(ae, items[: max(16, len(test))], levels)
    tokens_per_face = 3 * ae.num_quantizers
    transformer = mp.MeshTransformer(ae, max_seq_len=tokens_per_face * (max_faces + 1), **micro_transformer)
    report["transformer"] = _fit(transformer, items, args.gpt_minutes, micro_training["transformer"], rng, "transformer")
    torch.save(transformer.state_dict(), args.out / "transformer.pt")
    t = time.perf_counter()
    samples = _sample(transformer, args.num, args.batch_size, levels, max_faces, args.seed)
    report["sampling"] = {"num": args.num, "seconds": round(time.perf_counter() - t, 1), "max_faces": max_faces,
                          "ended": int(samples["ended"].sum())}
    np.savez(args.out / "samples.npz", levels=np.array(levels), **samples)
    (args.out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report))


def write_samples(args) -> None:
    """The peer's samples as `meshgpt-model sample` writes ours (this project's environment)."""
    sys.path.insert(0, str(ROOT))
    from meshgpt_model.inference.peer import write_peer_samples

    z = np.load(args.samples)
    off = z["offsets"]
    soups = [z["faces"][off[i]:off[i + 1]] for i in range(len(off) - 1)]
    n = write_peer_samples(soups, z["ended"].tolist(), int(z["levels"]), args.out, seconds=z["seconds"].tolist())
    print(json.dumps({"written": n, "out": str(args.out)}))


def _version() -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("meshgpt-pytorch")
    except PackageNotFoundError:
        return None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("export", help="a tokenized dataset's items in meshgpt-pytorch's format (this project's env)")
    e.add_argument("data", type=Path)
    e.add_argument("--split", default="train", choices=["train", "test", "pretrain", "all"])
    e.add_argument("--out", type=Path, required=True)
    e.add_argument("--limit", type=int, default=0, help="at most this many meshes (0: all)")
    s = sub.add_parser("step", help="check the items and train each peer model one step (the peer's env)")
    s.add_argument("items", type=Path)
    s.add_argument("--meshes", type=int, default=2)
    t = sub.add_parser("train", help="train the peer's autoencoder and transformer, then sample (the peer's env)")
    t.add_argument("items", type=Path, help="the training split's items (export)")
    t.add_argument("--test", type=Path, default=None, help="the test split's items: the autoencoder's held-out accuracy")
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--ae-minutes", type=float, default=10.0)
    t.add_argument("--gpt-minutes", type=float, default=38.0)
    t.add_argument("--num", type=int, default=105, help="meshes to sample")
    t.add_argument("--batch-size", type=int, default=8, help="meshes sampled together")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1, help="torch threads (the micro benchmark: one core)")
    w = sub.add_parser("write-samples", help="the peer's samples as OBJ files and a manifest (this project's env)")
    w.add_argument("samples", type=Path)
    w.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    {"export": export, "step": step, "train": train, "write-samples": write_samples}[args.command](args)


if __name__ == "__main__":
    main()
