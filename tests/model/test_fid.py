"""FID/KID: the metric formulas against brute force, and the image/network plumbing.

No real Inception weights exist on the test machine (nothing is downloaded), so every test that
runs images through the network uses a random-init Inception: those check plumbing only
(shapes, batching, loading, determinism), never that FID values mean anything.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch
from PIL import Image
from safetensors.torch import save_file

from meshgpt_model.evaluate.fid import (
    FEATURES_NAME,
    InceptionV3Features,
    _avg_pool_3x3,
    _trace_sqrt_product,
    evaluate_fid,
    fid_from_features,
    image_features,
    image_paths,
    kid_from_features,
    load_image,
    load_images,
    load_inception,
    random_inception,
)

#: Parameters of this architecture: torchvision's Inception3 without AuxLogits (23,834,568 with a
#: 1000-way fc) plus the 8 extra classes of the TF graph's fc (8 * 2048 + 8).
PARAMETERS = 23_850_960


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """One intra-op thread for this module: on a busy 2-core machine, two OpenMP threads that
    wait for each other made an Inception forward 10x slower than one thread does."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def net(_one_torch_thread) -> InceptionV3Features:
    """The random-init Inception shared by the module (plumbing only, meaningless FIDs)."""
    return random_inception(0)


def _render(rng: np.random.Generator, size: tuple[int, int] = (64, 64)) -> np.ndarray:
    """A render-like picture: a few flat-coloured boxes on white. ``(H, W, 3)`` uint8."""
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    for _ in range(3):
        y, x = rng.integers(0, h - 8), rng.integers(0, w - 8)
        img[y:y + rng.integers(6, h // 2), x:x + rng.integers(6, w // 2)] = rng.integers(0, 256, 3)
    return img


def _noise(rng: np.random.Generator, size: tuple[int, int] = (64, 64)) -> np.ndarray:
    """A noise texture, a distribution far from :func:`_render`'s. ``(H, W, 3)`` uint8."""
    return rng.integers(0, 256, (*size, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> tuple[Path, Path]:
    """Two folders of six 64x64 images, nested, with an RGBA, a grayscale, a JPEG and an odd-size
    image among them: ``generated`` renders, ``reference`` noise textures."""
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("fid")
    gen, ref = root / "generated", root / "reference"
    (gen / "sub").mkdir(parents=True)
    (ref / "deeper" / "still").mkdir(parents=True)
    for i in range(3):
        Image.fromarray(_render(rng)).save(gen / f"r{i}.png")
        Image.fromarray(_noise(rng)).save(ref / f"n{i}.png")
    rgba = np.concatenate([_render(rng), np.full((64, 64, 1), 200, np.uint8)], -1)
    Image.fromarray(rgba, "RGBA").save(gen / "sub" / "rgba.png")
    Image.fromarray(_render(rng)[..., 0], "L").save(gen / "sub" / "gray.png")
    Image.fromarray(_render(rng, (48, 80))).save(gen / "sub" / "wide.jpg")
    for i in range(2):
        Image.fromarray(_noise(rng)).save(ref / "deeper" / f"n{i}.jpeg")
    Image.fromarray(_noise(rng)[..., 1], "L").save(ref / "deeper" / "still" / "gray.png")
    return gen, ref


# -- FID / KID formulas ---------------------------------------------------------------------------


def _fid_scipy(a: np.ndarray, b: np.ndarray) -> float:
    """Brute force, as pytorch-fid: scipy's sqrtm of the (non-symmetric) product."""
    s_a, s_b = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    covmean = scipy.linalg.sqrtm(s_a @ s_b).real
    diff = a.mean(0) - b.mean(0)
    return float(diff @ diff + np.trace(s_a) + np.trace(s_b) - 2 * np.trace(covmean))


def test_fid_matches_scipy_sqrtm():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(200, 64))
    mix = rng.normal(size=(64, 64)) / 8
    b = rng.normal(size=(200, 64)) @ (np.eye(64) + mix) + 0.1
    fid = fid_from_features(a, b)
    assert fid == pytest.approx(_fid_scipy(a, b), rel=1e-6)
    assert fid_from_features(b, a) == pytest.approx(fid, rel=1e-9)
    assert abs(fid_from_features(a, a)) < 1e-9 * fid
    assert fid_from_features(a, b + 1.0) > fid + 60  # mean shift of 1 in 64 dims adds ~64
    # fewer images than dimensions (the Gram route), unequal set sizes
    assert fid_from_features(a[:40], b[:47]) == pytest.approx(_fid_scipy(a[:40], b[:47]), rel=1e-6)


@pytest.mark.parametrize("shape", [(200, 64), (40, 64), (7, 64)])
def test_trace_sqrt_routes_agree(shape):
    """S_a^(1/2) S_b S_a^(1/2) (D x D) and the Gram product (N x N) have one non-zero spectrum."""
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=shape), rng.normal(size=(shape[0] + 3, shape[1])) ** 2
    ca, cb = a - a.mean(0), b - b.mean(0)
    cov, gram = _trace_sqrt_product(ca, cb, "cov"), _trace_sqrt_product(ca, cb, "gram")
    assert gram == pytest.approx(cov, rel=1e-9)
    assert _trace_sqrt_product(cb, ca, "gram") == pytest.approx(cov, rel=1e-9)


@pytest.mark.parametrize("method", ["cov", "gram"])
def test_fid_rank_deficient_self_distance_is_zero(method):
    """6 images in 1024 dimensions: rounding noise in the ~1000 null eigenvalues of the D x D
    route must not add up to a visible Tr(S) - Tr sqrt(S S)."""
    rng = np.random.default_rng(1)
    a = np.abs(rng.normal(size=(6, 1024)))
    ca = a - a.mean(0)
    trace = float((ca * ca).sum()) / 5
    assert abs(_trace_sqrt_product(ca, ca, method) - trace) < 1e-9 * trace
    b = np.abs(rng.normal(size=(6, 1024))) * 1.2
    assert abs(fid_from_features(a, a)) < 1e-6 * fid_from_features(a, b)


def test_fid_needs_two_images():
    with pytest.raises(ValueError, match="at least 2"):
        fid_from_features(np.ones((1, 8)), np.ones((5, 8)))
    with pytest.raises(ValueError, match="widths differ"):
        fid_from_features(np.ones((3, 8)), np.ones((3, 9)))


def _kid_double_loop(a, b, subsets, subset_size, seed):
    """Brute force with the documented draws: per subset, a's rows then b's, no replacement."""
    rng = np.random.default_rng(seed)
    d, m = a.shape[1], min(subset_size, len(a), len(b))

    def k(u, v):
        return (float(np.dot(u, v)) / d + 1) ** 3

    vals = []
    for _ in range(subsets):
        x, y = a[rng.choice(len(a), m, replace=False)], b[rng.choice(len(b), m, replace=False)]
        xx = sum(k(x[i], x[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
        yy = sum(k(y[i], y[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
        xy = sum(k(x[i], y[j]) for i in range(m) for j in range(m)) / (m * m)
        vals.append(xx + yy - 2 * xy)
    return np.mean(vals), np.std(vals)


def test_kid_matches_double_loop():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(7, 5)), rng.normal(size=(9, 5)) + 0.5
    mean, std = kid_from_features(a, b, subsets=4, subset_size=5, seed=3)
    ref_mean, ref_std = _kid_double_loop(a, b, 4, 5, 3)
    assert mean == pytest.approx(ref_mean, rel=1e-10)
    assert std == pytest.approx(ref_std, rel=1e-10)
    # subset_size is capped by the smaller set
    assert kid_from_features(a, b, subsets=2, subset_size=50, seed=0)[0] == pytest.approx(
        _kid_double_loop(a, b, 2, 50, 0)[0], rel=1e-10)


def test_kid_near_zero_for_one_distribution_positive_for_two():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(300, 16)), rng.normal(size=(300, 16))
    shifted = rng.normal(size=(300, 16)) + 0.5
    same, _ = kid_from_features(a, b, subsets=20, subset_size=100, seed=0)
    diff, diff_std = kid_from_features(a, shifted, subsets=20, subset_size=100, seed=0)
    assert diff > 0 and diff > 3 * diff_std
    assert abs(same) < 0.05 * diff
    assert kid_from_features(a, b, subsets=20, subset_size=100, seed=0) == (same, _)
    assert kid_from_features(a, b, subsets=20, subset_size=100, seed=1)[0] != same
    with pytest.raises(ValueError, match="at least 2"):
        kid_from_features(a[:1], b)


# -- network --------------------------------------------------------------------------------------


def test_parameter_count_and_pytorch_fid_key_names(net):
    """The architecture (random-init Inception, plumbing only: no weights are checked)."""
    assert sum(p.numel() for p in net.parameters()) == PARAMETERS
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    expected = {
        "Conv2d_1a_3x3.conv.weight": (32, 3, 3, 3),
        "Conv2d_1a_3x3.bn.running_mean": (32,),
        "Conv2d_4a_3x3.bn.running_var": (192,),
        "Mixed_5b.branch_pool.conv.weight": (32, 192, 1, 1),
        "Mixed_5b.branch5x5_2.conv.weight": (64, 48, 5, 5),
        "Mixed_6a.branch3x3.conv.weight": (384, 288, 3, 3),
        "Mixed_6b.branch7x7dbl_5.conv.weight": (192, 128, 1, 7),
        "Mixed_6e.branch7x7_2.conv.weight": (192, 192, 1, 7),
        "Mixed_7a.branch7x7x3_4.conv.weight": (192, 192, 3, 3),
        "Mixed_7b.branch3x3dbl_3b.conv.weight": (384, 384, 3, 1),
        "Mixed_7c.branch3x3_2a.bn.weight": (384,),
        "Mixed_7c.branch_pool.conv.weight": (192, 2048, 1, 1),
        "fc.weight": (1008, 2048),
        "fc.bias": (1008,),
    }
    for key, shape in expected.items():
        assert shapes[key] == shape, key
    assert "Mixed_5b.branch_pool.bn.num_batches_tracked" in shapes
    assert not any(k.startswith("AuxLogits") for k in shapes)
    # 94 BasicConv2d (conv.weight + 4 BN tensors + num_batches_tracked each) + fc weight and bias
    assert len(shapes) == 94 * 6 + 2


def test_fid_pooling_does_not_count_padding():
    """TF's average pool (count_include_pad=False): a constant map stays constant at borders."""
    x = torch.full((1, 2, 5, 5), 3.0)
    assert torch.equal(_avg_pool_3x3(x), x)
    assert InceptionV3Features().Mixed_7c.pool == "max"


def test_random_features_batch_independent_finite_distinct(net, folders):
    """random-init Inception, plumbing only: batching, finiteness, distinct images."""
    paths = image_paths(folders[0])[:3]
    one = image_features(paths, net, batch_size=1, progress=False)
    three = image_features(paths, net, batch_size=3, progress=False)
    assert one.shape == (3, 2048) and one.dtype == np.float64
    assert np.isfinite(one).all()
    np.testing.assert_allclose(one, three, atol=1e-4, rtol=0)
    dists = np.linalg.norm(one[:, None] - one[None], axis=-1)[np.triu_indices(3, 1)]
    assert (dists > 1e-2 * np.linalg.norm(one, axis=1).mean()).all()
    # uint8 and [0, 1] float input are the same image to the network
    img = torch.from_numpy(load_image(paths[0])).permute(2, 0, 1)[None]
    with torch.inference_mode():
        np.testing.assert_allclose(net(img.float() / 255).double().numpy(), one[:1], atol=1e-4)


def _state(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in net.state_dict().items()}


def test_state_dict_round_trip(net, tmp_path):
    """random-init Inception, plumbing only: .pth / .safetensors / nested / no num_batches_tracked."""
    x = torch.from_numpy(_render(np.random.default_rng(5))).permute(2, 0, 1)[None]
    with torch.inference_mode():
        want = net(x)
    state = _state(net)
    torch.save(state, tmp_path / "w.pth")
    save_file(state, str(tmp_path / "w.safetensors"))
    torch.save({"state_dict": {k: v for k, v in state.items() if "num_batches_tracked" not in k}},
               tmp_path / "nested_no_nbt.pt")
    for name in ("w.pth", "w.safetensors", "nested_no_nbt.pt"):
        model = load_inception(tmp_path / name, "cpu")
        assert not model.training
        with torch.inference_mode():
            torch.testing.assert_close(model(x), want, atol=1e-5, rtol=0)


def test_bad_weights_rejected(net, tmp_path):
    """random-init Inception, plumbing only: broken state dicts and a missing file."""
    state = _state(net)
    state["Mixed_6b.branch7x7_X.conv.weight"] = state.pop("Mixed_6b.branch7x7_2.conv.weight")
    torch.save(state, tmp_path / "renamed.pth")
    with pytest.raises(ValueError, match="Mixed_6b.branch7x7_2.conv.weight") as err:
        load_inception(tmp_path / "renamed.pth")
    assert "Mixed_6b.branch7x7_X.conv.weight" in str(err.value) and "unexpected" in str(err.value)

    state = _state(net)
    del state["fc.bias"]
    state["fc.weight"] = state["fc.weight"][:1000]  # torchvision's ImageNet head, not the FID one
    save_file(state, str(tmp_path / "imagenet.safetensors"))
    with pytest.raises(ValueError, match="missing keys: fc.bias.*wrong shapes: fc.weight"):
        load_inception(tmp_path / "imagenet.safetensors")

    (tmp_path / "w.onnx").write_bytes(b"x")
    with pytest.raises(ValueError, match="unsupported"):
        load_inception(tmp_path / "w.onnx")

    with pytest.raises(FileNotFoundError, match="download") as err:
        load_inception(tmp_path / "pt_inception-2015-12-05-6726825d.pth")
    assert "--features" in str(err.value) and "pt_inception-2015-12-05" in str(err.value)


# -- folders --------------------------------------------------------------------------------------


def test_image_paths_recursive_sorted(folders):
    gen, ref = folders
    assert [p.relative_to(gen).as_posix() for p in image_paths(gen)] == [
        "r0.png", "r1.png", "r2.png", "sub/gray.png", "sub/rgba.png", "sub/wide.jpg"]
    assert len(image_paths(ref)) == 6


def test_load_image_conversions(tmp_path):
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., 0] = 255
    rgba[:2, :, 3] = 255  # top half opaque red, bottom half fully transparent
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    img = load_image(tmp_path / "a.png")
    assert img.dtype == np.uint8 and img.shape == (4, 4, 3)
    assert (img[:2] == [255, 0, 0]).all() and (img[2:] == 255).all()

    Image.fromarray(np.full((4, 4), 77, np.uint8), "L").save(tmp_path / "g.png")
    assert (load_image(tmp_path / "g.png") == 77).all()
    Image.fromarray(np.full((4, 4), 65535, np.uint16)).save(tmp_path / "g16.png")
    assert (load_image(tmp_path / "g16.png") == 255).all()

    assert load_images([tmp_path / "a.png", tmp_path / "g.png"]).shape == (2, 4, 4, 3)
    Image.fromarray(np.zeros((5, 4, 3), np.uint8)).save(tmp_path / "tall.png")
    with pytest.raises(ValueError, match="differ in size"):
        load_images([tmp_path / "a.png", tmp_path / "tall.png"])


def test_evaluate_fid_folders(net, folders):
    """random-init Inception, plumbing only: the report, and FID(x, x) ~ 0 < FID(x, y)."""
    gen, ref = folders
    out = evaluate_fid(gen, ref, None, batch_size=4, kid_subsets=5, progress=False, model=net)
    assert out["generated_images"] == out["reference_images"] == 6
    assert out["features"] == FEATURES_NAME
    assert out["weights"] == "random-init (test only)" and out["weights_sha256"] is None
    assert all(np.isfinite(out[k]) for k in ("fid", "kid", "kid_std"))
    assert out["fid"] > 0 and out["kid"] > 0

    same = evaluate_fid(gen, gen, None, batch_size=4, kid_subsets=5, progress=False, model=net)
    assert abs(same["fid"]) < 1e-6 * out["fid"]
    # A set against itself: KID's cross term includes k(x, x), so it is slightly negative.
    assert -0.5 * out["kid"] < same["kid"] <= 1e-9


def test_evaluate_fid_with_weights_file(net, tmp_path):
    """random-init Inception, plumbing only: weights read from a file, its sha256 reported."""
    rng = np.random.default_rng(7)
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        for i in range(2):
            Image.fromarray(_render(rng, (32, 32))).save(tmp_path / name / f"{i}.png")
    weights = tmp_path / "inception.safetensors"
    save_file(_state(net), str(weights))
    out = evaluate_fid(tmp_path / "a", tmp_path / "b", weights, device="auto", progress=True,
                       kid_subsets=2)
    assert out["weights"] == str(weights)
    assert out["weights_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    assert np.isfinite(out["fid"]) and out["generated_images"] == 2


def test_empty_or_missing_folder(tmp_path):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    (tmp_path / "empty" / "notes.txt").write_text("no images here")
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "empty"))):
        image_paths(tmp_path / "empty")
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "empty"))):
        evaluate_fid(tmp_path / "empty", tmp_path / "empty", None, progress=False,
                     model=InceptionV3Features())
    with pytest.raises(FileNotFoundError, match="nowhere"):
        image_paths(tmp_path / "nowhere")


def test_corrupted_image_named(net, tmp_path):
    """random-init Inception, plumbing only: the error names the bad file."""
    Image.fromarray(_render(np.random.default_rng(0))).save(tmp_path / "b_good.png")
    bad = tmp_path / "a_broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
    with pytest.raises(ValueError, match="a_broken.png"):
        load_image(bad)
    with pytest.raises(ValueError, match="a_broken.png"):
        image_features(image_paths(tmp_path), net, progress=False)
    truncated = tmp_path / "c_truncated.png"
    truncated.write_bytes((tmp_path / "b_good.png").read_bytes()[:60])
    with pytest.raises(ValueError, match="c_truncated.png"):
        load_image(truncated)


# -- CLI ------------------------------------------------------------------------------------------


def test_cli_evaluate_fid_json(net, folders, tmp_path):
    """random-init Inception, plumbing only: the CLI reads a weights file and prints JSON."""
    from typer.testing import CliRunner

    from meshgpt_model.cli import app

    weights = tmp_path / "random_init_inception.pth"
    torch.save(_state(net), weights)
    gen, ref = folders
    r = CliRunner().invoke(app, ["evaluate", "fid", "--generated", str(gen), "--reference", str(ref),
                                 "--features", str(weights), "--device", "cpu", "--kid-subsets", "3", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    direct = evaluate_fid(gen, ref, None, device="cpu", kid_subsets=3, progress=False, model=net)
    assert out["fid"] == pytest.approx(direct["fid"], rel=1e-6)
    assert out["kid"] == pytest.approx(direct["kid"], rel=1e-6, abs=1e-9)
    assert out["weights_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()


def test_cli_evaluate_fid_missing_weights_says_nothing_is_downloaded(folders, tmp_path):
    from typer.testing import CliRunner

    from meshgpt_model.cli import app

    gen, ref = folders
    r = CliRunner().invoke(app, ["evaluate", "fid", "--generated", str(gen), "--reference", str(ref),
                                 "--features", str(tmp_path / "nope.pth")])
    assert r.exit_code == 2
    assert "download" in r.output and "nope.pth" in r.output


def test_damaged_weights_files_are_named(tmp_path, net):
    pth = tmp_path / "cut.pth"
    torch.save(_state(net), pth)
    pth.write_bytes(pth.read_bytes()[:1000])
    with pytest.raises(ValueError, match="cut.pth"):
        load_inception(pth)
    st = tmp_path / "bad.safetensors"
    st.write_bytes(b"\x01\x00")
    with pytest.raises(ValueError, match="bad.safetensors"):
        load_inception(st)
