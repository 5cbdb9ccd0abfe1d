"""meshgpt-pytorch (lucidrains) on our shards: the items of a tokenized dataset written for it,
and its MeshAutoencoder and MeshTransformer trained on them in its own environment.

    # 1. in this project's environment: a split's items in meshgpt-pytorch's format
    python bench/peer_meshgpt_pytorch.py export DATA --split train --out /tmp/items.npz
    # 2. in the peer's environment (bash bench/peer_venv.sh PEER): check the items against its own
    #    discretization and face graph, run one training step of each model, print a JSON line
    PEER/bin/python bench/peer_meshgpt_pytorch.py step /tmp/items.npz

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
    args = p.parse_args()
    {"export": export, "step": step}[args.command](args)


if __name__ == "__main__":
    main()
