"""Run ``meshgpt-model`` with a preset's fields replaced, for ablations of a preset's design
without a CLI option for every field:

    python bench/with_preset.py '{"autoencoder": {"sample_temperature": 0.1}}' micro -- \
        train autoencoder --data DATA --out RUN --preset micro --time-limit 10

The JSON maps a model (``autoencoder``, ``gpt``, ``train_autoencoder``, ``train_gpt``) to the
fields of preset NAME to replace (in :mod:`meshgpt_model.presets`); everything after ``--`` is the CLI's.
A GPT trained on such an autoencoder reads its vocabulary from the autoencoder's saved config,
so sampling and evaluation need no patch.
"""

from __future__ import annotations

import json
import sys


def patch(changes: dict, preset: str) -> None:
    from meshgpt_model import presets

    for model, fields in changes.items():
        if model == "autoencoder":
            presets.AUTOENCODER[preset] = {**presets.AUTOENCODER[preset], **fields}
        elif model == "gpt":
            presets.GPT[preset] = {**presets.GPT[preset], **fields}
        elif model in ("train_autoencoder", "train_gpt"):
            key = (model.split("_", 1)[1], preset)
            presets.TRAIN[key] = {**presets.TRAIN[key], **fields}
        else:
            raise SystemExit(f"unknown model {model!r}: autoencoder, gpt, train_autoencoder or train_gpt")


def main() -> None:
    if len(sys.argv) < 4 or "--" not in sys.argv:
        raise SystemExit(__doc__)
    split = sys.argv.index("--")
    changes, preset = json.loads(sys.argv[1]), sys.argv[2]
    patch(changes, preset)
    from meshgpt_model.cli import app

    sys.argv = ["meshgpt-model", *sys.argv[split + 1:]]
    app()


if __name__ == "__main__":
    main()
