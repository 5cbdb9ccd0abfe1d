"""Every named preset of the two models and their training, in one place.

A preset is the set of fields that differ from a config's defaults (the paper's):
:data:`AUTOENCODER` for :class:`~meshgpt_model.nn.autoencoder.AutoencoderConfig`, :data:`GPT`
for :class:`~meshgpt_model.nn.gpt.GPTConfig`, :data:`TRAIN` for
:class:`~meshgpt_model.train.config.TrainConfig` (every field, per model). The configs'
``preset(name)`` and :func:`~meshgpt_model.train.config.train_config` read them; the CLI's
``--preset`` choices are :func:`names`. Plain values only, so this module imports nothing of the
package and every layer may read it. Why each preset has the values it has:
docs/training.md and docs/micro_benchmark.md.
"""

from __future__ import annotations

#: AutoencoderConfig fields per preset.
AUTOENCODER: dict[str, dict] = {
    # Appendix "Architecture" and the authors' code: the config's defaults.
    "paper": {},
    # Under a million parameters that train on a CPU in minutes (the mini benchmark, tests, smoke
    # runs): the paper's structure, narrower; 4,096 codes of 32 for the 2.1M positions of a
    # 128-level grid, three RQ levels per vertex (D = 9), nearest codes in training and the
    # rotation trick (they learned faster than the paper's two levels and straight-through).
    "tiny": dict(
        encoder_widths=(192, 192, 96),
        code_dim=32,
        codebook_size=4096,
        kmeans_init_vectors=16384,
        rq_depth=3,
        sample_temperature=0.0,
        gradient_estimator="rotation",
        decoder_widths=(128, 128, 128, 128),
        decoder_blocks=(1, 1, 1, 1),
    ),
}
# The micro benchmark's (pipelines/micro_meshgpt.sh): the tiny model with 1,024 codes, enough for
# a 32-level grid and cheaper per step (the nearest-code search and the EMA update scale with the
# codebook).
AUTOENCODER["micro"] = {**AUTOENCODER["tiny"], "codebook_size": 1024, "kmeans_init_vectors": 8192}

#: GPTConfig fields per preset.
GPT: dict[str, dict] = {
    # Appendix "Architecture": the config's defaults, context 4608 (767 faces of codes).
    "paper": {},
    # The paper's model with a context that holds the dataset's 800-face meshes whole:
    # 6 x 800 codes + START + END = 4802 positions.
    "paper-800": dict(context_length=4802),
    # For the autoencoder's tiny preset (4,096 codes of 32, D = 9); a context of 256 faces + START.
    "tiny": dict(vocab_size=4097, code_dim=32, codes_per_face=9, context_length=2305, n_layer=2, n_head=4,
                 n_embd=128),
    # The micro benchmark's: the micro autoencoder's 1,024 codes, D = 9, shapes of at most 96
    # faces; four flat layers (the paper's layout), each code read as its projected codebook
    # embedding plus a learned row (it learned faster than the embedding alone).
    "micro": dict(vocab_size=1025, code_dim=32, codes_per_face=9, max_faces=96, context_length=9 * 96 + 1,
                  n_layer=4, n_head=4, n_embd=128, code_inputs="both"),
}

_PAPER_GPT_TRAIN = dict(lr=1e-4, weight_decay=0.1, betas=(0.9, 0.95), amsgrad=False,
                        warmup_steps=2000, schedule="cosine", min_lr=6e-5, batch_size=8, grad_accum=8)
_TINY_AUTOENCODER_TRAIN = dict(lr=2e-3, weight_decay=0.01, betas=(0.9, 0.99), amsgrad=False,
                               warmup_steps=100, schedule="constant", min_lr=0.0, batch_size=8, grad_accum=1)

#: Optimiser and batch fields of TrainConfig per (model, preset).
TRAIN: dict[tuple[str, str], dict] = {
    # The paper's lr 1e-4; the authors' code: AdamW weight decay 0.1, 2,000 warm-up steps, a
    # cosine to 6e-5, AMSGrad with torch's betas for the autoencoder and betas (0.9, 0.95) for
    # the GPT; an effective batch of 64 in one process.
    ("autoencoder", "paper"): dict(lr=1e-4, weight_decay=0.1, betas=(0.9, 0.999), amsgrad=True,
                                   warmup_steps=2000, schedule="cosine", min_lr=6e-5, batch_size=8, grad_accum=8),
    ("gpt", "paper"): _PAPER_GPT_TRAIN,
    ("gpt", "paper-800"): dict(_PAPER_GPT_TRAIN),
    # Sized to learn on 2 CPU cores in minutes (the paper's rate at batch 64 leaves the tiny
    # autoencoder untrained after 15 CPU minutes): higher rates, batch 8, a short warm-up.
    ("autoencoder", "tiny"): _TINY_AUTOENCODER_TRAIN,
    ("gpt", "tiny"): dict(lr=1e-3, weight_decay=0.01, betas=(0.9, 0.95), amsgrad=False,
                          warmup_steps=100, schedule="constant", min_lr=0.0, batch_size=8, grad_accum=1),
    # The micro benchmark's: the tiny settings, the autoencoder at batch 32, the GPT's rate decayed
    # by a cosine to a tenth (over the clock with --time-limit).
    ("autoencoder", "micro"): {**_TINY_AUTOENCODER_TRAIN, "batch_size": 32},
    ("gpt", "micro"): dict(lr=1e-3, weight_decay=0.01, betas=(0.9, 0.95), amsgrad=False,
                           warmup_steps=100, schedule="cosine", min_lr=1e-4, batch_size=8, grad_accum=1),
}

_MODELS = {"autoencoder": AUTOENCODER, "gpt": GPT}


def names(model: str) -> tuple[str, ...]:
    """The presets of ``model`` ("autoencoder" or "gpt"), in the order they are listed."""
    return tuple(_MODELS[model])


def fields(model: str, name: str) -> dict:
    """A copy of preset ``name``'s config fields for ``model`` ("autoencoder" or "gpt")."""
    table = _MODELS[model]
    if name not in table:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(table)}")
    return dict(table[name])


def train_fields(model: str, name: str) -> dict:
    """A copy of the training fields of ``model`` ("autoencoder" or "gpt") under preset ``name``."""
    if (model, name) not in TRAIN:
        known = sorted(p for m, p in TRAIN if m == model)
        raise ValueError(f"no training preset {name!r} for the {model}; choose from {known}")
    return dict(TRAIN[(model, name)])
