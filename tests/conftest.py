"""Shared fixtures. bpy is imported first: pymeshlab loaded before it breaks bpy's import."""

import bpy  # noqa: F401  (must precede any pymeshlab import in this process)
import shutil
import sys
from pathlib import Path

import pymeshlab
import pytest

from meshgpt_data.decimate.config import DecimateConfig
from meshgpt_data.decimate.stage import decimate_tree
from meshgpt_data.toolkit.sample import write_sample_tree

#: Test files that take minutes: collected first, so that under the README's ``-n 2 --dist
#: loadfile`` (files dealt to the workers in collection order) they start at once and do not
#: run alone at the end while the other worker idles.
LONG_FILES = ("test_mini_pipeline.py",)


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.path.name not in LONG_FILES)  # stable: every file keeps its order


PYMESHLAB_MESHES = Path(pymeshlab.__file__).parent / "tests" / "sample_meshes"

# The helper modules beside this file (faults.py, train_helpers.py) import by name from the
# test folders below it (tests/data, tests/model, ...), as this module does.
if str(Path(__file__).parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).parent))
#: Real meshes shipped in pymeshlab's wheel, small enough for a test run (cube, bone, cow).
REAL_MESHES = ["cube.obj", "bone.ply", "cow.obj"]


@pytest.fixture(scope="session")
def sample_tree(tmp_path_factory) -> Path:
    """The bundled sample tree, two models per category (eight models)."""
    root = tmp_path_factory.mktemp("sample") / "shapenet"
    write_sample_tree(root, count=2, seed=0)
    return root


#: The angles of ``small_config``'s sweep.
SMALL_SWEEP = (1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 11.0, 15.0, 20.0, 30.0, 45.0, 60.0)


@pytest.fixture(scope="session")
def small_config() -> DecimateConfig:
    """Paper settings, except for shards of three models (a run writes several) and a sweep of
    12 of the 60 angles (the mini benchmark's, ``pipelines/mini_meshgpt.sh``): the plumbing tests
    that decimate the sample tree again and again take 2.5x less time; the full sweep is
    tested on the real meshes (tests/data/test_process.py)."""
    return DecimateConfig(shard_size=3, timeout=120, angles=SMALL_SWEEP)


@pytest.fixture(scope="session")
def decimated(sample_tree, small_config, tmp_path_factory) -> Path:
    """The sample tree decimated once by an uninterrupted two-worker run (the reference)."""
    out = tmp_path_factory.mktemp("decimated") / "ds"
    decimate_tree(sample_tree, out, small_config, workers=2)
    return out


@pytest.fixture(scope="session")
def real_tree(tmp_path_factory) -> Path:
    """A plain folder with real meshes from pymeshlab's wheel."""
    root = tmp_path_factory.mktemp("real") / "meshes"
    root.mkdir()
    for name in REAL_MESHES:
        shutil.copy(PYMESHLAB_MESHES / name, root / name)
    return root


def copy_without_last_shard(dataset: Path, out: Path) -> dict:
    """Copy a finished dataset as an interrupted run would have left it: its last shard missing.
    Returns that shard's index entry."""
    import json

    shutil.copytree(dataset, out)
    index = json.loads((out / "index.json").read_text())
    last = index["shards"].pop()
    index["complete"] = False
    (out / "index.json").write_text(json.dumps(index))
    shutil.rmtree(out / last["path"])
    return last


def fingerprint(dataset: Path) -> dict:
    """Everything a dataset stores, as comparable values (shard attributes carry checksums),
    except what differs between runs by design (timings, mtimes, limits: spec.VOLATILE_*)."""
    import json

    import zarr

    from meshgpt_data.formats.spec import VOLATILE_INDEX_KEYS, VOLATILE_SHARD_ATTRIBUTES

    index = json.loads((dataset / "index.json").read_text())
    shards = {}
    for entry in index["shards"]:
        attrs = dict(zarr.open_group(str(dataset / entry["path"]), mode="r").attrs)
        shards[entry["name"]] = {k: v for k, v in attrs.items() if k not in VOLATILE_SHARD_ATTRIBUTES}
    index = {k: v for k, v in index.items() if k not in VOLATILE_INDEX_KEYS}
    index.get("decimate", {}).pop("runs", None)  # a tokenized index embeds its source's
    return {"index": index, "shards": shards}


@pytest.fixture(scope="session")
def tokenized(decimated, tmp_path_factory) -> Path:
    """The reference decimated dataset, tokenized with the default (paper) settings."""
    from meshgpt_data.tokenize.stage import tokenize_dataset

    out = tmp_path_factory.mktemp("tokenized") / "tok"
    tokenize_dataset(decimated, out)
    return out


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models gain nothing from intra-op threads; on a busy machine waiting OpenMP threads
    make sampling many times slower (see tests/model/test_gpt.py). Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
