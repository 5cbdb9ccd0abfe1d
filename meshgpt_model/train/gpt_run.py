"""Training the GPT on tokens from a frozen autoencoder, sampling and completing meshes.

The trained unit is :class:`MeshGPTRun`: the frozen autoencoder (encoder for tokens, decoder for
meshes) and the GPT, saved together, so one checkpoint samples meshes on its own.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from meshgpt_data.formats.tokenized import TokenizedDataset
from meshgpt_data.mesh.quantize import dequantize
from meshgpt_data.mesh.structure import soup_structure
from meshgpt_data.toolkit.cli_help import counted
from meshgpt_data.toolkit.export import obj_text
from meshgpt_data.toolkit.signals import noted_signals

from ..nn.autoencoder import MeshAutoencoder
from ..nn.gpt import GPT, GPTConfig, collate_examples, length_groups, training_example, training_windows
from ..nn.vertex_decoding import DEFAULT_RULE, RULES
from .autoencoder_run import MERGE_DISTANCE, check_levels, checkpoint_of, soup_to_mesh
from .data import MeshTokenDataset, batch_item, collate_meshes, mesh_item
from .loop import (Evaluator, TrainConfig, Trainer, autocast, compile_model, init_distributed,
                   resolve_device, resolve_precision)
from .progress import Ticker, duration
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
        positions on the CPU, where the batch's examples then run nearly one by one (measured
        on 2 cores, tiny preset, batches of 8 mini-benchmark meshes: 2.1 s a step against
        3.1-3.4 s padded to one batch; bench/gpt_step_profile.py), the context length elsewhere, so a GPU
        keeps large groups (one call has a fixed launch cost; not yet measured on a GPU)."""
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
    #: brings new (group size, length) shapes, and torch's automatic dynamic shapes recompiled
    #: for them (measured on 1 CPU thread, tiny preset, batches of 2, cold inductor cache: 106 s
    #: to the end of step 3 against 38 s with dynamic=True, which then ran ~0.4 s a step).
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
        meta = json.loads((ckpt / "config.json").read_text())
        if meta.get("format") != RUN_FORMAT or meta.get("version") != RUN_VERSION:
            raise ValueError(f"{ckpt} is not a {RUN_FORMAT} v{RUN_VERSION} checkpoint")
        config = GPTConfig.from_dict(meta["gpt"])
        with torch.device("meta"):
            gpt = GPT(config)
        ae = MeshAutoencoder(AutoencoderConfig.from_dict(meta["autoencoder"])) if meta.get("autoencoder") else None
        model = cls(ae, config, gpt=gpt)
        load_state(model, ckpt / "model.safetensors", dtype=gpt_dtype, cast_prefix="gpt.")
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


def decode_tokens(model: MeshGPTRun, tokens: list[int], rule: str = "corner") -> np.ndarray:
    """The decoded faces of one generated sequence (whole faces; END and anything after it
    dropped): ``(F, 9)`` int64 coordinate bins, the autoencoder's decoding of codes (by
    ``rule``, :mod:`meshgpt_model.nn.vertex_decoding`) or the coordinates themselves."""
    per_face = model.per_face
    end = model.gpt.config.end_token
    if end in tokens:
        tokens = tokens[: tokens.index(end)]
    n = len(tokens) // per_face
    if n == 0:
        return np.zeros((0, 9), np.int64)
    t = torch.tensor(tokens[: n * per_face]).view(1, n, per_face)
    if model.gpt.config.tokens == "codes":
        device = next(model.autoencoder.parameters()).device
        mask = torch.ones(1, n, dtype=torch.bool, device=device)
        coords = model.autoencoder.decode_codes(t.to(device), mask, rule)["coordinates"][0].cpu().numpy()
    else:
        coords = t[0].numpy()
    return np.asarray(coords, dtype=np.int64).reshape(n, 9)


def tokens_to_mesh(model: MeshGPTRun, tokens: list[int], merge_distance: float = MERGE_DISTANCE,
                   rule: str = "corner") -> tuple[np.ndarray, np.ndarray]:
    """Decode one generated sequence (:func:`decode_tokens`) into a welded mesh, close vertices
    merged (:func:`~meshgpt_model.train.autoencoder_run.soup_to_mesh`)."""
    coords = decode_tokens(model, tokens, rule)
    if len(coords) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return soup_to_mesh(coords, model.levels, merge_distance)


class SamplingStopped(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM, ``signum``) during :func:`sample_meshes`: ``records`` are the meshes
    written and listed in the manifest before it; the mesh under way was dropped."""

    def __init__(self, records: list[dict], out: Path, signum: int = 2):
        super().__init__()
        self.records, self.out, self.signum = records, out, signum


class _StepCounter:
    """Counts the GPT's decoding steps from outside it: a forward hook on ``ln_f``, which every
    forward pass of the flat and the hierarchical GPT runs exactly once (the prompt's pass, then
    one per generated position; beam search runs all beams in one pass)."""

    def __init__(self, gpt: GPT):
        self.calls = 0
        self.handle = gpt.ln_f.register_forward_hook(self._hook)

    def _hook(self, module, inputs, output) -> None:
        self.calls += 1

    def close(self) -> None:
        self.handle.remove()


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write_soup(path: Path, coords: np.ndarray, levels: int, ended: bool | None, merge_distance: float,
               comment: str) -> dict:
    """One decoded mesh written as `sample` writes it: ``coords (F, 9)`` bins welded
    (:func:`~meshgpt_model.train.autoencoder_run.soup_to_mesh`) into the OBJ at ``path``
    (atomically). Returns its manifest fields: ``file``, ``faces``, ``vertices`` and the soup's
    ``structure`` (:func:`meshgpt_data.mesh.structure.soup_structure`, read by `evaluate
    generation`)."""
    if len(coords):
        v, f = soup_to_mesh(coords, levels, merge_distance)
    else:
        v, f = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    _write_atomically(path, obj_text(v, f, comment))
    return {"file": path.name, "faces": int(len(f)), "vertices": int(len(v)),
            "structure": soup_structure(dequantize(coords.reshape(-1, 3), levels).reshape(-1, 3, 3), ended, levels)}


@torch.no_grad()
def sample_meshes(
    run: str | Path, out: str | Path, num: int = 4, temperature: float = 1.0, top_k: int | None = None,
    top_p: float | None = None, beam: int = 0, seed: int = 0, device: str = "auto", batch_size: int = 8,
    prefix: list[int] | None = None, stem: str = "sample", progress: bool = True,
    merge_distance: float = MERGE_DISTANCE, max_faces: int = 0, precision: str = "auto", compile: bool = False,
    length_penalty: float | None = None, prompt_from: str | Path | None = None, prompt_faces: int = 4,
    progress_every: float = 30.0, decode: str = DEFAULT_RULE, distinct_faces: bool = True,
    near_repeats: int | None = None,
) -> list[dict]:
    """Generate ``num`` meshes, write ``out/<stem>-<i>.obj`` and ``out/manifest.jsonl``.

    ``decode``: how the autoencoder's logits become bins (:mod:`meshgpt_model.nn.vertex_decoding`;
    coordinate tokens are bins already). The sequences do not depend on it: one seed gives the
    same tokens under either rule. ``distinct_faces``: no face repeats an earlier one
    (:mod:`meshgpt_model.nn.face_rules`; False samples the model's distribution as it is);
    ``near_repeats`` (None: :func:`default_near_repeats`): a face that differs from an earlier
    one only in the last N tokens of its third vertex repeats it too.

    ``prompt_from`` (a tokenized dataset, its training splits): the authors' inference, each
    mesh prompted with the first ``prompt_faces`` faces of a training shape drawn at random
    (seeded; :func:`training_prompts`), kept in the result. ``prefix`` instead continues one
    given partial mesh (``complete``). ``length_penalty``: beam search's end rule
    (:meth:`GPT.beam_search`; None: the authors').

    ``max_faces`` > 0 stops a mesh at that many faces (prefix included; a mesh cut there has
    ``ended`` false), 0 at the model's limit (:attr:`GPTConfig.max_generated_faces`: 767 for
    the paper preset's context, 800 for ``paper-800``).

    ``beam`` 0 samples (``temperature``, ``top_k``, ``top_p``); ``beam`` W > 0 runs beam
    sampling of width W per mesh (:meth:`GPT.beam_search` with ``temperature`` as the scale of
    its Gumbel noise: one seed gives the same ``num`` meshes every time, different from one
    another; ``temperature`` 0 is deterministic beam search, every mesh the same).
    Decoded meshes have their close vertices merged (``merge_distance``, a fraction of the
    bounding-box diagonal; 0: equal bins only).

    ``precision`` (auto: bf16 on CUDA only): bf16 loads the GPT's weights as bf16
    (half the memory; its activations and KV cache are then bf16, the sampling softmax fp32) and
    runs the decoder under :func:`~meshgpt_model.train.loop.autocast`. ``compile``: torch.compile the GPT
    (:func:`~meshgpt_model.train.loop.compile_model`; each new sequence length compiles once
    more until dynamic shapes kick in, so it pays off for long runs only).

    Each mesh's OBJ and manifest line are written (and flushed) as soon as it is decoded, so an
    interruption keeps every finished mesh: Ctrl-C raises :class:`SamplingStopped` with the
    records written. ``progress``: a line first that says how long a mesh can run (the face
    limit in tokens), then progress inside each mesh on stderr (faces so far, tokens/s, an
    upper bound of the time left: a mesh may end at END sooner), a live line on a terminal,
    else one every ``progress_every`` seconds (:class:`~meshgpt_model.train.progress.Ticker`).
    """
    if beam and (top_k is not None or top_p is not None):
        raise ValueError("top-k/top-p apply to sampling; beam search (--beam > 0) does not use them (pass --beam 0)")
    if length_penalty is not None and not beam:
        raise ValueError("--length-penalty ranks beams; it needs --beam > 0")
    if prompt_from is not None and prefix is not None:
        raise ValueError("give a prefix (a partial mesh) or training prompts, not both")
    if max_faces < 0:
        raise ValueError("max_faces must be >= 0 (0: the model's limit)")
    if decode not in RULES:
        raise ValueError(f"unknown decoding rule {decode!r}; choose from {RULES}")
    dev = resolve_device(device)
    # bf16: the GPT's weights themselves (and with them its KV cache) are bf16, half the memory
    # of fp32 weights under autocast (which would also cast them at every step); the decoder
    # keeps fp32 weights and runs under autocast.
    bf16 = resolve_precision(precision, dev, training=False) == "bf16"
    model = MeshGPTRun.load(run, dev, gpt_dtype=torch.bfloat16 if bf16 else None)
    if compile:
        compile_model(model, dev, model.gpt.sampling_compile_targets())
    if not distinct_faces:
        if near_repeats:
            raise ValueError("--near-repeats widens --distinct-faces; it does nothing with --allow-repeated-faces")
        near = 0
    else:
        near = default_near_repeats(model.gpt.config) if near_repeats is None else near_repeats
        if not 0 <= near < model.per_face // 3:
            raise ValueError(f"--near-repeats must lie in 0..{model.per_face // 3 - 1} "
                             f"(a vertex is {model.per_face // 3} tokens), not {near}")
    amp = autocast(dev, "bf16" if bf16 else "fp32")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    generator = torch.Generator(device=dev).manual_seed(seed)
    records: list[dict] = []
    prompts = training_prompts(model, prompt_from, num, prompt_faces, seed) if prompt_from is not None else None
    prefixes = [p["tokens"] for p in prompts] if prompts else [list(prefix or [])] * num
    longest_prefix = max(len(p) for p in prefixes)
    per_face = model.per_face
    max_new = model.gpt.config.context_length - 1 - longest_prefix
    if max_faces:
        max_new = min(max_new, max_faces * per_face + 1 - longest_prefix)
        if max_new < 1:
            raise ValueError(f"the prefix already holds {longest_prefix // per_face} faces, max_faces is {max_faces}")
    # what a mesh can cost: the generate/beam_search step cap (the model's face limit bounds it too)
    longest = model.gpt.config.max_generated_faces * per_face + 1
    steps_cap = max(1, min(max_new, longest - min(len(p) for p in prefixes)))
    done = 0
    levels = model.levels
    how = f"beam search, width {beam}" if beam else f"sampling, {min(batch_size, num)} at a time"
    state = {"current": 0, "calls0": 0, "t_mesh": time.monotonic(), "rate": None, "n": 1}
    counter = _StepCounter(model.gpt)

    def describe() -> str:
        """Faces so far in the mesh (or batch) under way, tokens/s, and upper bounds of the time
        left: every mesh may run to ``steps_cap`` (it ends sooner when the model emits END)."""
        if done >= num:
            return f"{stem}: {len(records)}/{num} written [{duration(ticker.elapsed())}]"
        steps = max(0, counter.calls - state["calls0"] - 1)  # the first pass reads the prompt
        elapsed = time.monotonic() - state["t_mesh"]
        per_second = steps / elapsed if elapsed > 0 and steps else state["rate"]  # positions per second
        n = state["n"]
        first = len(prefixes[min(done, num - 1)]) // per_face
        label = f"{stem} {done + 1}/{num}" if n == 1 else f"{stem}s {done + 1}-{done + n}/{num}"
        text = f"{label}: {counted(first + steps // per_face, 'face')} so far ({steps:,} tokens"
        if per_second:
            left = max(0, steps_cap - steps) / per_second
            later = -(-max(0, num - done - n) // (1 if beam else batch_size)) * steps_cap / per_second
            text += (f", {per_second * n:,.0f} tokens/s), this {'mesh' if n == 1 else 'batch'} at most "
                     f"{duration(left)} more, all at most {duration(left + later)}")
        else:
            text += ")"
        return text + f"; {len(records)} written [{duration(ticker.elapsed())}]"

    ticker = Ticker(describe, every=progress_every, enabled=progress)
    if progress:
        more = " more" if longest_prefix else ""
        ticker.note(f"{stem}: {num} mesh{'es' if num != 1 else ''} from {run} on {dev.type}, {how}; each ends at END "
                    f"or after {steps_cap:,}{more} tokens ({steps_cap // per_face}{more} faces"
                    + (", --max-faces" if max_faces else ", the model's limit; --max-faces N stops sooner")
                    + f"); writing to {out}")
    manifest = open(out / "manifest.jsonl", "w")
    try:
        with ticker, noted_signals() as stop_if_signalled:
            while done < num:
                stop_if_signalled()  # a Ctrl-C whose exception a library swallowed stops here
                n = 1 if beam else min(batch_size, num - done)
                state.update(calls0=counter.calls, t_mesh=time.monotonic(), n=n)
                t = time.perf_counter()
                with amp:
                    if beam:
                        seqs = [model.gpt.beam_search(beam, max_new, prefix=prefixes[done], temperature=temperature,
                                                      generator=generator, length_penalty=length_penalty,
                                                      distinct_faces=distinct_faces, near=near)[0][0]]
                    else:
                        seqs = model.gpt.generate(n, max_new, temperature=temperature, top_k=top_k, top_p=top_p,
                                                  prefix=prefixes[done : done + n], generator=generator,
                                                  distinct_faces=distinct_faces, near=near)
                spent = time.perf_counter() - t
                steps = max(1, counter.calls - state["calls0"] - 1)
                state["rate"] = steps / spent if spent > 0 else None
                seconds = spent / len(seqs)
                for seq in seqs:
                    seq = list(seq)
                    with amp:
                        coords = decode_tokens(model, seq, decode)
                    ended = model.gpt.config.end_token in seq
                    path = out / f"{stem}-{done:04d}.obj"
                    written = write_soup(path, coords, levels, ended, merge_distance, f"meshgpt sample {done} from {run}")
                    structure = written.pop("structure")
                    rec = {**written, "tokens": len(seq),
                           "ended": ended, "beam": beam, "temperature": temperature, "decode": decode,
                           "distinct_faces": distinct_faces, "near_repeats": near,
                           "seconds": round(seconds, 4),
                           **({"prompt": {k: prompts[done][k] for k in ("id", "faces")}} if prompts else {}),
                           "structure": structure}
                    manifest.write(json.dumps(rec) + "\n")
                    manifest.flush()
                    records.append(rec)
                    done += 1
                    if progress:
                        ticker.note(f"wrote {path.name}: {counted(rec['faces'], 'face')}, {counted(rec['vertices'], 'vertex')}, "
                                    + ("ended with END" if ended else "stopped at the face limit (no END)")
                                    + f", {seconds:.1f} s")
    except KeyboardInterrupt as e:
        raise SamplingStopped(records, out, getattr(e, "signum", 2)) from None
    finally:
        manifest.close()
        counter.close()
    return records


def default_near_repeats(config: GPTConfig) -> int:
    """The ``near_repeats`` of :func:`sample_meshes` unless told: 1 for learned tokens of at least
    two residual levels per vertex (a face whose third vertex differs from an earlier face's only
    in its finest code decodes onto that face: measured on the micro benchmark, 0 of its 974
    training meshes hold such a pair and 18 of 105 samples did), 0 for coordinates (a vertex
    differing in its z bin alone is a different vertex)."""
    per_vertex = config.tokens_per_face // 3
    return 1 if config.tokens == "codes" and per_vertex >= 2 else 0


def training_prompts(model: MeshGPTRun, data: str | Path, num: int, faces: int, seed: int = 0,
                     splits=("train", "pretrain")) -> list[dict]:
    """``num`` prompts for the authors' inference: each the tokens of the first ``faces`` faces of
    a training mesh (its stored selected variant, un-augmented, encoded as in training), the
    meshes drawn with replacement from ``seed``. Returns ``{"id", "faces", "tokens"}`` per prompt;
    a mesh with no more than ``faces`` faces gives all but its last face."""
    if faces < 1:
        raise ValueError("prompt_faces must be at least 1")
    dataset = MeshTokenDataset(data, split=list(splits))
    if len(dataset) == 0:
        raise ValueError(f"{data} has no meshes in splits {list(splits)} to prompt with")
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(dataset), size=num)
    device = next(model.parameters()).device
    cache: dict[int, list[int]] = {}
    prompts = []
    for i in picks.tolist():
        if i not in cache:
            batch = collate_meshes([dataset[i]])
            batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
            cache[i] = [int(t) for t in model.sequences(batch)[0].tolist()]
        tokens = cache[i]
        n = min(faces, len(tokens) // model.per_face - 1)
        if n < 1:
            raise ValueError(f"training mesh {dataset.data[i].id} has a single face: nothing to prompt with")
        prompts.append({"id": dataset.data[i].id, "faces": n, "tokens": tokens[: n * model.per_face]})
    return prompts


def partial_prefix(run: str | Path, mesh_path: str | Path, up_axis: str = "y", device: str = "auto") -> list[int]:
    """The token prefix of a partial mesh: normalise, order, encode (whole faces)."""
    from meshgpt_data.mesh.quantize import face_adjacency, quantize_mesh
    from meshgpt_data.mesh.reading import load_clean_mesh

    model = MeshGPTRun.load(run, resolve_device(device))
    v, f, _ = load_clean_mesh(mesh_path, up_axis=up_axis)
    q, qf = quantize_mesh(v, f, model.levels)
    batch = collate_meshes([mesh_item(q, qf, face_adjacency(qf))])
    batch = {k: v.to(next(model.parameters()).device) if torch.is_tensor(v) else v for k, v in batch.items()}
    return [int(x) for x in model.sequences(batch)[0].tolist()]
