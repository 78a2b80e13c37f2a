"""Training-sample augmentations on a dataset the simulator rendered. Mirrored samples
(data.mirror_prob): what the network reads of a mirrored sample is the mirror image of what it
reads of the sample. Colour jitter (data.color_jitter): colours only, by hand, drawn by position."""

import dataclasses

import numpy as np
import pytest

from jparking.config import ConfigError, DataConfig, load_config
from jparking.data.pipeline import (COLOR_STREAM, DecodeSample, color_factors, jitter_colors, make_dataset,
                                    make_spec, mirror_arrays)
from jparking.data.reader import scan_split
from jparking.geometry import MIRRORED_CAMERAS
from jparking.sim.bev_map import TARGET, BevGrid
from jparking.tokens import sequence_to_points

CFG = DataConfig(image_size=(32, 64), item_number=3)
GRID = BevGrid((-10.0, 10.0, 0.4), (-10.0, 10.0, 0.4))
DOWNSAMPLE = 8


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    from jparking.config import SimConfig
    from jparking.sim.generate import generate_dataset

    out = tmp_path_factory.mktemp("mirror")
    generate_dataset(out, 3, 0, seed=5, scenes=("A", "B", "C"), workers=1, sim_cfg=SimConfig(render_size=(96, 54)),
                     progress=False, bev_grid=GRID)
    got, skips = scan_split(out, "train", CFG, bev_grid=GRID, depth_downsample=DOWNSAMPLE)
    assert not skips and len(got) > 20
    return got


def test_a_mirrored_sample_is_the_mirror_image_of_the_sample(samples):
    import jax.numpy as jnp

    from jparking.models.lift_splat import geometry, make_frustum

    decode = DecodeSample(CFG)
    left = [s for s in samples if s.task_dir.endswith("_left") and s.num_points >= 10]
    right = [s for s in samples if s.task_dir.endswith("_right") and s.num_points >= 10]
    for s in (left[1], right[2]):
        a = decode.map(s)
        m = mirror_arrays(a, s, CFG)
        for c in range(4):  # each image is its mirror camera's, flipped left-right
            np.testing.assert_array_equal(m["images"][c], a["images"][MIRRORED_CAMERAS[c]][:, ::-1])
        # the network's own lift: the mirrored rig places the flipped feature columns at the
        # mirror images of the points the rig places the columns at
        frustum = jnp.asarray(make_frustum(CFG.image_size, DOWNSAMPLE, (1.0, 9.0, 2.0)))
        pts = np.asarray(geometry(frustum, a["intrinsics"][None], a["extrinsics"][None]))[0]
        pts_m = np.asarray(geometry(frustum, m["intrinsics"][None], m["extrinsics"][None]))[0]
        for c in range(4):
            want = pts[MIRRORED_CAMERAS[c]][:, :, ::-1] * np.array([1.0, -1.0, 1.0])
            np.testing.assert_allclose(pts_m[c], want, atol=2e-4)
        # depth labels along those rays follow them
        for c in range(4):
            np.testing.assert_array_equal(m["depth_gt"][c], a["depth_gt"][MIRRORED_CAMERAS[c]][:, ::-1])
        # the target and the waypoints, read back from the tokens as training scores them
        np.testing.assert_allclose(m["target"], a["target"] * [1, -1])
        assert m["target_yaw"] == pytest.approx(-a["target_yaw"])
        n = int(a["num_points"])
        pts_a, k_a = sequence_to_points(a["tokens"], token_nums=CFG.token_nums, xy_max=CFG.xy_max, item_number=3)
        pts_b, k_b = sequence_to_points(m["tokens"], token_nums=CFG.token_nums, xy_max=CFG.xy_max, item_number=3)
        assert k_a == k_b == n
        bin_m = 2 * CFG.xy_max / (CFG.token_nums - 1)
        np.testing.assert_array_equal(pts_b[:, 0], pts_a[:, 0])
        np.testing.assert_allclose(pts_b[:, 1], -s.points[:n, 1], atol=bin_m)
        np.testing.assert_allclose(pts_a[:, 1], s.points[:n, 1], atol=bin_m)
        # progress: the third item of every waypoint, its sign turned (a left task mirrored is a right one)
        prog = lambda seq: seq[3:1 + 3 * n:3] * (2.0 / (CFG.token_nums - 1)) - 1.0  # noqa: E731
        np.testing.assert_allclose(prog(a["tokens"]), s.progress[:n], atol=2.0 / (CFG.token_nums - 1))
        np.testing.assert_allclose(prog(m["tokens"]), -s.progress[:n], atol=2.0 / (CFG.token_nums - 1))
        assert np.any(np.abs(s.progress[:n]) > 0.1)
        # the target slot of the BEV labels lies by the mirrored target (the parked rear axle,
        # up to ~1.3 m from the slot's centre), in the grid the network's cells use: (x, y) index
        res, (x0, y0) = 0.4, (GRID.x_bound[0], GRID.y_bound[0])
        for labels, target in ((a["bev_gt"], a["target"]), (m["bev_gt"], m["target"])):
            i, j = np.nonzero(labels == TARGET)
            assert i.size > 10
            centre = np.array([x0 + (i.mean() + 0.5) * res, y0 + (j.mean() + 0.5) * res])
            assert np.linalg.norm(centre - target) < 2.0, (centre, target)
        assert abs(a["target"][1]) > 2.0  # so that a map not mirrored would fail the check above


def test_the_pipeline_mirrors_by_position_and_seed(samples):
    spec = make_spec(len(samples), 4, 2)
    plain = make_dataset(samples, CFG, spec, seed=3)
    half = dataclasses.replace(CFG, mirror_prob=0.5)
    one, again = make_dataset(samples, half, spec, seed=3), make_dataset(samples, half, spec, seed=3)
    decode, mirrored = DecodeSample(CFG), 0
    for step in range(spec.total_steps):
        a, b, c = plain[step], one[step], again[step]
        assert a["index"].tolist() == b["index"].tolist()  # the same order as without mirroring
        for key in b:
            np.testing.assert_array_equal(b[key], c[key])  # and the same draws every time
        for row, idx in enumerate(b["index"]):
            s = samples[int(idx)]
            flipped = not np.array_equal(b["images"][row], a["images"][row])
            want = mirror_arrays(decode.map(s), s, CFG) if flipped else decode.map(s)
            for key in want:
                np.testing.assert_array_equal(b[key][row], want[key])
            mirrored += flipped
    rows = spec.total_steps * spec.global_batch
    assert 0.3 * rows < mirrored < 0.7 * rows
    other = make_dataset(samples, half, spec, seed=4)
    assert any(not np.array_equal(other[i]["images"], one[i]["images"]) for i in range(spec.total_steps))


def test_mirroring_is_checked():
    with pytest.raises(ConfigError, match="mirror_prob = 1.5"):
        DataConfig(mirror_prob=1.5)
    with pytest.raises(ConfigError, match="symmetric about the car's axis"):
        load_config("configs/tiny.yaml", ["data.mirror_prob=0.5", "model.bev_y_bound=[-8.0,10.0,0.4]"])
    assert load_config("configs/tiny.yaml", ["data.mirror_prob=0.5"]).data.mirror_prob == 0.5


def test_jitter_colors_by_hand():
    img = np.zeros((4, 1, 2, 3), np.uint8)
    img[0] = [[10, 20, 30], [200, 100, 0]]
    img[1] = [[100, 100, 100], [200, 200, 200]]
    img[2] = [[200, 100, 50], [200, 100, 50]]
    img[3] = img[2]
    factors = np.array([[1.5, 1.0, 1.0],   # brightness: v·1.5, clipped at 255
                        [1.0, 0.5, 1.0],   # contrast: grey levels 100, 200 about their mean 150
                        [1.0, 1.0, 0.0],   # saturation 0: the pixel's grey 0.299·200 + 0.587·100 + 0.114·50
                        [1.0, 1.0, 2.0]],  # saturation 2: 124.2 + 2·(v − 124.2), clipped
                       np.float32)
    got = jitter_colors(img, factors)
    assert got.dtype == np.uint8
    np.testing.assert_array_equal(got[0], [[[15, 30, 45], [255, 150, 0]]])
    np.testing.assert_array_equal(got[1], [[[125, 125, 125], [175, 175, 175]]])
    np.testing.assert_array_equal(got[2], [[[124, 124, 124], [124, 124, 124]]])
    np.testing.assert_array_equal(got[3], [[[255, 76, 0], [255, 76, 0]]])
    np.testing.assert_array_equal(jitter_colors(img, np.ones((4, 3), np.float32)), img)  # factors 1: unchanged


def test_the_pipeline_jitters_colours_by_position_and_seed(samples):
    spec = make_spec(len(samples), 4, 2)
    plain = make_dataset(samples, CFG, spec, seed=3)
    jit = dataclasses.replace(CFG, color_jitter=0.3)
    one, again = make_dataset(samples, jit, spec, seed=3), make_dataset(samples, jit, spec, seed=3)
    both = make_dataset(samples, dataclasses.replace(jit, mirror_prob=0.5), spec, seed=3)
    mirrored = make_dataset(samples, dataclasses.replace(CFG, mirror_prob=0.5), spec, seed=3)
    changed = 0
    for step in range(spec.total_steps):
        a, b, c = plain[step], one[step], again[step]
        for key in a:
            if key != "images":
                np.testing.assert_array_equal(b[key], a[key])  # labels, rig and order as without
            np.testing.assert_array_equal(b[key], c[key])  # the same draws every time
        for row in range(spec.global_batch):
            position = step * spec.global_batch + row
            f = color_factors(np.random.default_rng([3, COLOR_STREAM, position]), 4, 0.3)
            assert np.all((f >= 0.7) & (f <= 1.3))
            np.testing.assert_array_equal(b["images"][row], jitter_colors(a["images"][row], f))
            # with the mirror too: the mirrored sample's images, jittered by the same draw
            np.testing.assert_array_equal(both[step]["images"][row], jitter_colors(mirrored[step]["images"][row], f))
            changed += not np.array_equal(b["images"][row], a["images"][row])
    assert changed == spec.total_steps * spec.global_batch


def test_color_jitter_is_checked():
    with pytest.raises(ConfigError, match="color_jitter = 1.0.*in \\[0, 1\\)"):
        DataConfig(color_jitter=1.0)
    assert load_config("configs/tiny.yaml", ["data.color_jitter=0.2"]).data.color_jitter == 0.2
