"""The grain pipeline: shapes, per-epoch shuffles, process sharding, exact resume."""

import numpy as np
import pytest

from jparking.config import DataConfig
from jparking.data.pipeline import make_dataset, make_iterator, make_spec
from jparking.data.reader import scan_split

CFG = DataConfig(image_size=(32, 32))


def _key(batch):
    return batch["index"].tolist()


def test_shapes_and_epochs(small_dataset):
    samples, _ = scan_split(small_dataset, "train", CFG)
    spec = make_spec(len(samples), 8, 2)
    assert spec.steps_per_epoch == 47 // 8
    ds = make_dataset(samples, CFG, spec, seed=3)
    assert len(ds) == spec.total_steps
    b = ds[0]
    assert b["images"].shape == (8, 4, 32, 32, 3) and b["images"].dtype == np.uint8
    assert b["intrinsics"].shape == (8, 4, 3, 3) and b["extrinsics"].shape == (8, 4, 4, 4)
    assert b["tokens"].shape == (8, 63) and b["tokens"].dtype == np.int32
    assert b["points"].shape == (8, 30, 2) and b["target"].shape == (8, 2)
    # Each epoch sees distinct samples and the two epochs are shuffled differently.
    e0 = sum((_key(ds[i]) for i in range(spec.steps_per_epoch)), [])
    e1 = sum((_key(ds[i]) for i in range(spec.steps_per_epoch, spec.total_steps)), [])
    assert len(set(e0)) == len(e0) and e0 != e1


def test_process_shards_partition_global_batches(small_dataset):
    samples, _ = scan_split(small_dataset, "train", CFG)
    whole = make_dataset(samples, CFG, make_spec(len(samples), 8, 1), seed=5)
    parts = [make_dataset(samples, CFG, make_spec(len(samples), 8, 1, p, 2), seed=5) for p in range(2)]
    for g in range(len(whole)):
        joined = _key(parts[0][g]) + _key(parts[1][g])
        assert joined == _key(whole[g])


def test_bad_batch_size(small_dataset):
    samples, _ = scan_split(small_dataset, "train", CFG)
    with pytest.raises(ValueError, match="multiple of the 2 JAX processes"):
        make_spec(len(samples), 7, 1, 0, 2)
    with pytest.raises(ValueError, match="larger than the 47"):
        make_spec(len(samples), 64, 1)


def test_resume_with_two_workers(small_dataset):
    samples, _ = scan_split(small_dataset, "train", CFG)
    spec = make_spec(len(samples), 4, 2)
    it = make_iterator(samples, CFG, spec, seed=11, num_workers=2)
    for _ in range(3):
        next(it)
    state = it.get_state()
    expected = [next(it) for _ in range(4)]
    it.close()
    resumed = make_iterator(samples, CFG, spec, seed=11, num_workers=2)
    resumed.set_state(state)
    got = [next(resumed) for _ in range(4)]
    resumed.close()
    for a, b in zip(expected, got):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
