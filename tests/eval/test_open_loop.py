"""The one open-loop evaluator (trainer validation and evaluate.py --open-loop): every sample
scored once, padding rows of the last batch left out."""

import numpy as np

from jparking.config import load_config
from jparking.data.reader import scan_split
from jparking.eval.metrics import mean_metrics, open_loop_metrics
from jparking.eval.open_loop import greedy_open_loop


def test_every_sample_is_scored_once_whatever_the_batch(small_dataset):
    cfg = load_config("configs/tiny.yaml")
    samples, _ = scan_split(small_dataset, cfg.data.val_split, cfg.data)
    assert len(samples) % 4  # the last batch of 4 is padded
    p = cfg.data.num_points
    seen = []

    def plan(images, intrinsics, extrinsics, target):  # a plan that stays where it is
        assert images.dtype == np.uint8 and target.shape[0] == images.shape[0]
        seen.append(images.shape[0])
        return np.zeros((images.shape[0], p, 2), np.float32), np.full((images.shape[0],), p, np.int32)

    got = greedy_open_loop(samples, cfg, 4, plan)
    assert seen == [4] * (-(-len(samples) // 4))
    gt = np.stack([s.points for s in samples])
    n = np.array([s.num_points for s in samples])
    want = mean_metrics(open_loop_metrics(np.zeros_like(gt), np.full((len(samples),), p), gt, n))
    assert set(got) == {"l2", "hausdorff", "fourier"}
    for k in got:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-6)
    assert greedy_open_loop(samples, cfg, 3, plan) == got  # batch size changes nothing
