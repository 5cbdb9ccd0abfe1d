"""Sampling meshes from a trained GPT run (``meshgpt-model sample`` and ``complete``).

:func:`sample_meshes` is the command's library side: :class:`SampleOptions` say what to generate,
:func:`generate_batch` turns prefixes into token sequences (no files, no progress),
:func:`decode_tokens` and :func:`write_soup` turn a sequence into a welded OBJ and its manifest
fields, and :class:`Manifest` appends one JSON line per mesh as soon as it is written.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from meshgpt_data.console.app import counted
from meshgpt_data.console.progress import Ticker, duration
from meshgpt_data.console.signals import noted_signals
from meshgpt_data.mesh.quantize import dequantize
from meshgpt_data.mesh.reading import obj_text
from meshgpt_data.mesh.structure import MERGE_FRACTION, soup_structure, soup_to_mesh

from ..nn.gpt import GPT, GPTConfig
from ..nn.vertex_decoding import DEFAULT_RULE, RULES
from ..train.device import autocast, compile_model, resolve_device, resolve_precision
from ..train.gpt_run import MeshGPTRun
from .prompts import training_prompts

# -------------------------------------------------------------------------------------------------
# One sequence to one mesh
# -------------------------------------------------------------------------------------------------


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


def tokens_to_mesh(model: MeshGPTRun, tokens: list[int], merge_distance: float = MERGE_FRACTION,
                   rule: str = "corner") -> tuple[np.ndarray, np.ndarray]:
    """Decode one generated sequence (:func:`decode_tokens`) into a welded mesh, close vertices
    merged (:func:`~meshgpt_data.mesh.structure.soup_to_mesh`)."""
    return soup_to_mesh(decode_tokens(model, tokens, rule), model.levels, merge_distance)


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write_soup(path: Path, coords: np.ndarray, levels: int, ended: bool | None, merge_distance: float,
               comment: str) -> dict:
    """One decoded mesh written as `sample` writes it: ``coords (F, 9)`` bins welded
    (:func:`~meshgpt_data.mesh.structure.soup_to_mesh`) into the OBJ at ``path``
    (atomically). Returns its manifest fields: ``file``, ``faces``, ``vertices`` and the soup's
    ``structure`` (:func:`meshgpt_data.mesh.structure.soup_structure`, read by `evaluate
    generation`)."""
    v, f = soup_to_mesh(coords, levels, merge_distance)
    _write_atomically(path, obj_text(v, f, comment))
    return {"file": path.name, "faces": int(len(f)), "vertices": int(len(v)),
            "structure": soup_structure(dequantize(coords.reshape(-1, 3), levels).reshape(-1, 3, 3), ended, levels)}


class Manifest:
    """``out/manifest.jsonl``, one JSON object per mesh, each line flushed as it is written (an
    interrupted run keeps the lines of its finished meshes)."""

    def __init__(self, path: Path):
        self._file = open(path, "w")

    def write(self, record: dict) -> None:
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Manifest:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -------------------------------------------------------------------------------------------------
# What to generate
# -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SampleOptions:
    """What :func:`sample_meshes` generates and how it writes it; the CLI's options of ``sample``
    and ``complete`` with the same defaults.

    - ``num`` meshes, ``stem``-NNNN.obj; ``seed``: the same seed, the same meshes.
    - ``beam`` 0 samples (``temperature``, ``top_k``, ``top_p``; ``batch_size`` at a time);
      ``beam`` W > 0 runs beam sampling of width W per mesh (:meth:`GPT.beam_search` with
      ``temperature`` as the scale of its Gumbel noise: one seed gives the same ``num`` meshes
      every time, different from one another; ``temperature`` 0 is deterministic beam search,
      every mesh the same). ``length_penalty``: beam search's end rule (None: the authors').
    - ``prefix``: whole faces of one partial mesh to continue (``complete``). ``prompt_from`` (a
      tokenized dataset, its training splits): the authors' inference instead, each mesh
      prompted with the first ``prompt_faces`` faces of a training shape drawn at random (seeded;
      :func:`~meshgpt_model.inference.prompts.training_prompts`), recorded in the manifest.
    - ``max_faces`` > 0 stops a mesh at that many faces (prefix included; a mesh cut there has
      ``ended`` false), 0 at the model's limit (:attr:`GPTConfig.max_generated_faces`: 767 for
      the paper preset's context, 800 for ``paper-800``).
    - ``decode``: how the autoencoder's logits become bins (:mod:`meshgpt_model.nn.vertex_decoding`;
      coordinate tokens are bins already); the sequences do not depend on it.
    - ``distinct_faces``: no face repeats an earlier one (:mod:`meshgpt_model.nn.face_rules`;
      False samples the model's distribution as it is); ``near_repeats`` (None:
      :func:`default_near_repeats`): a face that differs from an earlier one only in the last N
      tokens of its third vertex repeats it too.
    - ``merge_distance``: close vertices of a decoded mesh merge (a fraction of the bounding-box
      diagonal at 128 levels, as many bins on other grids; 0: equal bins only).
    - ``precision`` (auto: bf16 on CUDA only): bf16 loads the GPT's weights as bf16 (half the
      memory; its activations and KV cache are then bf16, the sampling softmax fp32) and runs
      the decoder under :func:`~meshgpt_model.train.device.autocast`. ``compile``: torch.compile
      the GPT's dense parts (each new sequence length compiles once more until dynamic shapes
      kick in, so it pays off for long runs only).
    - ``progress``: a line first that says how long a mesh can run, then progress inside each
      mesh on stderr, a live line on a terminal, else one every ``progress_every`` seconds.
    """

    num: int = 4
    temperature: float = 1.0
    top_k: int | None = None
    top_p: float | None = None
    beam: int = 0
    seed: int = 0
    device: str = "auto"
    batch_size: int = 8
    prefix: list[int] | None = None
    stem: str = "sample"
    progress: bool = True
    merge_distance: float = MERGE_FRACTION
    max_faces: int = 0
    precision: str = "auto"
    compile: bool = False
    length_penalty: float | None = None
    prompt_from: str | Path | None = None
    prompt_faces: int = 4
    progress_every: float = 30.0
    decode: str = DEFAULT_RULE
    distinct_faces: bool = True
    near_repeats: int | None = None

    def check(self) -> None:
        """ValueError for options that contradict each other."""
        if self.beam and (self.top_k is not None or self.top_p is not None):
            raise ValueError("top-k/top-p apply to sampling; beam search (--beam > 0) does not use them (pass --beam 0)")
        if self.length_penalty is not None and not self.beam:
            raise ValueError("--length-penalty ranks beams; it needs --beam > 0")
        if self.prompt_from is not None and self.prefix is not None:
            raise ValueError("give a prefix (a partial mesh) or training prompts, not both")
        if self.max_faces < 0:
            raise ValueError("max_faces must be >= 0 (0: the model's limit)")
        if self.decode not in RULES:
            raise ValueError(f"unknown decoding rule {self.decode!r}; choose from {RULES}")
        if not self.distinct_faces and self.near_repeats:
            raise ValueError("--near-repeats widens --distinct-faces; it does nothing with --allow-repeated-faces")


def default_near_repeats(config: GPTConfig) -> int:
    """The ``near_repeats`` of :func:`sample_meshes` unless told: 1 for learned tokens of at least
    two residual levels per vertex (a face whose third vertex differs from an earlier face's only
    in its finest code decodes onto that face; training meshes hardly ever hold such a pair,
    samples often do: docs/micro_benchmark.md), 0 for coordinates (a vertex differing in its z
    bin alone is a different vertex)."""
    per_vertex = config.tokens_per_face // 3
    return 1 if config.tokens == "codes" and per_vertex >= 2 else 0


def face_rule_near(options: SampleOptions, config: GPTConfig) -> int:
    """The ``near`` argument of the GPT's face rule for ``options`` (0 without the rule)."""
    if not options.distinct_faces:
        return 0
    near = default_near_repeats(config) if options.near_repeats is None else options.near_repeats
    per_vertex = config.tokens_per_face // 3
    if not 0 <= near < per_vertex:
        raise ValueError(f"--near-repeats must lie in 0..{per_vertex - 1} (a vertex is {per_vertex} tokens), not {near}")
    return near


def generate_batch(gpt: GPT, prefixes: list[list[int]], options: SampleOptions, max_new: int, near: int,
                   generator: torch.Generator) -> list[list[int]]:
    """Token sequences for ``prefixes`` (one beam search of the first with ``options.beam`` > 0,
    else one sampled sequence per prefix, all together): each the prefix, the generated tokens
    and END where the model stopped (:meth:`GPT.generate`, :meth:`GPT.beam_search`)."""
    o = options
    if o.beam:
        return [gpt.beam_search(o.beam, max_new, prefix=prefixes[0], temperature=o.temperature, generator=generator,
                                length_penalty=o.length_penalty, distinct_faces=o.distinct_faces, near=near)[0][0]]
    return gpt.generate(len(prefixes), max_new, temperature=o.temperature, top_k=o.top_k, top_p=o.top_p,
                        prefix=prefixes, generator=generator, distinct_faces=o.distinct_faces, near=near)


# -------------------------------------------------------------------------------------------------
# The command
# -------------------------------------------------------------------------------------------------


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


@torch.no_grad()
def sample_meshes(run: str | Path, out: str | Path, options: SampleOptions | None = None, **fields) -> list[dict]:
    """Generate ``options.num`` meshes with the GPT run at ``run``, write ``out/<stem>-<i>.obj``
    and ``out/manifest.jsonl``; returns the manifest's records. ``fields`` replace options
    (``sample_meshes(run, out, num=8, beam=6)``).

    Each mesh's OBJ and manifest line are written (and flushed) as soon as it is decoded, so an
    interruption keeps every finished mesh: Ctrl-C raises :class:`SamplingStopped` with the
    records written.
    """
    o = dataclasses.replace(options or SampleOptions(), **fields)
    o.check()
    dev = resolve_device(o.device)
    # bf16: the GPT's weights themselves (and with them its KV cache) are bf16, half the memory
    # of fp32 weights under autocast (which would also cast them at every step); the decoder
    # keeps fp32 weights and runs under autocast.
    bf16 = resolve_precision(o.precision, dev, training=False) == "bf16"
    model = MeshGPTRun.load(run, dev, gpt_dtype=torch.bfloat16 if bf16 else None)
    if o.compile:
        compile_model(model, dev, model.gpt.sampling_compile_targets())
    near = face_rule_near(o, model.gpt.config)
    amp = autocast(dev, "bf16" if bf16 else "fp32")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    generator = torch.Generator(device=dev).manual_seed(o.seed)
    num, per_face = o.num, model.per_face
    records: list[dict] = []
    prompts = training_prompts(model, o.prompt_from, num, o.prompt_faces, o.seed) if o.prompt_from is not None else None
    prefixes = [p["tokens"] for p in prompts] if prompts else [list(o.prefix or [])] * num
    longest_prefix = max(len(p) for p in prefixes)
    max_new = model.gpt.config.context_length - 1 - longest_prefix
    if o.max_faces:
        max_new = min(max_new, o.max_faces * per_face + 1 - longest_prefix)
        if max_new < 1:
            raise ValueError(f"the prefix already holds {longest_prefix // per_face} faces, max_faces is {o.max_faces}")
    # what a mesh can cost: the generate/beam_search step cap (the model's face limit bounds it too)
    longest = model.gpt.config.max_generated_faces * per_face + 1
    steps_cap = max(1, min(max_new, longest - min(len(p) for p in prefixes)))
    done = 0
    how = f"beam search, width {o.beam}" if o.beam else f"sampling, {min(o.batch_size, num)} at a time"
    state = {"calls0": 0, "t_mesh": time.monotonic(), "rate": None, "n": 1}
    counter = _StepCounter(model.gpt)

    def describe() -> str:
        """Faces so far in the mesh (or batch) under way, tokens/s, and upper bounds of the time
        left: every mesh may run to ``steps_cap`` (it ends sooner when the model emits END)."""
        if done >= num:
            return f"{o.stem}: {len(records)}/{num} written [{duration(ticker.elapsed())}]"
        steps = max(0, counter.calls - state["calls0"] - 1)  # the first pass reads the prompt
        elapsed = time.monotonic() - state["t_mesh"]
        per_second = steps / elapsed if elapsed > 0 and steps else state["rate"]  # positions per second
        n = state["n"]
        first = len(prefixes[min(done, num - 1)]) // per_face
        label = f"{o.stem} {done + 1}/{num}" if n == 1 else f"{o.stem}s {done + 1}-{done + n}/{num}"
        text = f"{label}: {counted(first + steps // per_face, 'face')} so far ({steps:,} tokens"
        if per_second:
            left = max(0, steps_cap - steps) / per_second
            later = -(-max(0, num - done - n) // (1 if o.beam else o.batch_size)) * steps_cap / per_second
            text += (f", {per_second * n:,.0f} tokens/s), this {'mesh' if n == 1 else 'batch'} at most "
                     f"{duration(left)} more, all at most {duration(left + later)}")
        else:
            text += ")"
        return text + f"; {len(records)} written [{duration(ticker.elapsed())}]"

    ticker = Ticker(describe, every=o.progress_every, enabled=o.progress)
    if o.progress:
        more = " more" if longest_prefix else ""
        ticker.note(f"{o.stem}: {num} mesh{'es' if num != 1 else ''} from {run} on {dev.type}, {how}; each ends at END "
                    f"or after {steps_cap:,}{more} tokens ({steps_cap // per_face}{more} faces"
                    + (", --max-faces" if o.max_faces else ", the model's limit; --max-faces N stops sooner")
                    + f"); writing to {out}")
    manifest = Manifest(out / "manifest.jsonl")
    try:
        with ticker, noted_signals() as stop_if_signalled:
            while done < num:
                stop_if_signalled()  # a Ctrl-C whose exception a library swallowed stops here
                n = 1 if o.beam else min(o.batch_size, num - done)
                state.update(calls0=counter.calls, t_mesh=time.monotonic(), n=n)
                t = time.perf_counter()
                with amp:
                    seqs = generate_batch(model.gpt, prefixes[done : done + n], o, max_new, near, generator)
                spent = time.perf_counter() - t
                steps = max(1, counter.calls - state["calls0"] - 1)
                state["rate"] = steps / spent if spent > 0 else None
                seconds = spent / len(seqs)
                for seq in seqs:
                    seq = list(seq)
                    with amp:
                        coords = decode_tokens(model, seq, o.decode)
                    ended = model.gpt.config.end_token in seq
                    path = out / f"{o.stem}-{done:04d}.obj"
                    written = write_soup(path, coords, model.levels, ended, o.merge_distance,
                                         f"meshgpt sample {done} from {run}")
                    structure = written.pop("structure")
                    rec = {**written, "tokens": len(seq),
                           "ended": ended, "beam": o.beam, "temperature": o.temperature, "decode": o.decode,
                           "distinct_faces": o.distinct_faces, "near_repeats": near,
                           "seconds": round(seconds, 4),
                           **({"prompt": {k: prompts[done][k] for k in ("id", "faces")}} if prompts else {}),
                           "structure": structure}
                    manifest.write(rec)
                    records.append(rec)
                    done += 1
                    if o.progress:
                        ticker.note(f"wrote {path.name}: {counted(rec['faces'], 'face')}, {counted(rec['vertices'], 'vertex')}, "
                                    + ("ended with END" if ended else "stopped at the face limit (no END)")
                                    + f", {seconds:.1f} s")
    except KeyboardInterrupt as e:
        raise SamplingStopped(records, out, getattr(e, "signum", 2)) from None
    finally:
        manifest.close()
        counter.close()
    return records
