"""The tokenized reader's bounded shard cache and its cache-friendly order."""

import pickle

import numpy as np
import pytest

from meshgpt_data.formats.tokenized import ShardCache, TokenizedDataset

FIELDS = ("vertices", "faces", "adjacency", "float_vertices", "float_faces")


def arrays(nbytes: int) -> dict:
    return {"a": np.zeros(nbytes, np.uint8)}


def test_shard_cache_is_lru_under_a_byte_budget():
    loads = []

    def load(k):
        loads.append(k)
        return arrays(100)

    cache = ShardCache(250)
    for k in (0, 1, 0, 2):  # 0 is used again, so 1 is the least recently used when 2 arrives
        cache.get(k, load)
    assert loads == [0, 1, 2] and cache.nbytes == 200 and len(cache) == 2
    cache.get(0, load)
    assert loads == [0, 1, 2]  # 0 stayed
    cache.get(1, load)
    assert loads == [0, 1, 2, 1]  # 1 had been evicted
    assert cache.loads == 4 and cache.hits == 2
    big = ShardCache(10)
    big.get(7, load)
    assert len(big) == 1 and big.nbytes == 100  # the shard just read is kept, even if too big
    big.get(8, load)
    assert len(big) == 1 and big.nbytes == 100
    with pytest.raises(ValueError):
        ShardCache(-1)


def test_a_tiny_cache_returns_the_same_meshes(tokenized):
    full = TokenizedDataset(tokenized, variant="all")
    tiny = TokenizedDataset(tokenized, variant="all", cache_bytes=1)
    order = np.random.default_rng(0).permutation(len(full))
    for i in order:
        a, b = full[int(i)], tiny[int(i)]
        assert (a.id, a.variant, a.angle) == (b.id, b.variant, b.angle)
        for name in FIELDS:
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert len(tiny.cache) == 1  # never more than the one shard just used
    assert full.cache.loads == len(full.index["shards"])
    assert tiny.cache.loads > full.cache.loads


def test_block_order_is_a_seeded_permutation_served_by_one_shard_at_a_time(tokenized):
    ds = TokenizedDataset(tokenized, variant="all", cache_bytes=1)
    order = ds.block_order(seed=3, shards_at_once=1)
    assert sorted(order.tolist()) == list(range(len(ds)))
    assert np.array_equal(order, ds.block_order(seed=3, shards_at_once=1))
    assert not np.array_equal(order, ds.block_order(seed=4, shards_at_once=1))
    shard_of = ds._mesh_shard[ds._select][order]
    runs = 1 + int(np.count_nonzero(np.diff(shard_of)))
    n_shards = len(ds.index["shards"])
    assert runs == n_shards  # each shard's items are contiguous in the order
    for i in order:
        ds[int(i)]
    assert ds.cache.loads == n_shards  # so a one-shard cache reads each shard once
    # the default group size follows the budget: a budget holding everything gives one group
    roomy = TokenizedDataset(tokenized, variant="all", cache_bytes=1 << 40)
    mixed = roomy._mesh_shard[roomy._select][roomy.block_order(seed=0)]
    assert 1 + np.count_nonzero(np.diff(mixed)) > n_shards  # shards interleave
    sizes = roomy.shard_nbytes()
    for s, size in enumerate(sizes):
        assert size == sum(a.nbytes for a in roomy._shards[s].read_arrays().values())


def test_views_share_the_cache_and_pickles_carry_no_arrays(tokenized):
    ds = TokenizedDataset(tokenized, variant="all")
    for i in range(len(ds)):
        ds[i]
    view = ds.filter(variant="selected")
    assert view.cache is ds.cache
    view[0]
    assert ds.cache.loads == len(ds.index["shards"])  # nothing read again
    blob = pickle.dumps(ds)
    fresh = pickle.dumps(TokenizedDataset(tokenized, variant="all"))
    assert ds.cache.nbytes > 10 * abs(len(blob) - len(fresh))  # a full cache adds nothing
    copy = pickle.loads(blob)
    assert len(copy.cache) == 0 and copy.cache.budget == ds.cache.budget
    assert np.array_equal(copy[3].faces, ds[3].faces)


def test_mapped_shards_equal_zarr_reads_and_compressed_shards_fall_back(tokenized, decimated, tmp_path):
    import zarr

    from meshgpt_data.formats.tokenized import mapped_arrays
    from meshgpt_data.tokenize.stage import TokenizeConfig, tokenize_dataset

    ds = TokenizedDataset(tokenized, variant="all")
    for shard in ds._shards:
        names = [spec.name for spec in shard.specs]
        mapped = mapped_arrays(shard.path, names)
        assert mapped is not None  # tokenize writes uncompressed shards by default
        group = zarr.open_group(str(shard.path), mode="r")
        for name in names:
            stored = group[name][...]
            assert mapped[name].dtype == stored.dtype and np.array_equal(mapped[name], stored), name
            assert not mapped[name].flags.writeable
    tokenize_dataset(decimated, tmp_path / "lz4", TokenizeConfig(compression="lz4"))
    lz4 = TokenizedDataset(tmp_path / "lz4", variant="all")
    assert mapped_arrays(lz4._shards[0].path, ["faces"]) is None
    assert len(lz4) == len(ds)
    for i in range(len(ds)):
        for name in FIELDS:
            assert np.array_equal(getattr(lz4[i], name), getattr(ds[i], name)), name
    disk = {p: sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) for p in (tokenized, tmp_path / "lz4")}
    assert disk[tmp_path / "lz4"] < disk[tokenized]


def test_training_order_reads_each_shard_once_per_epoch(tokenized):
    from meshgpt_model.train.data import MeshTokenDataset

    data = MeshTokenDataset(TokenizedDataset(tokenized, cache_bytes=1), variant="all")
    order = data.epoch_order(0, 1)
    assert sorted(order.tolist()) == list(range(len(data)))
    assert not np.array_equal(order, data.epoch_order(0, 2))  # a new order every epoch
    for i in order:
        data[int(i)]
    assert data.data.cache.loads == len(data.data.index["shards"])
