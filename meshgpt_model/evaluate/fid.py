"""FID and KID between two folders of rendered images, with a hand-written Inception-v3.

The feature network is the FID variant of Inception-v3: the TensorFlow "2015-12-05" graph that
Heusel et al. used for FID, in the PyTorch port that pytorch-fid ships as
``pt_inception-2015-12-05-6726825d.pth``. Features are the 2048-d "pool3" activations (global
average pool after ``Mixed_7c``). Parameter and buffer names follow torchvision's ``Inception3``
layout, so that file loads as it is.

Why hand-written: torch-fidelity, pytorch-fid and clean-fid all import torchvision, and the only
torchvision wheels reachable from this project's environment are CUDA builds that fail to import
next to the CPU torch (``RuntimeError: operator torchvision::nms does not exist``). The network
below is a plain ``torch.nn`` module written from the published architecture; nothing here
imports torchvision, torch_fidelity or pytorch_fid.

Weights are never downloaded: the user passes the weights file (``.pth``/``.pt`` or
``.safetensors``), see :func:`load_inception`. :func:`random_inception` builds a randomly
initialised network for tests; its FID/KID values mean nothing.

What differs from torchvision's ImageNet Inception-v3 (and makes the numbers comparable to
published FIDs): the ``branch_pool`` average pools of the A and C blocks and of ``Mixed_7b`` do
not count padding (``count_include_pad=False``, as TF's average pool), ``Mixed_7c`` pools with a
3x3 max pool, the classifier has 1008 outputs (unused here), and inputs are scaled to [-1, 1]
without torchvision's ``transform_input``.

Metrics:

- FID: ``||mu_a - mu_b||^2 + Tr(S_a) + Tr(S_b) - 2 Tr((S_a S_b)^(1/2))`` over the pool3 features
  (Heusel et al., NeurIPS 2017), in float64; Tr sqrt from the eigenvalues of a symmetric PSD
  matrix with the same spectrum as ``S_a S_b`` (numpy ``eigh``, no scipy at run time).
- KID: the mean (and std) over random subsets of the unbiased MMD^2 estimate with the cubic
  polynomial kernel ``k(x, y) = (x.y / d + 1)^3`` (Binkowski et al., ICLR 2018), the estimator
  torch-fidelity and clean-fid use.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..train.device import resolve_device

#: Side of the square input the network was trained on; every image is resized to it.
INPUT_SIZE = 299
#: Width of the pool3 features.
FEATURE_DIM = 2048
#: Outputs of the TF graph's classifier (1000 ImageNet classes + 8 unused); kept so that the
#: weights file loads strictly, never used for features.
FC_OUTPUTS = 1008
#: What :func:`evaluate_fid` reports as the feature space.
FEATURES_NAME = "inception-v3 pool3, 2048"
#: The file pytorch-fid uses; named in errors so the user knows what to fetch.
WEIGHTS_HINT = "pytorch-fid's pt_inception-2015-12-05-6726825d.pth"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


# -- network --------------------------------------------------------------------------------------


class BasicConv2d(nn.Module):
    """Convolution without bias, BatchNorm (eps 1e-3, as the TF graph) and ReLU."""

    def __init__(self, cin: int, cout: int, kernel_size: int | tuple[int, int],
                 stride: int = 1, padding: int | tuple[int, int] = 0) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel_size, stride=stride, padding=padding, bias=False)
        self.bn = nn.BatchNorm2d(cout, eps=0.001)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


def _avg_pool_3x3(x: torch.Tensor) -> torch.Tensor:
    # TF's average pool divides by the number of valid (unpadded) cells; torchvision's default
    # counts the zero padding, which shifts the border activations and hence FID.
    return F.avg_pool2d(x, kernel_size=3, stride=1, padding=1, count_include_pad=False)


class InceptionA(nn.Module):
    """35x35 block (``Mixed_5b/5c/5d``): 1x1, 5x5, double 3x3 and pooled branches.

    Output channels: ``64 + 64 + 96 + pool_features``.
    """

    def __init__(self, cin: int, pool_features: int) -> None:
        super().__init__()
        self.branch1x1 = BasicConv2d(cin, 64, 1)
        self.branch5x5_1 = BasicConv2d(cin, 48, 1)
        self.branch5x5_2 = BasicConv2d(48, 64, 5, padding=2)
        self.branch3x3dbl_1 = BasicConv2d(cin, 64, 1)
        self.branch3x3dbl_2 = BasicConv2d(64, 96, 3, padding=1)
        self.branch3x3dbl_3 = BasicConv2d(96, 96, 3, padding=1)
        self.branch_pool = BasicConv2d(cin, pool_features, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b1 = self.branch1x1(x)
        b5 = self.branch5x5_2(self.branch5x5_1(x))
        b3 = self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x)))
        bp = self.branch_pool(_avg_pool_3x3(x))
        return torch.cat([b1, b5, b3, bp], 1)


class InceptionB(nn.Module):
    """Grid reduction 35x35 -> 17x17 (``Mixed_6a``). Output channels: ``384 + 96 + cin``."""

    def __init__(self, cin: int) -> None:
        super().__init__()
        self.branch3x3 = BasicConv2d(cin, 384, 3, stride=2)
        self.branch3x3dbl_1 = BasicConv2d(cin, 64, 1)
        self.branch3x3dbl_2 = BasicConv2d(64, 96, 3, padding=1)
        self.branch3x3dbl_3 = BasicConv2d(96, 96, 3, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b3 = self.branch3x3(x)
        bd = self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x)))
        bp = F.max_pool2d(x, kernel_size=3, stride=2)
        return torch.cat([b3, bd, bp], 1)


class InceptionC(nn.Module):
    """17x17 block with factorised 7x7 convolutions (``Mixed_6b..6e``). Output: 768 channels."""

    def __init__(self, cin: int, channels_7x7: int) -> None:
        super().__init__()
        c7 = channels_7x7
        self.branch1x1 = BasicConv2d(cin, 192, 1)
        self.branch7x7_1 = BasicConv2d(cin, c7, 1)
        self.branch7x7_2 = BasicConv2d(c7, c7, (1, 7), padding=(0, 3))
        self.branch7x7_3 = BasicConv2d(c7, 192, (7, 1), padding=(3, 0))
        self.branch7x7dbl_1 = BasicConv2d(cin, c7, 1)
        self.branch7x7dbl_2 = BasicConv2d(c7, c7, (7, 1), padding=(3, 0))
        self.branch7x7dbl_3 = BasicConv2d(c7, c7, (1, 7), padding=(0, 3))
        self.branch7x7dbl_4 = BasicConv2d(c7, c7, (7, 1), padding=(3, 0))
        self.branch7x7dbl_5 = BasicConv2d(c7, 192, (1, 7), padding=(0, 3))
        self.branch_pool = BasicConv2d(cin, 192, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b1 = self.branch1x1(x)
        b7 = self.branch7x7_3(self.branch7x7_2(self.branch7x7_1(x)))
        bd = x
        for layer in (self.branch7x7dbl_1, self.branch7x7dbl_2, self.branch7x7dbl_3,
                      self.branch7x7dbl_4, self.branch7x7dbl_5):
            bd = layer(bd)
        bp = self.branch_pool(_avg_pool_3x3(x))
        return torch.cat([b1, b7, bd, bp], 1)


class InceptionD(nn.Module):
    """Grid reduction 17x17 -> 8x8 (``Mixed_7a``). Output channels: ``320 + 192 + cin``."""

    def __init__(self, cin: int) -> None:
        super().__init__()
        self.branch3x3_1 = BasicConv2d(cin, 192, 1)
        self.branch3x3_2 = BasicConv2d(192, 320, 3, stride=2)
        self.branch7x7x3_1 = BasicConv2d(cin, 192, 1)
        self.branch7x7x3_2 = BasicConv2d(192, 192, (1, 7), padding=(0, 3))
        self.branch7x7x3_3 = BasicConv2d(192, 192, (7, 1), padding=(3, 0))
        self.branch7x7x3_4 = BasicConv2d(192, 192, 3, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b3 = self.branch3x3_2(self.branch3x3_1(x))
        b7 = self.branch7x7x3_4(self.branch7x7x3_3(self.branch7x7x3_2(self.branch7x7x3_1(x))))
        bp = F.max_pool2d(x, kernel_size=3, stride=2)
        return torch.cat([b3, b7, bp], 1)


class InceptionE(nn.Module):
    """8x8 block with split 1x3/3x1 heads (``Mixed_7b``, ``Mixed_7c``). Output: 2048 channels.

    Parameters
    ----------
    cin : int
        Input channels (1280 for ``Mixed_7b``, 2048 for ``Mixed_7c``).
    pool : {"avg", "max"}
        ``branch_pool`` pooling. The TF FID graph average-pools (padding not counted) in
        ``Mixed_7b`` but max-pools in ``Mixed_7c``; pytorch-fid reproduces that quirk, so must we.
    """

    def __init__(self, cin: int, pool: str) -> None:
        super().__init__()
        if pool not in ("avg", "max"):
            raise ValueError(f"pool must be 'avg' or 'max', not {pool!r}")
        self.pool = pool
        self.branch1x1 = BasicConv2d(cin, 320, 1)
        self.branch3x3_1 = BasicConv2d(cin, 384, 1)
        self.branch3x3_2a = BasicConv2d(384, 384, (1, 3), padding=(0, 1))
        self.branch3x3_2b = BasicConv2d(384, 384, (3, 1), padding=(1, 0))
        self.branch3x3dbl_1 = BasicConv2d(cin, 448, 1)
        self.branch3x3dbl_2 = BasicConv2d(448, 384, 3, padding=1)
        self.branch3x3dbl_3a = BasicConv2d(384, 384, (1, 3), padding=(0, 1))
        self.branch3x3dbl_3b = BasicConv2d(384, 384, (3, 1), padding=(1, 0))
        self.branch_pool = BasicConv2d(cin, 192, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b1 = self.branch1x1(x)
        s = self.branch3x3_1(x)
        b3 = torch.cat([self.branch3x3_2a(s), self.branch3x3_2b(s)], 1)
        d = self.branch3x3dbl_2(self.branch3x3dbl_1(x))
        bd = torch.cat([self.branch3x3dbl_3a(d), self.branch3x3dbl_3b(d)], 1)
        if self.pool == "avg":
            pooled = _avg_pool_3x3(x)
        else:
            pooled = F.max_pool2d(x, kernel_size=3, stride=1, padding=1)
        bp = self.branch_pool(pooled)
        return torch.cat([b1, b3, bd, bp], 1)


class InceptionV3Features(nn.Module):
    """The FID Inception-v3 up to pool3: images ``(N, 3, H, W)`` -> features ``(N, 2048)``.

    Module names match torchvision's ``Inception3`` without ``AuxLogits`` (the keys of
    pytorch-fid's ``pt_inception-2015-12-05-6726825d.pth``). ``fc`` (2048 -> 1008) exists only
    so that state dicts carry it; :meth:`forward` never applies it.

    ``forward`` is a plain module call: put the model in eval mode (BatchNorm must use its running
    statistics) and call it under ``torch.inference_mode()``/``no_grad()``, as
    :func:`image_features` does. :func:`load_inception` and :func:`random_inception` return models
    already in eval mode with gradients off.
    """

    def __init__(self) -> None:
        super().__init__()
        self.Conv2d_1a_3x3 = BasicConv2d(3, 32, 3, stride=2)
        self.Conv2d_2a_3x3 = BasicConv2d(32, 32, 3)
        self.Conv2d_2b_3x3 = BasicConv2d(32, 64, 3, padding=1)
        self.Conv2d_3b_1x1 = BasicConv2d(64, 80, 1)
        self.Conv2d_4a_3x3 = BasicConv2d(80, 192, 3)
        self.Mixed_5b = InceptionA(192, pool_features=32)
        self.Mixed_5c = InceptionA(256, pool_features=64)
        self.Mixed_5d = InceptionA(288, pool_features=64)
        self.Mixed_6a = InceptionB(288)
        self.Mixed_6b = InceptionC(768, channels_7x7=128)
        self.Mixed_6c = InceptionC(768, channels_7x7=160)
        self.Mixed_6d = InceptionC(768, channels_7x7=160)
        self.Mixed_6e = InceptionC(768, channels_7x7=192)
        self.Mixed_7a = InceptionD(768)
        self.Mixed_7b = InceptionE(1280, pool="avg")
        self.Mixed_7c = InceptionE(2048, pool="max")
        self.fc = nn.Linear(FEATURE_DIM, FC_OUTPUTS)

    @staticmethod
    def preprocess(images: torch.Tensor) -> torch.Tensor:
        """pytorch-fid's input transform: to [0, 1], bilinear resize to 299x299, then ``2x - 1``.

        Parameters
        ----------
        images : torch.Tensor
            ``(N, 3, H, W)``; uint8 in 0..255, or float already in [0, 1].

        Returns
        -------
        torch.Tensor
            ``(N, 3, 299, 299)`` float32 in [-1, 1].
        """
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images of shape (N, 3, H, W), got {tuple(images.shape)}")
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        if x.shape[-2:] != (INPUT_SIZE, INPUT_SIZE):
            x = F.interpolate(x, size=(INPUT_SIZE, INPUT_SIZE), mode="bilinear", align_corners=False)
        return 2.0 * x - 1.0

    def pool3(self, x: torch.Tensor) -> torch.Tensor:
        """The trunk on preprocessed input: ``(N, 3, 299, 299)`` float -> ``(N, 2048)`` float32."""
        x = self.Conv2d_2b_3x3(self.Conv2d_2a_3x3(self.Conv2d_1a_3x3(x)))
        x = F.max_pool2d(x, kernel_size=3, stride=2)
        x = self.Conv2d_4a_3x3(self.Conv2d_3b_1x1(x))
        x = F.max_pool2d(x, kernel_size=3, stride=2)
        for block in (self.Mixed_5b, self.Mixed_5c, self.Mixed_5d, self.Mixed_6a, self.Mixed_6b,
                      self.Mixed_6c, self.Mixed_6d, self.Mixed_6e, self.Mixed_7a, self.Mixed_7b,
                      self.Mixed_7c):
            x = block(x)
        return F.adaptive_avg_pool2d(x, 1).flatten(1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``(N, 3, H, W)`` uint8 or [0, 1] float images -> ``(N, 2048)`` float32 pool3 features."""
        return self.pool3(self.preprocess(images))


def _is_nbt(key: str) -> bool:
    return key.endswith("num_batches_tracked")


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return load_file(str(path), device="cpu")
        except Exception as e:  # SafetensorError, OSError: a truncated or foreign file
            raise ValueError(f"{path} is not a readable safetensors file ({type(e).__name__}: {e})") from e
    if suffix in (".pt", ".pth"):
        # weights_only: a weights file never gets to run code when loaded.
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # truncated zip, pickle with code, not a torch file at all
            raise ValueError(f"{path} is not a readable torch weights file ({type(e).__name__}: {e})") from e
        if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
            obj = obj["state_dict"]
        if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
            raise ValueError(f"{path} holds no state dict of tensors (got {type(obj).__name__})")
        return obj
    raise ValueError(f"{path}: unsupported weights format {suffix!r}; "
                     "expected .pth/.pt (torch state dict) or .safetensors")


def _check_keys(state: dict[str, torch.Tensor], model: nn.Module, source: str) -> None:
    """ValueError naming a few missing/unexpected/mis-shaped keys; num_batches_tracked ignored."""
    expected = {k: v.shape for k, v in model.state_dict().items() if not _is_nbt(k)}
    given = {k: v.shape for k, v in state.items() if not _is_nbt(k)}
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    shapes = sorted(f"{k} {tuple(given[k])} (expected {tuple(expected[k])})"
                    for k in set(expected) & set(given) if given[k] != expected[k])
    if not (missing or unexpected or shapes):
        return

    def few(items: list[str]) -> str:
        more = f", ... ({len(items)} in all)" if len(items) > 5 else ""
        return ", ".join(items[:5]) + more

    parts = []
    if missing:
        parts.append(f"missing keys: {few(missing)}")
    if unexpected:
        parts.append(f"unexpected keys: {few(unexpected)}")
    if shapes:
        parts.append(f"wrong shapes: {few(shapes)}")
    raise ValueError(f"{source} is not an Inception-v3 FID state dict ({WEIGHTS_HINT} layout); "
                     + "; ".join(parts))


def load_inception(weights: str | Path, device: str | torch.device = "cpu") -> InceptionV3Features:
    """The FID Inception-v3 with the user's weights, in eval mode, gradients off.

    Parameters
    ----------
    weights : str or Path
        ``.pth``/``.pt`` (a state dict, or a dict with it under ``"state_dict"``; read with
        ``weights_only=True``) or ``.safetensors``. Keys as in pytorch-fid's
        ``pt_inception-2015-12-05-6726825d.pth``; ``num_batches_tracked`` entries may be present
        or not.
    device : str or torch.device
        ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"``.

    Raises
    ------
    FileNotFoundError
        The file does not exist (nothing is downloaded in its place).
    ValueError
        Unsupported format, or keys/shapes that do not match the network.
    """
    path = Path(weights)
    if not path.is_file():
        raise FileNotFoundError(
            f"Inception weights {path} not found. FID needs the Inception-v3 FID weights "
            f"(e.g. {WEIGHTS_HINT}, or the same tensors as .safetensors); pass the file with "
            "--features PATH. Nothing is downloaded at run time.")
    state = _read_state_dict(path)
    model = InceptionV3Features()
    _check_keys(state, model, str(path))
    # strict=False only so that absent num_batches_tracked buffers are fine (they keep 0 and are
    # unused in eval mode); every other key was checked above.
    model.load_state_dict({k: v for k, v in state.items() if not _is_nbt(k)}, strict=False)
    return model.to(resolve_device(device)).eval().requires_grad_(False)


def random_inception(seed: int = 0) -> InceptionV3Features:
    """A randomly initialised FID network, for tests only: its FID/KID values are meaningless.

    Convolutions get He-normal weights; then each BatchNorm's running statistics are set from
    one pass over a few synthetic images (train mode, cumulative average), so every layer is
    roughly standardised. Without that, with default BN statistics (mean 0, var 1), 90+ random
    layers collapse the features (PyTorch's default conv init: pool3 values ~1e-8) or make them
    nearly input-independent (He init alone: two noise images' features ~2% apart; calibrated:
    ~35%). Deterministic for a seed on a given machine.

    Returns
    -------
    InceptionV3Features
        On CPU, eval mode, gradients off.
    """
    g = torch.Generator().manual_seed(seed)
    model = InceptionV3Features()
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, nonlinearity="relu", generator=g)
        elif isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.01, generator=g)
            nn.init.zeros_(m.bias)
    # Random images with detail at several scales (noise of 4..299 cells upsampled): the
    # statistics then fit smooth renders as well as noisy ones, not one kind of input only.
    calib = torch.cat([
        F.interpolate(torch.rand(1, 3, cells, cells, generator=g), size=(INPUT_SIZE, INPUT_SIZE),
                      mode="bilinear", align_corners=False)
        for cells in (4, 16, 64, INPUT_SIZE)])
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average: after one batch, exactly that batch's statistics
    model.train()
    with torch.no_grad():
        model(calib)
    for bn in bns:
        bn.momentum = 0.1
        bn.num_batches_tracked.zero_()  # as a fresh module; unused in eval mode anyway
    return model.eval().requires_grad_(False)


# -- images ---------------------------------------------------------------------------------------


def image_paths(folder: str | Path) -> list[Path]:
    """Every ``*.png``/``*.jpg``/``*.jpeg`` (any case) under ``folder``, recursively, sorted by
    relative path (so the order does not depend on the file system).

    Raises
    ------
    FileNotFoundError
        ``folder`` is not a directory.
    ValueError
        It holds no such image.
    """
    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f"image folder {root} not found (or not a directory)")
    paths = [p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    if not paths:
        raise ValueError(f"no images (*.png, *.jpg, *.jpeg) found under {root}")
    return sorted(paths, key=lambda p: p.relative_to(root).as_posix())


def load_image(path: str | Path) -> np.ndarray:
    """One image as ``(H, W, 3)`` uint8 RGB.

    Transparent images (RGBA, LA, palette or colour-key transparency) are composited over
    white, the usual background of renders; grayscale is replicated to RGB; 16-bit grayscale is
    scaled to 8 bits.

    Raises
    ------
    ValueError
        The file cannot be decoded (the message names it).
    """
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()  # decode now: a truncated file fails here, inside the try
            if im.mode in ("RGBA", "LA", "PA", "RGBa", "La") or "transparency" in im.info:
                rgba = im.convert("RGBA")
                white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
                rgb = Image.alpha_composite(white, rgba).convert("RGB")
            elif im.mode.startswith("I;16"):
                # Pillow's I;16 -> RGB conversion clips at 255 instead of scaling.
                gray = (np.asarray(im, dtype=np.float64) / 257.0).round().astype(np.uint8)
                return np.repeat(gray[..., None], 3, axis=-1)
            else:
                rgb = im.convert("RGB")
            return np.asarray(rgb, dtype=np.uint8).copy()
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        # UnidentifiedImageError and truncated-file errors are OSErrors.
        raise ValueError(f"cannot read image {path}: {e}") from e


def load_images(paths: Sequence[str | Path]) -> np.ndarray:
    """Images of one size as ``(N, H, W, 3)`` uint8 (see :func:`load_image` for the conversion).

    Raises
    ------
    ValueError
        An unreadable file, or images of different sizes (:func:`image_features` handles mixed
        sizes, it resizes each image before batching).
    """
    images = [load_image(p) for p in paths]
    if not images:
        return np.zeros((0, 0, 0, 3), np.uint8)
    for p, im in zip(paths, images):
        if im.shape != images[0].shape:
            raise ValueError(f"images differ in size: {paths[0]} is {images[0].shape[:2]}, "
                             f"{p} is {im.shape[:2]}")
    return np.stack(images)


def image_features(paths: Sequence[str | Path], model: InceptionV3Features, batch_size: int = 32,
                   device: str | torch.device = "cpu", progress: bool = True, *,
                   description: str = "inception") -> np.ndarray:
    """pool3 features of image files, in batches, with a progress bar on stderr.

    Each image is preprocessed (resized to 299x299) on its own before batching, so images of
    different sizes mix freely and a feature does not depend on the batch it fell in (beyond
    float rounding of the batched convolutions).

    Parameters
    ----------
    paths : sequence of str or Path
        Image files.
    model : InceptionV3Features
        Moved to ``device`` and put in eval mode.
    batch_size : int
        Images per forward pass.
    device : str or torch.device
        ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"``.
    progress : bool
        Show progress on stderr: a bar on a terminal, a line every 30 s elsewhere.
    description : str
        Label of the progress bar.

    Returns
    -------
    np.ndarray
        ``(N, 2048)`` float64, row ``i`` for ``paths[i]``.
    """
    from meshgpt_data.console.progress import task_progress

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, not {batch_size}")
    dev = resolve_device(device)
    model = model.to(dev).eval()
    out = np.empty((len(paths), FEATURE_DIM), np.float64)
    bar = task_progress(progress, description=description)
    task = bar.add_task(description, total=len(paths))
    with bar, torch.inference_mode():
        for start in range(0, len(paths), batch_size):
            chunk = paths[start:start + batch_size]
            x = torch.cat([model.preprocess(torch.from_numpy(load_image(p)).permute(2, 0, 1)[None].to(dev))
                           for p in chunk])
            out[start:start + len(chunk)] = model.pool3(x).double().cpu().numpy()
            bar.update(task, completed=start + len(chunk))
    return out


# -- metrics --------------------------------------------------------------------------------------


def _as_features(x: np.ndarray, name: str, min_rows: int = 2) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"{name}: expected features of shape (N, D), got {x.shape}")
    if len(x) < min_rows:
        raise ValueError(f"{name}: need at least {min_rows} images, got {len(x)}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: features contain NaN or inf")
    return x


def _clip_rounding(w: np.ndarray) -> np.ndarray:
    """Eigenvalues of a symmetric PSD matrix with rounding noise set to 0.

    Eigenvalues below ``D * eps * max|lambda|`` cannot be told from rounding error (negative
    ones are plainly that); keeping them would add ``sqrt(noise)`` per null direction to Tr sqrt,
    which over a rank-deficient 2048 x 2048 covariance adds up to a visible bias.
    """
    tol = len(w) * np.finfo(np.float64).eps * float(np.abs(w).max(initial=0.0))
    return np.where(w > tol, w, 0.0)


def _psd_eigvals(m: np.ndarray) -> np.ndarray:
    return _clip_rounding(np.linalg.eigvalsh((m + m.T) / 2))


def _psd_sqrt(m: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh((m + m.T) / 2)
    return (v * np.sqrt(_clip_rounding(w))) @ v.T


def _trace_sqrt_product(ca: np.ndarray, cb: np.ndarray, method: str = "auto") -> float:
    """``Tr((S_a S_b)^(1/2))`` for ``S = C^T C / (N - 1)`` from centred features ``C``.

    ``S_a S_b`` is not symmetric, but its eigenvalues are those of a symmetric PSD matrix, so Tr
    sqrt is the sum of the square roots of that matrix's eigenvalues (``numpy.linalg.eigh``,
    rounding negatives clipped to 0): no scipy ``sqrtm``, no complex parts to discard.

    - ``"cov"``: ``S_a^(1/2) S_b S_a^(1/2)``, ``D x D``.
    - ``"gram"``: ``G G^T / ((N_a - 1)(N_b - 1))`` with ``G = C_a C_b^T`` (``N_a x N_b``; the
      smaller side is decomposed). Same non-zero eigenvalues (``eig(XY) = eig(YX)``), but when
      there are fewer images than dimensions it is smaller and has no ~D null eigenvalues whose
      rounding noise would need clipping.

    ``"auto"`` takes ``"gram"`` when ``min(N_a, N_b) <= D``, else ``"cov"``.
    """
    (na, d), nb = ca.shape, len(cb)
    if method == "auto":
        method = "gram" if min(na, nb) <= d else "cov"
    if method == "gram":
        g = ca @ cb.T
        m = g @ g.T if na <= nb else g.T @ g
        return float(np.sqrt(_psd_eigvals(m)).sum() / np.sqrt((na - 1) * (nb - 1)))
    if method != "cov":
        raise ValueError(f"method must be 'auto', 'gram' or 'cov', not {method!r}")
    s_a, s_b = ca.T @ ca / (na - 1), cb.T @ cb / (nb - 1)
    root_a = _psd_sqrt(s_a)
    return float(np.sqrt(_psd_eigvals(root_a @ s_b @ root_a)).sum())


def fid_from_features(a: np.ndarray, b: np.ndarray) -> float:
    """Frechet distance between Gaussians fitted to two feature sets.

    ``||mu_a - mu_b||^2 + Tr(S_a) + Tr(S_b) - 2 Tr((S_a S_b)^(1/2))`` with sample covariances
    (ddof=1), in float64. Tr sqrt comes from the eigenvalues of the symmetric PSD
    ``S_a^(1/2) S_b S_a^(1/2)`` (or, with fewer images than dimensions, of the equivalent
    ``N x N`` Gram product; see :func:`_trace_sqrt_product`).

    Parameters
    ----------
    a, b : np.ndarray
        ``(N_a, D)`` and ``(N_b, D)`` features, N >= 2 each.

    Returns
    -------
    float
        FID; may be a rounding-size negative for identical sets.
    """
    a, b = _as_features(a, "a"), _as_features(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"feature widths differ: {a.shape[1]} vs {b.shape[1]}")
    mu_a, mu_b = a.mean(0), b.mean(0)
    ca, cb = a - mu_a, b - mu_b
    # Tr(S) = ||C||_F^2 / (N - 1): no D x D matrix needed for the traces.
    tr_a, tr_b = float((ca * ca).sum()) / (len(a) - 1), float((cb * cb).sum()) / (len(b) - 1)
    diff = mu_a - mu_b
    return float(diff @ diff + tr_a + tr_b - 2.0 * _trace_sqrt_product(ca, cb))


def kid_from_features(a: np.ndarray, b: np.ndarray, subsets: int = 100, subset_size: int = 1000,
                      seed: int = 0) -> tuple[float, float]:
    """Kernel Inception Distance: mean and std of unbiased MMD^2 over random subsets.

    Kernel ``k(x, y) = (x.y / D + 1)^3``. Per subset, ``m = min(subset_size, N_a, N_b)`` rows of
    each set are drawn without replacement (``numpy.random.default_rng(seed)``, ``a`` then ``b``)
    and

        MMD^2 = sum_{i!=j} k(x_i, x_j) / (m (m-1)) + sum_{i!=j} k(y_i, y_j) / (m (m-1))
                - 2 sum_{i,j} k(x_i, y_j) / m^2

    (the estimator of Binkowski et al., torch-fidelity and clean-fid). It is unbiased for
    independent samples; a set compared with *itself* gives a small negative value (the cross
    term then includes the ``k(x, x)`` diagonal), ``-2 (mean diag - mean off-diag) / m``.

    Parameters
    ----------
    a, b : np.ndarray
        ``(N_a, D)`` and ``(N_b, D)`` features, N >= 2 each.
    subsets : int
        Number of random subsets.
    subset_size : int
        Rows per subset (capped by the set sizes).
    seed : int
        Seed of the subset draws: same inputs and seed, same result.

    Returns
    -------
    (float, float)
        Mean and standard deviation (ddof=0, as torch-fidelity) of the per-subset MMD^2.
    """
    a, b = _as_features(a, "a"), _as_features(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"feature widths differ: {a.shape[1]} vs {b.shape[1]}")
    if subsets < 1 or subset_size < 2:
        raise ValueError(f"need subsets >= 1 and subset_size >= 2, got {subsets}, {subset_size}")
    d = a.shape[1]
    m = min(subset_size, len(a), len(b))
    rng = np.random.default_rng(seed)
    mmd = np.empty(subsets)
    for i in range(subsets):
        x = a[rng.choice(len(a), m, replace=False)]
        y = b[rng.choice(len(b), m, replace=False)]
        k_xx = (x @ x.T / d + 1.0) ** 3
        k_yy = (y @ y.T / d + 1.0) ** 3
        k_xy = (x @ y.T / d + 1.0) ** 3
        within = (k_xx.sum() - np.trace(k_xx) + k_yy.sum() - np.trace(k_yy)) / (m * (m - 1))
        mmd[i] = within - 2.0 * k_xy.mean()
    return float(mmd.mean()), float(mmd.std())


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def evaluate_fid(generated: str | Path, reference: str | Path, weights: str | Path | None,
                 batch_size: int = 32, device: str | torch.device = "cpu", kid_subsets: int = 100,
                 kid_subset_size: int = 1000, seed: int = 0, progress: bool = True,
                 model: InceptionV3Features | None = None) -> dict:
    """FID and KID between the images under two folders (searched recursively).

    Parameters
    ----------
    generated, reference : str or Path
        Folders of ``*.png``/``*.jpg``/``*.jpeg``, at least 2 images each; sizes may differ.
    weights : str or Path or None
        Inception-v3 FID weights (see :func:`load_inception`); ignored when ``model`` is given.
    batch_size, device, progress
        As in :func:`image_features`.
    kid_subsets, kid_subset_size, seed
        As ``subsets``, ``subset_size``, ``seed`` of :func:`kid_from_features`.
    model : InceptionV3Features or None
        A ready network instead of ``weights``: for tests with :func:`random_inception`.

    Returns
    -------
    dict
        ``fid``, ``kid`` (mean), ``kid_std`` (floats); ``generated_images``,
        ``reference_images`` (counts); ``features`` (``"inception-v3 pool3, 2048"``);
        ``weights`` (the path as given, or ``"random-init (test only)"`` when ``model`` was
        passed); ``weights_sha256`` (hex digest of the file, None when ``model`` was passed).
    """
    gen_paths, ref_paths = image_paths(generated), image_paths(reference)
    dev = resolve_device(device)
    if model is None:
        if weights is None:
            raise ValueError("evaluate_fid needs the Inception weights file (or a model)")
        model = load_inception(weights, dev)
        weights_name, digest = str(weights), _sha256(Path(weights))
    else:
        weights_name, digest = "random-init (test only)", None
    feats_gen = image_features(gen_paths, model, batch_size, dev, progress, description="generated")
    feats_ref = image_features(ref_paths, model, batch_size, dev, progress, description="reference")
    kid, kid_std = kid_from_features(feats_gen, feats_ref, kid_subsets, kid_subset_size, seed)
    return {
        "fid": fid_from_features(feats_gen, feats_ref),
        "kid": kid,
        "kid_std": kid_std,
        "generated_images": len(gen_paths),
        "reference_images": len(ref_paths),
        "features": FEATURES_NAME,
        "weights": weights_name,
        "weights_sha256": digest,
    }
