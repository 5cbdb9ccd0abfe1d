"""End-to-end overfit: a tiny autoencoder and a tiny GPT on 2 sample meshes; greedy sampling must
regenerate one of them (the same faces after merging). Prints what it measured.

    python bench/overfit_meshgpt.py [--meshes 2] [--ae-steps 600] [--gpt-steps 600]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def face_set(vertices: np.ndarray, faces: np.ndarray) -> set:
    """Triangles as coordinate triples, rotated to start at their smallest corner (winding kept)."""
    out = set()
    for f in faces:
        corners = [tuple(np.round(vertices[i], 6)) for i in f]
        k = min(range(3), key=lambda j: corners[j])
        out.add(tuple(corners[k:] + corners[:k]))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--meshes", type=int, default=2)
    p.add_argument("--ae-steps", type=int, default=600)
    p.add_argument("--gpt-steps", type=int, default=600)
    args = p.parse_args()
    torch.set_num_threads(2)

    from bench_autoencoder import sample_tokenized

    from meshgpt_data.formats.tokenized import TokenizedDataset
    from meshgpt_data.mesh.quantize import dequantize
    from meshgpt_model.nn.autoencoder import AutoencoderConfig, MeshAutoencoder
    from meshgpt_model.nn.gpt import GPT, GPTConfig
    from meshgpt_model.nn.sequences import collate_examples, training_example
    from meshgpt_data.mesh.structure import soup_to_mesh
    from meshgpt_model.train.data import collate_meshes, mesh_item

    with tempfile.TemporaryDirectory() as tmp:
        ds = TokenizedDataset(sample_tokenized(Path(tmp)))
        order = sorted(range(len(ds)), key=lambda i: len(ds[i].faces))[: args.meshes]
        meshes = [ds[i] for i in order]
    batch = collate_meshes([mesh_item(m.vertices, m.faces, m.adjacency, i) for i, m in enumerate(meshes)])

    torch.manual_seed(0)
    t0 = time.perf_counter()
    ae = MeshAutoencoder(AutoencoderConfig.preset("tiny"))
    opt = torch.optim.AdamW(ae.parameters(), lr=2e-3)
    ae_acc, ae_steps = 0.0, 0
    for ae_steps in range(1, args.ae_steps + 1):
        ae.train()
        loss = ae(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if ae_steps % 25 == 0:
            ae.eval()
            with torch.no_grad():
                ae_acc = float(ae(batch)["triangle_accuracy"])
            if ae_acc == 1.0:
                break
    ae_seconds = time.perf_counter() - t0
    ae.eval()
    codes, mask = ae.encode(batch)
    sequences = [codes[b][mask[b]].reshape(-1).tolist() for b in range(len(meshes))]

    config = GPTConfig.preset("tiny").with_autoencoder(ae.config)
    gpt = GPT(config, code_embeddings=ae.quantizer.codebook.detach().clone())
    inputs, targets = collate_examples([training_example(s, config) for s in sequences])
    opt = torch.optim.AdamW(gpt.parameters(), lr=3e-3)
    t1 = time.perf_counter()
    for gpt_steps in range(1, args.gpt_steps + 1):
        gpt.train()
        _, loss = gpt(inputs, targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if loss.item() < 0.01:
            break
    gpt_seconds = time.perf_counter() - t1
    gpt.eval()
    t2 = time.perf_counter()
    with torch.no_grad():
        generated = gpt.generate(1, max(len(s) for s in sequences) + 1, temperature=0)[0]
    sample_seconds = time.perf_counter() - t2
    end = config.end_token
    tokens = generated[: generated.index(end)] if end in generated else generated
    n = len(tokens) // 6
    with torch.no_grad():
        coords = ae.decode_codes(torch.tensor(tokens[: n * 6]).view(1, n, 6), torch.ones(1, n, dtype=torch.bool))["coordinates"][0].numpy()
    v, f = soup_to_mesh(coords, 128)
    generated_faces = face_set(v, f)
    matches = [generated_faces == face_set(dequantize(m.vertices).astype(np.float64), m.faces) for m in meshes]
    print(json.dumps({
        "meshes": [m.id for m in meshes], "faces": [int(len(m.faces)) for m in meshes],
        "autoencoder": {"steps": ae_steps, "seconds": round(ae_seconds, 1), "triangle_accuracy": ae_acc},
        "gpt": {"steps": gpt_steps, "seconds": round(gpt_seconds, 1), "final_loss": round(loss.item(), 5)},
        "greedy_sample": {"tokens": len(generated), "faces": int(len(f)), "seconds": round(sample_seconds, 2),
                          "regenerates_mesh": [i for i, ok in enumerate(matches) if ok]},
        "regenerated": any(matches),
    }, indent=1))


if __name__ == "__main__":
    main()
