"""meshgpt models: MeshGPT's autoencoder and GPT, trained on meshgpt-data's datasets.

    from meshgpt_model import MeshTokenDataset, collate_meshes, MeshAutoencoder, AutoencoderConfig
    data = MeshTokenDataset("data/quickstart/tokenized")          # torch Dataset of meshes
    model = MeshAutoencoder(AutoencoderConfig.preset("tiny"))
    out = model(collate_meshes([data[0], data[1]]))                # out["loss"], out["codes"]

    from meshgpt_model import PeerDataset, peer_collate            # meshgpt-pytorch's inputs

The names below load on first use (torch is imported then, not by ``import meshgpt_model``).
"""

from __future__ import annotations

from meshgpt_data import __version__, lazy_exports

#: public name -> the module that defines it
_EXPORTS = {
    "MeshAutoencoder": "meshgpt_model.nn.autoencoder",
    "AutoencoderConfig": "meshgpt_model.nn.autoencoder",
    "GPT": "meshgpt_model.nn.gpt",
    "GPTConfig": "meshgpt_model.nn.gpt",
    "MeshTokenDataset": "meshgpt_model.train.data",
    "collate_meshes": "meshgpt_model.train.data",
    "BlockShuffleSampler": "meshgpt_model.train.data",
    "MeshGPTRun": "meshgpt_model.train.gpt_run",
    "sample_meshes": "meshgpt_model.inference.sample",
    "SampleOptions": "meshgpt_model.inference.sample",
    "PeerDataset": "meshgpt_model.train.peer",
    "peer_collate": "meshgpt_model.train.peer",
    "peer_item": "meshgpt_model.train.peer",
    "evaluate_generation": "meshgpt_model.evaluate.shape_metrics",
}
__all__ = ["__version__", *_EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
