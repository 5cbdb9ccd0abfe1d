"""MeshGPT's encoder-decoder that learns the triangle vocabulary, top-down in one file.

MeshGPT (Siddiqui et al., CVPR 2024), Sec. 3.1 "Learning Quantized Triangle Embeddings" and the
appendix sections "Architecture", "Residual Vector Quantization" and "Loss Functions":

1. features (:mod:`meshgpt_model.nn.features`): per face, the 9 dequantized coordinates with a
   sinusoidal encoding, the normal, the 3 angles and the area;
2. encoder E (:mod:`meshgpt_model.nn.encoder`): SAGEConv layers over the face graph -> 576 per face;
3. per-vertex residual VQ (:mod:`meshgpt_model.nn.quantizer`): 3 x 192 corner features, averaged per
   vertex, 2 levels over one shared codebook of 16384 -> D = 6 codes per face, corner-major
   ``(c0 l0, c0 l1, c1 l0, c1 l1, c2 l0, c2 l1)``;
4. decoder G (:mod:`meshgpt_model.nn.decoder`): 1D ResNet-34 over the faces in dataset order -> 9 x 128
   logits per face;
5. loss: cross-entropy against targets smoothed over neighbouring bins, plus the commitment loss.

Batches are :func:`meshgpt_model.train.data.collate_meshes` dicts. Checkpoints are a directory holding
``model.safetensors`` (weights and buffers, never a pickle) and ``config.json`` (this module's
:class:`AutoencoderConfig`, with a format name and version that :meth:`MeshAutoencoder.load`
checks).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_model
from torch import nn

from .. import presets
from .checkpoints import WEIGHTS_FILE, checkpoint_meta, read_model_config, save_model_dir
from .decoder import ResNetDecoder
from .encoder import FACE_GRAPHS, FaceGraphEncoder, batch_face_graph, batch_vertex_face_graph
from .features import dequantize, face_feature_dim, face_features
from .quantizer import GRADIENT_ESTIMATORS, VertexResidualQuantizer
from .vertex_decoding import RULES, vertex_bins

#: Name and version written to ``config.json``; :meth:`MeshAutoencoder.load` refuses others.
CHECKPOINT_FORMAT = "meshgpt-autoencoder"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class AutoencoderConfig:
    """Sizes and training constants of :class:`MeshAutoencoder`; the defaults are the paper's.

    Where each default comes from ("paper" = arXiv 2311.15475; "official" = the authors' code
    release, for numbers the paper's text leaves out, its architecture being given as a figure):

    - ``levels`` 128: Sec. 3.3 and appendix "Architecture", coordinates in 128 classes.
    - ``num_frequencies`` 10: official (the paper says only "positionally encoded").
    - ``encoder_widths`` (64, 128, 256, 256, 576): the last is the paper's 576 (appendix RVQ);
      the depth and the others are official.
    - ``code_dim`` 192 and ``rq_depth`` 2: Sec. 3.3 "depth of 2, yielding D = 6 embeddings per
      face, each with dimension 192".
    - ``codebook_size`` 16384: appendix "Architecture".
    - ``ema_decay`` 0.99, ``sample_temperature`` 0.1: paper (EMA updates, stochastic sampling
      after RQ-VAE) with the official values.
    - ``commitment_weight`` 1.0 and ``commitment_reduction`` ``"sum"``: paper (the appendix adds
      L_commit, summed over the RQ levels, to the loss unweighted); the authors' code takes the
      mean over levels (``"mean"``, weight 1.0); earlier versions of this code used 0.1 x sum.
    - ``face_graph`` ``"edge"``: which faces the encoder's graph connects, faces sharing an edge
      (the paper: "neighboring faces") or ``"vertex"``, faces sharing a vertex (the authors' code,
      trimesh ``face_neighborhood``; an 80-face icosphere has 120 edge pairs, 450 vertex pairs).
    - ``gradient_estimator`` ``"straight-through"``: the paper's (Sec. 3.1); ``"rotation"`` is the
      rotation trick (see :data:`~meshgpt_model.nn.quantizer.GRADIENT_ESTIMATORS`).
    - ``decoder_blocks`` (3, 4, 6, 3): ResNet-34 (Sec. 3.1); ``decoder_widths`` (512, 384, 384, 320):
      official.
    - ``smoothing_kernel`` (2, 10, 200, 10, 2): official; the paper says only "a smoothening
      kernel applied across the one-hot probability distribution".
    - ``kmeans_init`` and ``dead_code_threshold``: not in the paper; codebook initialisation by
      k-means and re-seeding of codes used less than 0.1 of the mean, which keep a 16384-code EMA
      codebook from collapsing to a few codes. ``kmeans_init_vectors`` (2 x the codebook size;
      the k-means holds a vectors x codes distance matrix, 2 GB here): how many vertex features it sees, gathered from as many training meshes as it
      takes before the first step (:meth:`MeshAutoencoder.initialise_codebook`); one
      micro-batch holds ~3,000 (the library then draws most of 16,384 codes as duplicates).
      Without that call the library k-means the first batch it quantizes.
    """

    levels: int = 128
    num_frequencies: int = 10
    encoder_widths: tuple[int, ...] = (64, 128, 256, 256, 576)
    code_dim: int = 192
    codebook_size: int = 16384
    rq_depth: int = 2
    ema_decay: float = 0.99
    sample_temperature: float = 0.1
    kmeans_init: bool = True
    kmeans_iters: int = 10
    kmeans_init_vectors: int = 32768
    dead_code_threshold: float = 0.1
    commitment_weight: float = 1.0
    commitment_reduction: str = "sum"
    face_graph: str = "edge"
    gradient_estimator: str = "straight-through"
    decoder_widths: tuple[int, ...] = (512, 384, 384, 320)
    decoder_blocks: tuple[int, ...] = (3, 4, 6, 3)
    smoothing_kernel: tuple[float, ...] = (2.0, 10.0, 200.0, 10.0, 2.0)

    def __post_init__(self):
        # Lists arrive from JSON; keep the dataclass hashable and its fields one type.
        for name in ("encoder_widths", "decoder_widths", "decoder_blocks", "smoothing_kernel"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.encoder_widths[-1] != 3 * self.code_dim:
            raise ValueError(
                f"the encoder's last width ({self.encoder_widths[-1]}) must be 3 x code_dim "
                f"({3 * self.code_dim}): each face feature splits into one feature per corner"
            )
        if len(self.decoder_widths) != len(self.decoder_blocks):
            raise ValueError("decoder_widths and decoder_blocks need one entry per stage")
        if len(self.smoothing_kernel) % 2 != 1 or min(self.smoothing_kernel) < 0:
            raise ValueError("smoothing_kernel must have an odd number of non-negative weights")
        if self.commitment_reduction not in ("sum", "mean"):
            raise ValueError(f"commitment_reduction must be 'sum' or 'mean', not {self.commitment_reduction!r}")
        if self.gradient_estimator not in GRADIENT_ESTIMATORS:
            raise ValueError(f"gradient_estimator must be one of {GRADIENT_ESTIMATORS}, not {self.gradient_estimator!r}")
        if self.face_graph not in FACE_GRAPHS:
            raise ValueError(f"face_graph must be one of {FACE_GRAPHS}, not {self.face_graph!r}")
        if not 0.0 <= self.dead_code_threshold < 1.0:
            raise ValueError("dead_code_threshold is a fraction of the mean code use, in [0, 1)")

    @property
    def codes_per_face(self) -> int:
        """D: 3 corners x ``rq_depth`` levels (6 in the paper)."""
        return 3 * self.rq_depth

    @classmethod
    def preset(cls, name: str) -> AutoencoderConfig:
        """The config of preset ``name`` (:data:`meshgpt_model.presets.AUTOENCODER`): ``"paper"``,
        the sizes above; ``"tiny"``, under a million parameters that train on a CPU in minutes;
        ``"micro"``, the micro benchmark's."""
        return cls(**presets.fields("autoencoder", name))

    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_dict(cls, d: dict) -> AutoencoderConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown AutoencoderConfig fields: {sorted(unknown)}")
        return cls(**d)


def smoothing_matrix(levels: int, kernel: tuple[float, ...]) -> torch.Tensor:
    """Row ``t`` is the training target for true bin ``t``: ``kernel`` centred on ``t``, cut at
    the ends of the range and renormalised to sum 1 (appendix "Loss Functions": w =
    smooth(one-hot(V))). Nearby bins are physically close positions, so predicting them costs less
    than predicting a far bin.

    Shapes: -> ``(levels, levels)`` float32.
    """
    k = torch.tensor(kernel, dtype=torch.float32)
    r = len(kernel) // 2
    offset = torch.arange(levels)[None, :] - torch.arange(levels)[:, None]  # (t, k): k - t
    w = torch.where(offset.abs() <= r, k[(offset + r).clamp(0, 2 * r)], torch.zeros(()))
    return w / w.sum(1, keepdim=True)


def face_coordinates(vertices: torch.Tensor, faces: torch.Tensor, face_mask: torch.Tensor) -> torch.Tensor:
    """The 9 discrete coordinates of every face, corner by corner, ``-1`` on padded faces.

    Shapes: vertices ``(B, V, 3)`` int, faces ``(B, F, 3)`` int, face_mask ``(B, F)`` bool
    -> ``(B, F, 9)`` int64 (v0 xyz, v1 xyz, v2 xyz).
    """
    b = torch.arange(vertices.shape[0], device=vertices.device)[:, None, None]
    corners = vertices[b, faces.clamp_min(0)]  # (B, F, 3, 3)
    coords = corners.reshape(*faces.shape[:2], 9).long()  # (B, F, 9)
    return coords.masked_fill(~face_mask[..., None], -1)


def packed_rows(x: torch.Tensor, face_index: torch.Tensor) -> torch.Tensor:
    """``x[face_mask]`` without the mask: the rows ``face_index`` of ``x`` flattened over its
    first two dimensions (a boolean mask would make a GPU wait for its count).

    Shapes: ``(B, F, ...)``, ``(N,)`` int64 -> ``(N, ...)``."""
    return x.flatten(0, 1).index_select(0, face_index)


def padded_rows(rows: torch.Tensor, face_mask: torch.Tensor, face_index: torch.Tensor, fill: int = -1) -> torch.Tensor:
    """The inverse of :func:`packed_rows`: ``rows`` back at ``face_index``, ``fill`` elsewhere.

    Shapes: ``(N, ...)`` -> ``(B, F, ...)`` after ``face_mask (B, F)``."""
    b, f = face_mask.shape
    out = rows.new_full((b * f, *rows.shape[1:]), fill)
    return out.index_copy_(0, face_index, rows).view(b, f, *rows.shape[1:])


def vertex_arguments(batch: dict) -> tuple:
    """What the quantizer averages over: ``(corner_vertex_ids, vertices)`` for
    :meth:`~meshgpt_model.nn.quantizer.VertexResidualQuantizer.forward`; ``vertices`` is the
    batch's packed ``(corner_vertex, vertex_uses)`` when collate_meshes gave them, else None."""
    if "corner_vertex" in batch:
        return None, (batch["corner_vertex"], batch["vertex_uses"])
    return corner_vertex_ids(batch), None


def corner_vertex_ids(batch: dict) -> torch.Tensor:
    """The vertex of every real face's corners, numbered uniquely across the batch (mesh ``b``'s
    vertex ``v`` is ``b * V + v``): what the quantizer averages corner features over.

    Shapes: faces ``(B, F, 3)``, face_mask ``(B, F)`` -> ``(N, 3)`` int64, packed row-major.
    """
    mask = batch["face_mask"]
    row = torch.arange(mask.shape[0], device=mask.device)[:, None, None]
    return (row * batch["vertices"].shape[1] + batch["faces"])[mask]


class MeshAutoencoder(nn.Module):
    """MeshGPT's vocabulary learner: graph encoder, per-vertex residual VQ, ResNet decoder.

    Train mode updates the codebook by EMA and samples codes stochastically; eval mode uses
    running batch-norm statistics and nearest codes, so it is deterministic and a mesh's result
    does not depend on the rest of its batch.

    Batch keys used (see :func:`meshgpt_model.train.data.collate_meshes`): ``vertices (B, V, 3)``,
    ``faces (B, F, 3)``, ``face_mask (B, F)``, ``adjacency (B, E, 2)``, ``adjacency_counts (B,)``;
    tensors are moved to the model's device.
    """

    def __init__(self, config: AutoencoderConfig | None = None):
        super().__init__()
        config = config or AutoencoderConfig()
        self.config = config
        self.encoder = FaceGraphEncoder(face_feature_dim(config.num_frequencies), config.encoder_widths)
        self.quantizer = VertexResidualQuantizer(
            dim=config.code_dim,
            codebook_size=config.codebook_size,
            depth=config.rq_depth,
            ema_decay=config.ema_decay,
            sample_temperature=config.sample_temperature,
            kmeans_init=config.kmeans_init,
            kmeans_iters=config.kmeans_iters,
            dead_code_threshold=config.dead_code_threshold,
            commitment_reduction=config.commitment_reduction,
            gradient_estimator=config.gradient_estimator,
        )
        self.decoder = ResNetDecoder(
            3 * config.code_dim, config.decoder_widths, config.decoder_blocks, config.levels
        )
        # Derived from the config, so not saved in checkpoints.
        smoothing = smoothing_matrix(config.levels, config.smoothing_kernel)
        self.register_buffer("target_smoothing", smoothing, persistent=False)

    # ---------------------------------------------------------------------------------------
    # The pipeline, one step per method
    # ---------------------------------------------------------------------------------------

    def _prepare(self, batch: dict) -> dict:
        """The tensors this model reads, on its device, checked."""
        device = self.target_smoothing.device
        keys = ("vertices", "faces", "face_mask", "adjacency", "adjacency_counts")
        missing = [k for k in keys if k not in batch]
        if missing:
            raise KeyError(f"batch lacks {missing}; build it with meshgpt_model.train.data.collate_meshes")
        out = {k: batch[k].to(device) for k in keys}
        # The packed indices and sizes collate_meshes computed on the host; without them (a batch
        # built by hand), found here, each a wait for the device on a GPU.
        packed = batch.get("packed")
        if packed is not None:
            out.update({k: v.to(device) for k, v in packed.items()})
        else:
            out["face_index"] = out["face_mask"].reshape(-1).nonzero().squeeze(1)  # (N,)
        if not out["face_index"].numel():
            raise ValueError("the batch has no faces")
        sizes = batch.get("sizes")
        if sizes is not None:
            top = sizes["max_coordinate"]
        else:
            real = out["vertices"][out["vertices"] >= 0]
            top = int(real.max()) if real.numel() else -1
        if top >= self.config.levels:
            raise ValueError(f"vertex coordinates reach {top}, past the {self.config.levels} levels")
        return out

    def encode_faces(self, batch: dict) -> torch.Tensor:
        """Encoder output for the real faces of the batch, packed row-major (``z[face_mask]`` order).

        Shapes: -> ``(N, 3 * code_dim)`` with ``N = face_mask.sum()`` (576 wide in the paper).
        """
        batch = self._prepare(batch)
        return self._encode(batch)

    def _encode(self, batch: dict) -> torch.Tensor:
        mask = batch["face_mask"]
        coords = packed_rows(face_coordinates(batch["vertices"], batch["faces"], mask), batch["face_index"])  # (N, 9)
        triangles = dequantize(coords, self.config.levels).reshape(-1, 3, 3)  # (N, 3, 3)
        x = face_features(triangles, self.config.num_frequencies)  # (N, 196)
        if self.config.face_graph == "vertex":
            edge_index = batch_vertex_face_graph(mask, batch["faces"])  # (2, 2E)
        elif "edge_index" in batch:
            edge_index = batch["edge_index"]  # (2, 2E), from collate_meshes
        else:
            edge_index = batch_face_graph(mask, batch["adjacency"], batch["adjacency_counts"])  # (2, 2E)
        return self.encoder(x, edge_index)  # (N, 576)

    def _quantize(self, batch: dict, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        corners = z.reshape(-1, 3, self.config.code_dim)  # (N, 3, 192)
        return self.quantizer(corners, *vertex_arguments(batch))  # (N, 3, 192), (N, 3, 2), ()

    def _decode(self, quantized: torch.Tensor, face_mask: torch.Tensor,
                face_index: torch.Tensor | None = None) -> torch.Tensor:
        """Decoder over the sequence of face embeddings. (N, 3, d) packed -> (B, F, 9, levels)."""
        b, f = face_mask.shape
        if face_index is None:
            face_index = face_mask.reshape(-1).nonzero().squeeze(1)
        embeddings = quantized.new_zeros(b * f, 3 * self.config.code_dim)  # (B F, 576)
        embeddings.index_copy_(0, face_index, quantized.reshape(quantized.shape[0], -1))  # corners concatenated
        return self.decoder(embeddings.view(b, f, -1), face_mask, face_index)  # (B, F, 9, 128)

    def reconstruction_loss(
        self, logits: torch.Tensor, targets: torch.Tensor, face_mask: torch.Tensor,
        face_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Cross-entropy against smoothed targets, mean over the real faces' coordinates.

        The appendix sums over faces; the mean keeps the loss scale (and the learning rate) the
        same whatever the batch's face count.

        Shapes: logits ``(B, F, 9, levels)``, targets ``(B, F, 9)`` int, face_mask ``(B, F)``,
        face_index ``(N,)`` (:func:`~meshgpt_model.train.data.packed_batch`; found from the mask
        when None).
        """
        if face_index is None:
            face_index = face_mask.reshape(-1).nonzero().squeeze(1)
        log_probs = F.log_softmax(packed_rows(logits, face_index).float(), dim=-1)  # (N, 9, levels)
        soft = self.target_smoothing[packed_rows(targets, face_index)]  # (N, 9, levels)
        return -(soft * log_probs).sum(-1).mean()

    # ---------------------------------------------------------------------------------------
    # Public API
    # ---------------------------------------------------------------------------------------

    def forward(self, batch: dict) -> dict:
        """Encode, quantize, decode and score a batch.

        Returns a dict:
            loss: ``()`` recon_loss + commitment_weight * commit_loss, what to minimise.
            recon_loss: ``()`` smoothed cross-entropy (:meth:`reconstruction_loss`).
            commit_loss: ``()`` appendix L_commit, unweighted (computed in eval mode too).
            logits: ``(B, F, 9, levels)``; rows of padded faces are meaningless.
            codes: ``(B, F, D)`` int64 codebook indices, corner-major; ``-1`` on padded faces.
            triangle_accuracy: ``()`` fraction of real faces whose 9 argmax coordinates are all
                right.
        """
        batch = self._prepare(batch)
        mask, index = batch["face_mask"], batch["face_index"]
        z = self._encode(batch)  # (N, 576)
        quantized, codes, commit_loss = self._quantize(batch, z)  # (N, 3, 192), (N, 3, 2), ()
        logits = self._decode(quantized, mask, index)  # (B, F, 9, 128)

        targets = face_coordinates(batch["vertices"], batch["faces"], mask)  # (B, F, 9)
        recon_loss = self.reconstruction_loss(logits, targets, mask, index)
        with torch.no_grad():
            exact = (packed_rows(logits, index).argmax(-1) == packed_rows(targets, index)).all(-1)  # (N,)
            triangle_accuracy = exact.float().mean()

        padded_codes = padded_rows(codes.reshape(codes.shape[0], -1), mask, index)  # (B, F, 6)
        return {
            "loss": recon_loss + self.config.commitment_weight * commit_loss,
            "recon_loss": recon_loss,
            "commit_loss": commit_loss,
            "logits": logits,
            "codes": padded_codes,
            "triangle_accuracy": triangle_accuracy,
        }

    @torch.no_grad()
    def initialise_codebook(self, batches) -> int:
        """k-means initialisation of the codebook from the vertex features of several batches
        (an iterable of :func:`~meshgpt_model.train.data.collate_meshes` batches, read until
        ``config.kmeans_init_vectors`` vertices are gathered), before the first training step.

        The features are the encoder's in train mode, as the first step will see them; the batch
        norms' running statistics are restored afterwards, so the pass leaves no trace but the
        codebook. Returns the number of vectors used; 0 (nothing done) when ``kmeans_init`` is
        off or the codebook is initialised already (a resumed run, a loaded checkpoint)."""
        shared = self.quantizer.rvq.layers[0]._codebook
        if not self.config.kmeans_init or bool(shared.initted):
            return 0
        norms = [m for m in self.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        saved = [{k: v.clone() for k, v in m.state_dict().items()} for m in norms]
        was_training = self.training
        self.train()
        vectors, count = [], 0
        try:
            with torch.autocast(self.target_smoothing.device.type, enabled=False):
                for batch in batches:
                    batch = self._prepare(batch)
                    corners = self._encode(batch).float().reshape(-1, 3, self.config.code_dim)
                    z, _ = self.quantizer.vertex_means(corners, *vertex_arguments(batch))  # (U, dim)
                    vectors.append(z)
                    count += len(z)
                    if count >= self.config.kmeans_init_vectors:
                        break
        finally:
            for m, state in zip(norms, saved):
                m.load_state_dict(state)
            self.train(was_training)
        if not vectors:
            return 0
        data = torch.cat(vectors)[: self.config.kmeans_init_vectors]
        self.quantizer.initialise(data)
        return len(data)

    @torch.no_grad()
    def encode(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """The token stacks of a batch: ``codes (B, F, D)`` int64 (``-1`` on padded faces) and
        ``face_mask (B, F)``. Call in eval mode: train mode samples codes and moves the codebook.
        Runs in float32 even under an autocast context."""
        batch = self._prepare(batch)
        mask = batch["face_mask"]
        # Always fp32, whatever autocast the caller runs under (bf16 moves ~1 % of the codes):
        # the GPT's training tokens, sampling prefixes and `encode` must be the same codes.
        with torch.autocast(mask.device.type, enabled=False):
            _, codes, _ = self._quantize(batch, self._encode(batch))  # (N, 3, 2)
        return padded_rows(codes.reshape(codes.shape[0], -1), mask, batch["face_index"]), mask  # (B, F, 6)

    def decode_codes(self, codes: torch.Tensor, face_mask: torch.Tensor, rule: str = "corner") -> dict:
        """Decode token stacks (from :meth:`encode` or a transformer) into faces.

        Each corner's embedding is the sum of its ``rq_depth`` code embeddings, the three corners
        are concatenated (Sec. 3.1, the equation for z_hat_i) and the sequence is decoded.

        Args:
            codes: ``(B, F, D)`` int64, corner-major; entries on padded faces are ignored.
            face_mask: ``(B, F)`` bool, True on real faces.
            rule: how logits become bins (:mod:`meshgpt_model.nn.vertex_decoding`): ``"corner"``,
                each corner's argmax; ``"vertex"``, one position per code tuple, distinct
                within a face.

        Returns a dict: ``logits (B, F, 9, levels)`` and ``coordinates (B, F, 9)`` int64, the
        bins (v0 xyz, v1 xyz, v2 xyz), ``-1`` on padded faces.
        """
        if rule not in RULES:
            raise ValueError(f"unknown decoding rule {rule!r}; choose from {RULES}")
        device = self.target_smoothing.device
        codes, face_mask = codes.to(device), face_mask.to(device)
        if codes.ndim != 3 or codes.shape[-1] != self.config.codes_per_face:
            raise ValueError(
                f"codes must be (B, F, {self.config.codes_per_face}), not {tuple(codes.shape)}"
            )
        real = codes[face_mask].reshape(-1, 3, self.config.rq_depth)  # (N, 3, 2)
        if real.numel() and (int(real.min()) < 0 or int(real.max()) >= self.config.codebook_size):
            raise ValueError(f"codes must lie in 0..{self.config.codebook_size - 1} on real faces")
        quantized = self.quantizer.lookup(real)  # (N, 3, 192)
        logits = self._decode(quantized, face_mask)  # (B, F, 9, 128)
        coordinates = logits.argmax(-1).masked_fill(~face_mask[..., None], -1)  # (B, F, 9)
        if rule == "vertex":
            log_probs = F.log_softmax(logits.float(), -1).cpu().numpy()
            rows = codes.cpu().numpy()
            mask = face_mask.cpu().numpy()
            for b in range(len(rows)):
                m = mask[b]
                f = int(m.sum())
                bins = vertex_bins(rows[b][m].reshape(f, 3, -1), log_probs[b][m].reshape(f, 3, 3, -1))
                coordinates[b][torch.from_numpy(m).to(device)] = torch.from_numpy(bins).to(device)
        return {"logits": logits, "coordinates": coordinates}

    def compile_targets(self) -> list[nn.Module]:
        """What ``--compile`` compiles: the graph encoder and the ResNet decoder (the quantizer's
        shapes depend on the data: unique vertices per batch)."""
        return [self.encoder, self.decoder]

    def flops_per_face(self) -> float:
        """Training FLOPs per face (forward + backward), estimated as 6 x parameters: every
        encoder layer and every decoder convolution applies its weights once per face
        (a kernel-3 conv's 3 taps are all in its weight count)."""
        return 6.0 * self.num_parameters()

    def num_parameters(self) -> int:
        """Trained parameters (the EMA codebook is a buffer and not counted; it holds
        ``codebook_size * code_dim`` more numbers)."""
        return sum(p.numel() for p in self.parameters())

    def save(self, directory: str | Path) -> Path:
        """Write ``model.safetensors`` and ``config.json`` into ``directory`` (created if needed;
        :mod:`~meshgpt_model.nn.checkpoints`). The codebook is shared by all RQ levels and stored
        once. Returns the directory."""
        return save_model_dir(self, directory, checkpoint_meta(CHECKPOINT_FORMAT, CHECKPOINT_VERSION, self.config.to_dict()))

    @classmethod
    def load(cls, directory: str | Path, device: str | torch.device = "cpu") -> MeshAutoencoder:
        """Rebuild a model from :meth:`save`'s directory, in eval mode, on ``device``."""
        config = read_model_config(directory, CHECKPOINT_FORMAT, CHECKPOINT_VERSION)
        model = cls(AutoencoderConfig.from_dict(config)).to(device)
        load_model(model, str(Path(directory) / WEIGHTS_FILE), strict=True, device=str(device))
        return model.eval()
