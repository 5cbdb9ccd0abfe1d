"""Training the GPT on tokens from a frozen autoencoder (sampling: :mod:`meshgpt_model.inference`).

The trained unit is :class:`MeshGPTRun`: the frozen autoencoder (encoder for tokens, decoder for
meshes) and the GPT, saved together, so one checkpoint samples meshes on its own.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
from torch import nn

from meshgpt_data.formats.limits import MAX_FACES
from meshgpt_data.formats.tokenized import TokenizedDataset

from ..nn.autoencoder import MeshAutoencoder
from ..nn.checkpoints import CONFIG_FILE, WEIGHTS_FILE
from ..nn.gpt import GPT, GPTConfig
from ..nn.sequences import collate_examples, length_groups, training_example, training_windows
from .autoencoder_run import check_levels, checkpoint_of
from .data import MeshTokenDataset, batch_item, collate_meshes
from .config import TrainConfig
from .device import init_distributed, resolve_device
from .loop import Evaluator, Trainer
from .runs import prepare_out, require_run

RUN_FORMAT = "meshgpt-gpt-run"
RUN_VERSION = 1


class MeshGPTRun(nn.Module):
    """A frozen autoencoder plus the GPT trained on its codes (or on coordinates).

    ``forward(batch)`` encodes a collated batch with the frozen encoder (eval mode, no gradient:
    the tokens are the paper's learned triangle tokens), flattens each mesh's codes into one
    sequence and returns the GPT's next-token loss.

    Training batches that carry ``draw`` (``MeshTokenDataset(augment_draws=K)``) have their codes
    cached by ``(index, draw)``: each such mesh is encoded once, on its own, and later epochs
    read the cache (the encoder is frozen, and a mesh's eval-mode codes do not depend on its
    batch, so the cache gives the same sequences whenever it is filled, resumed runs included).
    """

    def __init__(self, autoencoder: MeshAutoencoder | None, gpt_config: GPTConfig, gpt: GPT | None = None):
        """``gpt``: a GPT built already (:meth:`load` builds it on the meta device, to be filled
        from the checkpoint); by default a fresh one with the autoencoder's codebook as its table.
        ``autoencoder`` None: the coordinates baseline, which needs none (its tokens are the
        coordinates themselves, ``gpt_config.levels`` bins)."""
        super().__init__()
        self._code_cache: dict[tuple[int, int], torch.Tensor] = {}
        if autoencoder is None and gpt_config.tokens == "codes":
            raise ValueError("a GPT on learned tokens needs the autoencoder whose codes they are")
        self.autoencoder = autoencoder
        if autoencoder is not None:
            autoencoder.eval()
            for p in autoencoder.parameters():
                p.requires_grad_(False)
        if gpt is None:
            table = autoencoder.quantizer.codebook.detach().clone() if gpt_config.tokens == "codes" else None
            gpt = GPT(gpt_config, code_embeddings=table)
        self.gpt = gpt

    def train(self, mode: bool = True):
        super().train(mode)
        if self.autoencoder is not None:
            self.autoencoder.eval()  # frozen: no stochastic codes, no EMA updates
        return self

    @property
    def per_face(self) -> int:
        return self.gpt.config.tokens_per_face

    @property
    def levels(self) -> int:
        """Coordinate bins per axis of the decoded meshes."""
        return self.autoencoder.config.levels if self.autoencoder is not None else self.gpt.config.levels

    def sequences(self, batch: dict, cache: bool = False) -> list[torch.Tensor]:
        """Each mesh's token sequence (without START/END): codes (F * D) or coordinates (F * 9).
        With ``cache`` and a ``draw`` in the batch, codes come from (and go to) the code cache."""
        mask = batch["face_mask"]
        if self.gpt.config.tokens == "codes" and cache and "draw" in batch:
            return [self._cached_codes(batch, b) for b in range(len(mask))]
        # each mesh's faces come first in its row: cut at its count (known on the host from
        # collate_meshes; else read from the mask, a wait for a GPU)
        sizes = batch.get("sizes")
        counts = sizes["faces"] if sizes is not None else mask.sum(1).tolist()
        if self.gpt.config.tokens == "codes":
            with torch.no_grad():
                codes, mask = self.autoencoder.encode(batch)  # (B, F, 6)
            return [codes[b, : counts[b]].reshape(-1) for b in range(len(codes))]
        faces = batch["faces"].clamp(min=0)
        rows = torch.arange(len(faces), device=faces.device)[:, None, None]
        coords = batch["vertices"].clamp(min=0)[rows, faces]  # (B, F, 3, 3)
        return [coords[b, : counts[b]].reshape(-1) for b in range(len(coords))]

    def _cached_codes(self, batch: dict, b: int) -> torch.Tensor:
        """Mesh ``b``'s code sequence, encoded alone on a cache miss. (F * D,) int64."""
        sizes = batch.get("sizes")
        if sizes is not None and "draw" in sizes:  # host numbers: no wait for the device
            key = (sizes["index"][b], sizes["draw"][b])
        else:
            key = (int(batch["index"][b]), int(batch["draw"][b]))
        if key not in self._code_cache:
            with torch.no_grad():
                codes, mask = self.autoencoder.encode(collate_meshes([batch_item(batch, b)]))  # (1, F, D)
            dtype = torch.int16 if self.autoencoder.config.codebook_size <= 2 ** 15 else torch.int32
            self._code_cache[key] = codes[0][mask[0]].reshape(-1).to("cpu", dtype)
        return self._code_cache[key].to(batch["face_mask"].device, torch.int64, non_blocking=True)

    def group_overhead(self, device: torch.device) -> int:
        """The ``overhead`` of :func:`length_groups` for a training step on ``device``: 256
        positions on the CPU, where the batch's examples then run nearly one by one (faster than
        one padded batch there: `bench/gpt_step_profile.py`, docs/benchmarks.md), the context
        length elsewhere, so a GPU keeps large groups (one call has a fixed launch cost)."""
        return 256 if device.type == "cpu" else self.gpt.config.context_length

    def window_stride(self) -> int:
        """Sequences longer than the context train as windows starting every half context,
        rounded down to whole faces (each window's first targets then still see half a context);
        one window per mesh and step is drawn at random (torch RNG, so resumable)."""
        d = self.per_face
        return max(d, (self.gpt.config.context_length // 2) // d * d)

    def forward(self, batch: dict) -> dict:
        examples, starts = [], []
        for seq in self.sequences(batch, cache=True):
            inputs, targets = training_example(seq, self.gpt.config, check=False)  # in range by construction
            windows = training_windows(len(inputs), self.gpt.config.context_length, self.window_stride())
            a, b = windows[int(torch.randint(len(windows), (1,)))] if len(windows) > 1 else windows[0]
            examples.append((inputs[a:b], targets[a:b]))
            starts.append(a)
        device = batch["faces"].device
        total, count = 0.0, 0
        for group in length_groups([len(i) for i, _ in examples], self.group_overhead(device)):
            tokens, targets = collate_examples([examples[g] for g in group])
            start = torch.tensor([starts[g] for g in group]).to(device, non_blocking=True)
            # the real targets' places, from the lengths on the host (no mask for the device to count)
            width = tokens.shape[1]
            where = torch.cat([torch.arange(len(examples[g][1])) + row * width for row, g in enumerate(group)])
            _, part = self.gpt(tokens.to(device), targets.to(device), start_position=start, logits=False,
                               reduction="sum", target_index=where.to(device, non_blocking=True))
            total = total + part
            count += sum(len(examples[g][1]) for g in group)  # targets (no padding, no -1): for tokens/s
        return {"loss": total / max(count, 1), "tokens": count}

    #: ``--compile`` traces the GPT with symbolic shapes from the start: every training step
    #: brings new (group size, length) shapes, for which torch's automatic dynamic shapes would
    #: recompile again and again (`bench/bench_compile.py`).
    compile_dynamic = True

    def compile_targets(self) -> list[nn.Module]:
        """What ``--compile`` compiles: the GPT (the frozen autoencoder runs eagerly)."""
        return [self.gpt]

    def flops_per_token(self) -> float:
        """Training FLOPs per token of the GPT (:meth:`GPT.flops_per_token`; the frozen encoder
        is not counted)."""
        return self.gpt.flops_per_token()

    def config_json(self) -> dict:
        return {
            "format": RUN_FORMAT,
            "version": RUN_VERSION,
            "autoencoder": self.autoencoder.config.to_dict() if self.autoencoder is not None else None,
            "gpt": self.gpt.config.to_dict(),
        }

    @torch.no_grad()
    def score(self, batch: dict) -> tuple[float, int, int]:
        """Teacher-forced next-token cross-entropy over whole sequences (START .. END), every
        target counted once: a sequence longer than the context runs as its training windows
        with the overlap masked. Returns (summed cross-entropy, right argmax predictions, targets)."""
        config = self.gpt.config
        device = batch["faces"].device
        ce, right, count = 0.0, 0, 0
        for seq in self.sequences(batch):
            inputs, targets = training_example(seq, config)
            previous_stop = 0
            for a, b in training_windows(len(inputs), config.context_length, self.window_stride()):
                t = targets[a:b].clone()
                t[: max(0, previous_stop - a)] = -1
                previous_stop = b
                logits, _ = self.gpt(inputs[a:b][None].to(device), start_position=a)
                keep = t >= 0
                logits, t = logits[0][keep.to(device)].float(), t[keep].to(device)
                ce += float(nn.functional.cross_entropy(logits, t, reduction="sum"))
                right += int((logits.argmax(-1) == t).sum())
                count += int(keep.sum())
        return ce, right, count

    @classmethod
    def load(cls, run: str | Path, device="cpu", gpt_dtype: torch.dtype | None = None) -> "MeshGPTRun":
        """The run's checkpoint (``run`` or ``run/checkpoint``), in eval mode, on ``device``.

        The GPT is built on the meta device and its tensors are read one at a time
        (:func:`~meshgpt_model.nn.weights.load_state`), so loading holds one copy of the
        weights, not two; ``gpt_dtype`` (``torch.bfloat16`` for sampling) casts the GPT's, on
        the CPU before they move to ``device``. The autoencoder stays fp32."""
        from ..nn.autoencoder import AutoencoderConfig
        from ..nn.weights import load_state

        ckpt = Path(run) / "checkpoint" if (Path(run) / "checkpoint").is_dir() else Path(run)
        meta = json.loads((ckpt / CONFIG_FILE).read_text())
        if meta.get("format") != RUN_FORMAT or meta.get("version") != RUN_VERSION:
            raise ValueError(f"{ckpt} is not a {RUN_FORMAT} v{RUN_VERSION} checkpoint")
        config = GPTConfig.from_dict(meta["gpt"])
        with torch.device("meta"):
            gpt = GPT(config)
        ae = MeshAutoencoder(AutoencoderConfig.from_dict(meta["autoencoder"])) if meta.get("autoencoder") else None
        model = cls(ae, config, gpt=gpt)
        load_state(model, ckpt / WEIGHTS_FILE, dtype=gpt_dtype, cast_prefix="gpt.")
        return model.to(device).eval()


#: Training meshes scored by the evaluator during training (the first ones, un-augmented).
EVAL_TRAIN_MESHES = 32


class GPTEvaluator(Evaluator):
    """Held-out (``test_*``) and training (``train_*``: the first :data:`EVAL_TRAIN_MESHES`
    meshes of the training splits) next-token cross-entropy per token and argmax token accuracy,
    teacher forced, un-augmented (:meth:`MeshGPTRun.score`), for ``--eval-every``."""

    METRICS = ("token_loss", "token_accuracy")

    def __init__(self, data: str | Path, train_splits=("train", "pretrain"), categories=None,
                 batch_size: int = 8, train_meshes: int = EVAL_TRAIN_MESHES):
        self.sets = {}
        test = MeshTokenDataset(data, split="test", category=categories)
        if len(test):
            self.sets["test"] = (test, len(test))
        train = MeshTokenDataset(data, split=list(train_splits), category=categories)
        if len(train) and train_meshes:
            self.sets["train"] = (train, min(train_meshes, len(train)))
        self.batch_size = batch_size
        self.fields = [f"{name}_{m}" for name in self.sets for m in self.METRICS]

    def __call__(self, model: MeshGPTRun) -> dict[str, float]:
        device = next(model.parameters()).device
        out = {}
        for name, (dataset, n) in self.sets.items():
            ce = right = count = 0
            for start in range(0, n, self.batch_size):
                batch = collate_meshes([dataset[i] for i in range(start, min(start + self.batch_size, n))])
                batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
                c, r, k = model.score(batch)
                ce, right, count = ce + c, right + r, count + k
            out[f"{name}_token_loss"] = ce / max(count, 1)
            out[f"{name}_token_accuracy"] = right / max(count, 1)
        return out


def train_gpt(
    data: str | Path,
    autoencoder: str | Path | None,
    out: str | Path,
    preset: str = "tiny",
    config: TrainConfig = TrainConfig(),
    tokens: str = "codes",
    categories=None,
    init_from: str | Path | None = None,
    splits=("train", "pretrain"),
    augment: bool = True,
    resume: bool = False,
    progress: bool = True,
    evaluate: bool = True,
    augment_draws: int = 0,
    fine_layers: int | None = None,
    overwrite: bool = False,
    progress_every: float = 30.0,
    code_inputs: str | None = None,
    activation_checkpointing: bool = False,
) -> Trainer:
    """Pretrain (all categories) or fine-tune (``categories`` + ``init_from``) the GPT; with
    ``evaluate``, held-out figures every ``config.eval_every`` steps and at the end
    (:class:`GPTEvaluator`, in ``trainer.result.final``). ``augment_draws`` > 0 cycles that many
    augmentations per mesh and caches their codes (see :class:`MeshGPTRun`). ``fine_layers`` > 0
    trains the hierarchical GPT, 0 the flat one, None the preset's choice
    (:attr:`GPTConfig.fine_layers`: the preset's layers over face
    tokens, that many over each face's tokens). ``autoencoder`` may be None for
    ``tokens="coordinates"``: the baseline then takes its bins from the dataset and holds no
    autoencoder (with one given, its levels, and it is kept in the run as before). ``out``
    holding a run needs ``resume`` or ``overwrite`` (:func:`.runs.prepare_out`). ``code_inputs``:
    :attr:`GPTConfig.code_inputs` (None: the preset's; codes only). ``activation_checkpointing``:
    recompute each block in the backward pass (:attr:`GPT.activation_checkpointing`)."""
    if code_inputs is not None and tokens != "codes":
        raise ValueError("--code-inputs chooses the inputs of learned tokens; the coordinates GPT has none")
    if autoencoder is None and tokens == "codes":
        raise ValueError("training on learned tokens needs --autoencoder (a trained autoencoder run)")
    if autoencoder is not None:
        require_run(autoencoder, "autoencoder", "train gpt --autoencoder")
    if init_from is not None:
        require_run(init_from, "gpt", "--init-from")
    prepare_out(out, "gpt", resume=resume, overwrite=overwrite)
    device = resolve_device(config.device)
    init_distributed(device)
    ae = MeshAutoencoder.load(checkpoint_of(autoencoder), "cpu") if autoencoder is not None else None
    base = GPTConfig.preset(preset)
    source_data = TokenizedDataset(data)
    if ae is not None:
        check_levels(ae.config.levels, source_data, f"the autoencoder {autoencoder}")
    if tokens == "codes":
        gpt_config = base.with_autoencoder(ae.config)
    else:
        gpt_config = base.with_coordinates(source_data.levels)  # the autoencoder's, when given (checked above)
    gpt_config = gpt_config.with_fine_layers(base.fine_layers if fine_layers is None else fine_layers)
    if code_inputs is not None:
        gpt_config = dataclasses.replace(gpt_config, code_inputs=code_inputs)
    data_faces = int(source_data.index["config"].get("max_faces", MAX_FACES))
    if data_faces > gpt_config.max_faces:
        import sys

        print(f"warning: {data} keeps meshes of up to {data_faces} faces (tokenize --max-faces) and the {preset} "
              f"preset's GPT has positions for {gpt_config.max_faces}: the faces past them share its last face "
              f"position and it cannot generate them; tokenize with --max-faces {gpt_config.max_faces} or pick "
              "a preset with more faces", file=sys.stderr)
    torch.manual_seed(config.seed)
    model = MeshGPTRun(ae, gpt_config)
    model.gpt.activation_checkpointing = activation_checkpointing
    if init_from is not None:
        source = MeshGPTRun.load(init_from)
        if source.gpt.config.to_dict() != gpt_config.to_dict():
            raise ValueError(f"--init-from {init_from} has another GPT configuration")
        if tokens == "codes":
            check_same_autoencoder(source.autoencoder, ae, f"--init-from {init_from}", f"--autoencoder {autoencoder}")
        model.gpt.load_state_dict(source.gpt.state_dict())
    dataset = MeshTokenDataset(data, split=list(splits), category=categories, augment=augment, seed=config.seed,
                               augment_draws=augment_draws)
    if len(dataset) == 0:
        raise ValueError(f"{data} has no meshes in splits {splits} and categories {categories}")
    evaluator = GPTEvaluator(data, splits, categories) if evaluate else None
    if evaluator is not None and not evaluator.sets:
        evaluator = None
    trainer = Trainer(model, model.config_json(), dataset, collate_meshes, out, config, progress=progress,
                      evaluator=evaluator, progress_every=progress_every)
    if resume and not trainer.resume():
        raise FileNotFoundError(f"--resume: {out} has no checkpoint to resume from")
    trainer.train()
    return trainer


def check_same_autoencoder(source: MeshAutoencoder, target: MeshAutoencoder, source_name: str, target_name: str) -> None:
    """Refuse to carry a GPT over to another autoencoder: its inputs are the frozen codebook
    and its outputs that autoencoder's codes, so both must be the same model (config and every
    weight and buffer, the codebook included). ValueError naming what differs."""
    if source.config.to_dict() != target.config.to_dict():
        raise ValueError(f"{source_name} was trained on the codes of an autoencoder with another configuration than {target_name}")
    a, b = source.state_dict(), target.state_dict()
    differ = sorted(k for k in a if k not in b or a[k].shape != b[k].shape or not torch.equal(a[k].cpu(), b[k].cpu()))
    if differ:
        raise ValueError(
            f"{source_name} was trained on the codes of another autoencoder than {target_name} "
            f"({len(differ)} tensors differ, e.g. {differ[0]}); fine-tune with the autoencoder it was trained on"
        )
