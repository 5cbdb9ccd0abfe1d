"""Training, evaluating and using the autoencoder on a tokenized dataset (the CLI's library side)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from meshgpt_data.formats import spec as fmt
from meshgpt_data.formats.tokenized import TokenizedDataset
from meshgpt_data.formats.writer import DatasetDir, write_group
from meshgpt_data.mesh.quantize import dequantize
from meshgpt_data.mesh.structure import MERGE_FRACTION, soup_to_mesh
from meshgpt_data.mesh.reading import obj_text

from ..nn.autoencoder import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, AutoencoderConfig, MeshAutoencoder
from ..nn.checkpoints import CONFIG_FILE, WEIGHTS_FILE, checkpoint_meta
from .data import MeshTokenDataset, collate_meshes, mesh_item
from .config import TrainConfig
from .device import autocast, init_distributed, resolve_device
from .loop import Evaluator, Trainer
from .runs import prepare_out

#: The autoencoder learns the vocabulary of every shape but the test split (paper: all 55
#: ShapeNet categories; the fine-tuning categories' test models are held out).
TRAIN_SPLITS = ("train", "pretrain")


def check_levels(model_levels: int, dataset: TokenizedDataset, what: str) -> None:
    """Refuse a dataset discretized to other levels than the model's (its bins would be read at
    the wrong scale)."""
    if dataset.levels != model_levels:
        raise ValueError(f"{what} works on {model_levels} levels per axis, but {dataset.path} is discretized "
                         f"to {dataset.levels}")


def checkpoint_of(run: str | Path) -> Path:
    """A run directory's checkpoint (or the checkpoint directory itself)."""
    run = Path(run)
    for candidate in (run / "checkpoint", run):
        if (candidate / CONFIG_FILE).is_file() and (candidate / WEIGHTS_FILE).is_file():
            return candidate
    raise FileNotFoundError(f"{run} holds no autoencoder checkpoint (checkpoint/config.json)")


def train_autoencoder(
    data: str | Path,
    out: str | Path,
    preset: str = "tiny",
    config: TrainConfig = TrainConfig(),
    splits: tuple[str, ...] = TRAIN_SPLITS,
    augment: bool = True,
    resume: bool = False,
    progress: bool = True,
    evaluate: bool = True,
    model_options: dict | None = None,
    overwrite: bool = False,
    progress_every: float = 30.0,
):
    """Train (or, with ``resume``, continue) an autoencoder; returns the finished Trainer
    (``trainer.result`` says why it stopped and holds the final held-out figures).

    With ``evaluate`` (and a dataset that has a test split) the test split and the first
    :data:`EVAL_TRAIN_MESHES` training meshes are evaluated un-augmented every
    ``config.eval_every`` steps and at the end (:class:`AutoencoderEvaluator`).
    ``model_options``: :class:`AutoencoderConfig` fields that replace the preset's (e.g.
    ``face_graph``, ``commitment_weight``, ``commitment_reduction``). A directory that holds a
    run is continued with ``resume`` or replaced with ``overwrite`` (:func:`.runs.prepare_out`);
    anything else is refused."""
    options = dict(model_options or {})
    levels = TokenizedDataset(data).levels
    if options.get("levels", levels) != levels:
        raise ValueError(f"{data} is discretized to {levels} levels, not {options['levels']}")
    prepare_out(out, "autoencoder", resume=resume, overwrite=overwrite)
    # The bins are the data's: the preset's 128 (7 bits) give way to what the dataset was tokenized with.
    model_config = dataclasses.replace(AutoencoderConfig.preset(preset), **{**options, "levels": levels})
    # Join the process group (under torchrun) before building the model: the quantizer decides at
    # construction whether to all-reduce its k-means and EMA codebook statistics across ranks.
    init_distributed(resolve_device(config.device))
    torch.manual_seed(config.seed)
    model = MeshAutoencoder(model_config)
    dataset = MeshTokenDataset(data, split=list(splits), augment=augment, seed=config.seed)
    if len(dataset) == 0:
        raise ValueError(f"{data} has no meshes in the splits {splits}")
    meta = checkpoint_meta(CHECKPOINT_FORMAT, CHECKPOINT_VERSION, model_config.to_dict())
    saved = Path(out) / "checkpoint" / CONFIG_FILE
    if resume and saved.is_file() and json.loads(saved.read_text()).get("config") != model_config.to_dict():
        raise ValueError(f"--resume: {out} was trained with another model configuration (preset or model options)")
    evaluator = AutoencoderEvaluator(data, splits) if evaluate else None
    if evaluator is not None and not evaluator.sets:
        evaluator = None
    trainer = Trainer(model, meta, dataset, collate_meshes, out, config, progress=progress, evaluator=evaluator,
                      progress_every=progress_every)
    if resume and not trainer.resume():
        raise FileNotFoundError(f"--resume: {out} has no checkpoint to resume from")
    if trainer.step == 0:
        model.initialise_codebook(kmeans_batches(dataset, config.batch_size, trainer.device))
    if trainer.dist.main:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "data.json").write_text(
            json.dumps({"data": str(Path(data).resolve()), "splits": list(splits), "augment": augment, "preset": preset})
        )
    trainer.train()
    return trainer


def kmeans_batches(dataset: MeshTokenDataset, batch_size: int, device):
    """Batches for :meth:`MeshAutoencoder.initialise_codebook`: the training meshes in their
    first epoch's order and augmentation (the same on every rank, so every rank gets the same
    codebook), on ``device``; the dataset draws from no global RNG, so training is unaffected."""
    order = np.random.default_rng(dataset.seed).permutation(len(dataset))
    for start in range(0, len(order), batch_size):
        batch = collate_meshes([dataset[int(i)] for i in order[start : start + batch_size]])
        yield {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def _batches(dataset: TokenizedDataset, batch_size: int, limit: int = 0):
    n = min(limit, len(dataset)) if limit else len(dataset)
    for start in range(0, n, batch_size):
        idx = range(start, min(start + batch_size, n))
        items = [mesh_item(dataset[i].vertices, dataset[i].faces, dataset[i].adjacency, i) for i in idx]
        yield list(idx), collate_meshes(items)


@dataclass
class Evaluation:
    triangle_accuracy: float
    cross_entropy: float
    coordinate_accuracy: float
    meshes: int
    faces: int

    def to_dict(self) -> dict:
        return self.__dict__.copy()


@torch.no_grad()
def evaluate_autoencoder(
    run: str | Path, data: str | Path, split: str | None = "test", batch_size: int = 16, device: str = "auto",
    precision: str = "auto",
) -> Evaluation:
    """Triangle accuracy (all 9 coordinates of a face right), mean cross-entropy per coordinate
    (plain, unsmoothed) and coordinate accuracy over a split, un-augmented, in eval mode, under
    ``precision`` (:func:`~meshgpt_model.train.device.autocast`; the codes are fp32 either way)."""
    dev = resolve_device(device)
    model = MeshAutoencoder.load(checkpoint_of(run), dev)
    dataset = TokenizedDataset(data, split=split)
    check_levels(model.config.levels, dataset, f"the autoencoder {run}")
    if len(dataset) == 0:
        raise ValueError(f"{data} has no meshes in split {split!r}")
    with autocast(dev, precision):
        return evaluate_model(model, dataset, batch_size)


#: Training meshes scored by the evaluator during training (the first ones, un-augmented).
EVAL_TRAIN_MESHES = 64


class AutoencoderEvaluator(Evaluator):
    """Held-out (``test_*``) and training (``train_*``, the first :data:`EVAL_TRAIN_MESHES`
    meshes of the training splits) triangle accuracy, coordinate accuracy and cross-entropy,
    un-augmented, for :class:`~meshgpt_model.train.loop.Trainer`'s ``--eval-every``."""

    METRICS = ("triangle_accuracy", "coordinate_accuracy", "cross_entropy")

    def __init__(self, data: str | Path, train_splits=TRAIN_SPLITS, batch_size: int = 16,
                 train_meshes: int = EVAL_TRAIN_MESHES):
        base = TokenizedDataset(data)
        self.sets = {}
        test = base.filter(split="test")
        if len(test):
            self.sets["test"] = test
        train = base.filter(split=list(train_splits))
        if len(train) and train_meshes:
            self.sets["train"] = train
        self.train_meshes = train_meshes
        self.batch_size = batch_size
        self.fields = [f"{name}_{m}" for name in self.sets for m in self.METRICS]

    def __call__(self, model) -> dict[str, float]:
        out = {}
        for name, dataset in self.sets.items():
            limit = self.train_meshes if name == "train" else 0
            e = evaluate_model(model, dataset, self.batch_size, limit=limit)
            out.update({f"{name}_{m}": getattr(e, m) for m in self.METRICS})
        return out


@torch.no_grad()
def evaluate_model(model: MeshAutoencoder, dataset: TokenizedDataset, batch_size: int = 16, limit: int = 0) -> Evaluation:
    """:func:`evaluate_autoencoder` for a model in memory (put in eval mode by the caller) over
    the first ``limit`` meshes of ``dataset`` (0: all)."""
    dev = next(model.parameters()).device
    exact = ce = right = faces = 0.0
    meshes = 0
    for idx, batch in _batches(dataset, batch_size, limit):
        meshes += len(idx)
        batch = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in batch.items()}
        out = model(batch)
        mask = batch["face_mask"]
        b = torch.arange(mask.shape[0], device=dev)[:, None, None]
        targets = batch["vertices"][b, batch["faces"].clamp(min=0)].flatten(2)[mask]  # (N, 9)
        logits = out["logits"][mask].float()  # (N, 9, L)
        ce += torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1), reduction="sum").item()
        hit = logits.argmax(-1) == targets
        right += hit.sum().item()
        exact += hit.all(-1).sum().item()
        faces += len(targets)
    if faces == 0:
        raise ValueError("no faces to evaluate")
    return Evaluation(exact / faces, ce / (9 * faces), right / (9 * faces), meshes, int(faces))


@torch.no_grad()
def decoded_meshes(model: MeshAutoencoder, dataset: TokenizedDataset, batch_size: int = 16, device=None):
    """Yield ``(mesh, coordinates)`` for every mesh of ``dataset`` in order: the stored mesh and
    its faces encoded and decoded from its own codes, ``(F, 9)`` integer coordinates."""
    dev = device if device is not None else next(model.parameters()).device
    for idx, batch in _batches(dataset, batch_size):
        batch_dev = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in batch.items()}
        codes, mask = model.encode(batch_dev)
        coords = model.decode_codes(codes, mask)["coordinates"].cpu().numpy()
        for row, i in enumerate(idx):
            yield dataset[i], coords[row, : int(batch["face_counts"][row])]


@torch.no_grad()
def reconstruct(
    run: str | Path, data: str | Path, out: str | Path, split: str | None = "test",
    limit: int = 0, batch_size: int = 16, device: str = "auto", merge_distance: float = MERGE_FRACTION,
) -> int:
    """Write ``out/<id>.orig.obj`` (the stored mesh) beside ``out/<id>.recon.obj`` (encoded and
    decoded, close vertices merged: :func:`soup_to_mesh`) for every mesh of a split, plus
    ``manifest.jsonl``; returns the mesh count."""
    dev = resolve_device(device)
    model = MeshAutoencoder.load(checkpoint_of(run), dev)
    dataset = TokenizedDataset(data, split=split)
    check_levels(model.config.levels, dataset, f"the autoencoder {run}")
    levels = dataset.levels
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    with open(out / "manifest.jsonl", "w") as manifest:
        for mesh, coords in decoded_meshes(model, dataset, batch_size, dev):
            if limit and n >= limit:
                return n
            nf = len(coords)
            v, f = soup_to_mesh(coords, levels, merge_distance)
            base = out / mesh.id
            base.parent.mkdir(parents=True, exist_ok=True)
            Path(f"{base}.orig.obj").write_text(obj_text(dequantize(mesh.vertices, levels), mesh.faces, f"{mesh.id} stored"))
            Path(f"{base}.recon.obj").write_text(obj_text(v, f, f"{mesh.id} reconstructed by {run}"))
            target = mesh.vertices[mesh.faces].reshape(-1, 9)
            exact = float((coords == target).all(-1).mean())
            manifest.write(json.dumps({"id": mesh.id, "faces": nf, "recon_faces": int(len(f)), "triangle_accuracy": exact}) + "\n")
            n += 1
    return n


CODES_FORMAT = fmt.CODES_FORMAT_NAME


@torch.no_grad()
def encode_dataset(
    run: str | Path, data: str | Path, out: str | Path, batch_size: int = 16, device: str = "auto",
    overwrite: bool = False,
) -> dict:
    """Each selected mesh's code sequence ``(F, 6)`` into a sharded dataset (one shard per
    tokenized shard; format ``meshgpt-codes``, arrays ``codes`` int32 (ΣF, D) and
    ``mesh_face_offsets`` int64 (N+1,), attributes ``model_ids``, ``model_categories``,
    ``splits``)."""
    dev = resolve_device(device)
    ckpt = checkpoint_of(run)
    model = MeshAutoencoder.load(ckpt, dev)
    source = TokenizedDataset(data)
    check_levels(model.config.levels, source, f"the autoencoder {run}")
    fresh = {
        "format": CODES_FORMAT,
        "version": fmt.CODES_FORMAT_VERSION,
        "stage": "encode",
        "source": str(Path(data).resolve()),
        "config": {"autoencoder": str(ckpt.resolve()), "codebook_size": model.config.codebook_size,
                   "codes_per_face": model.config.codes_per_face},
        "plan_digest": str(source.index.get("plan_digest")),
    }
    directory = DatasetDir(out, fresh, overwrite)
    try:
        written = directory.written()
        for s, entry in enumerate(source.index["shards"]):
            if entry["name"] in written:
                continue
            sub = [source[m] for m in source.shard_model_ids(s)]
            codes_all, counts = [], []
            for start in range(0, len(sub), batch_size):
                chunk = sub[start : start + batch_size]
                items = [mesh_item(m.vertices, m.faces, m.adjacency) for m in chunk]
                batch = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in collate_meshes(items).items()}
                codes, mask = model.encode(batch)
                for row in range(len(chunk)):
                    c = codes[row][mask[row]].cpu().numpy().astype(np.int32)
                    codes_all.append(c)
                    counts.append(len(c))
            arrays = {
                "codes": np.concatenate(codes_all) if codes_all else np.zeros((0, model.config.codes_per_face), np.int32),
                "mesh_face_offsets": np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64),
            }
            path = Path(out) / fmt.SHARDS_DIR / f"{entry['name']}.zarr"
            write_group(path, arrays, {"format": CODES_FORMAT, "version": 1, "shard": entry["name"],
                                       "model_ids": [m.id for m in sub], "model_categories": [m.category for m in sub],
                                       "splits": [m.split for m in sub]})
            directory.add_shard({"name": entry["name"], "path": f"{fmt.SHARDS_DIR}/{path.name}",
                                 "models": len(sub), "faces": int(sum(counts))})
        directory.finish(len(source.index["shards"]), ("models", "faces"))
        return directory.index["totals"]
    finally:
        directory.close()


def read_codes(path: str | Path) -> dict[str, np.ndarray]:
    """Model id -> its code sequence ``(F, 6)`` int32, from an ``encode`` output."""
    import zarr

    index = fmt.read_index(Path(path), CODES_FORMAT)
    out = {}
    for entry in index["shards"]:
        g = zarr.open_group(str(Path(path) / entry["path"]), mode="r")
        codes, o = g["codes"][...], g["mesh_face_offsets"][...]
        for i, model_id in enumerate(g.attrs["model_ids"]):
            out[model_id] = codes[o[i] : o[i + 1]]
    return out
