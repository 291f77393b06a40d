"""The keyframes' feature store: a bounded number in memory, the rest on disk or made again."""

import gc

import pytest
import torch

from lgu_recon.geometry.grid import BLOCKS
from lgu_recon.slam.buffer import KeyframeBuffer
from lgu_recon.slam.features import FeatureStore


def _features(key: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(key)
    return {"gray": torch.randint(0, 256, (24, 32), dtype=torch.uint8, generator=g),
            "texture": torch.rand(24, 32, generator=g).half()}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_only_the_resident_stay_in_memory_and_the_others_come_back_from_disk():
    store = FeatureStore(resident=2)
    for key in range(5):
        store.put(key, _features(key))
    assert store.in_memory == 2
    spilled = sorted(p.name for p in store._dir.iterdir())
    assert spilled == ["0.pt", "1.pt", "2.pt"]
    for key in (0, 4, 2, 0):  # read back, in any order, exactly as stored
        assert _same(store.get(key), _features(key))
        assert store.in_memory == 2
    store.drop(1)
    assert not (store._dir / "1.pt").exists()
    with pytest.raises(KeyError, match="frame 1"):
        store.get(1)


def test_a_store_that_makes_its_features_makes_them_again_only_once_they_left_memory():
    made = []

    def make(key):
        made.append(key)
        return _features(key)

    store = FeatureStore(resident=2, make=make)
    assert _same(store.get(7), _features(7)) and made == [7]
    store.get(7)
    store.get(8)
    assert made == [7, 8]  # both still in memory
    store.get(9)  # 7 leaves memory, and is not written to disk
    assert store._dir is None
    store.get(7)
    assert made == [7, 8, 9, 7]


def test_the_spill_directory_goes_with_the_store():
    store = FeatureStore(resident=1)
    store.put(0, _features(0))
    store.put(1, _features(1))
    where = store._dir
    assert (where / "0.pt").exists()
    del store
    gc.collect()
    assert not where.exists()


def test_buffer_finds_the_features_of_its_slots_after_removal_and_truncation():
    buf = KeyframeBuffer(4, (24, 32), torch.tensor([30.0, 30.0, 16.0, 12.0]), BLOCKS,
                         features=FeatureStore(resident=2))
    for fid in (10, 11, 12, 13, 14, 15):  # grows past its capacity too
        buf.append(fid, float(fid), _features(fid))
    buf.remove(1)  # frame 11
    assert buf.frame_ids[:buf.n].tolist() == [10, 12, 13, 14, 15]
    for k, fid in enumerate(buf.frame_ids[:buf.n].tolist()):
        assert _same(buf.features_of(k), _features(fid))
    buf.truncate(3)
    assert not (buf.features._dir / "14.pt").exists() and not (buf.features._dir / "15.pt").exists()
    buf.refeature(lambda fid: _features(fid + 100))  # the filler's resolution
    assert _same(buf.features_of(2), _features(113))
