"""The dataset reader against values computed independently in the test."""

import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from jparking.config import DataConfig, load_config
from jparking.data.reader import DatasetError, scan_split
from jparking.data.pipeline import DecodeSample, eval_batches
from jparking.sim.bev_map import BevGrid

from tests._datasets import CAM_H, CAM_W, arc_poses, write_small_dataset, write_task


def _euler(roll, yaw, pitch):
    """Rz(yaw) Ry(pitch) Rx(roll) written out by hand (degrees in)."""
    r, y, p = map(math.radians, (roll, yaw, pitch))
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    return rz @ ry @ rx


def _expected(poses_deg, j, stride=3, n=30, xy_max=12.0, bins=1200):
    last = len(poses_deg) - 1
    x, y, z, roll, yaw, pitch = poses_deg[j]
    rot = _euler(roll, yaw, pitch)
    pts = []
    for k in range(n):
        f = min(j + stride * (k + 1), last)
        d = poses_deg[f][:3] - poses_deg[j][:3]
        pts.append((rot.T @ d)[:2])
        if f == last:
            break
    pts = np.array(pts)
    toks = [1200]
    for px, py in pts:
        toks += [int(((px + xy_max) / (2 * xy_max)) * (bins - 1)), int(((py + xy_max) / (2 * xy_max)) * (bins - 1))]
    toks.append(1201)
    toks += [1202] * (63 - len(toks))
    tgt = (rot.T @ (poses_deg[last][:3] - poses_deg[j][:3]))[:2]
    return pts, np.array(toks), tgt


def test_samples_match_independent_computation(small_dataset):
    cfg = DataConfig()
    samples, skips = scan_split(small_dataset, "train", cfg)
    assert skips == []
    assert len(samples) == 20 + 15 + 12
    # ordered by scene, task, frame
    names = [(s.task_dir.split("/")[-2], s.task_dir.split("/")[-1], s.frame) for s in samples]
    assert names == sorted(names)
    poses = arc_poses(20, 1.0, 2.0, 10.0, -60.0)
    for j in (0, 5, 13, 19):
        s = samples[j]
        pts, toks, tgt = _expected(poses, j)
        assert s.num_points == len(pts)
        np.testing.assert_allclose(s.points[: len(pts)], pts, atol=1e-5)
        np.testing.assert_allclose(s.points[len(pts):], np.broadcast_to(pts[-1], (30 - len(pts), 2)), atol=1e-5)
        np.testing.assert_array_equal(s.tokens, toks)
        np.testing.assert_allclose(s.target, tgt, atol=1e-5)


def _reference_progress(poses_deg, frames):
    """Progress as the reference's loader: 1 - distance driven / total, negated unless the yaw
    grows from the first frame to the last (degrees, wrapped once)."""
    step = [math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(poses_deg[:-1], poses_deg[1:])]
    driven = [0.0]
    for d in step:
        driven.append(driven[-1] + d)
    change = poses_deg[-1][4] - poses_deg[0][4]
    change = change + 360 if change <= -180 else change - 360 if change > 180 else change
    sign = 1.0 if change > 0 else -1.0
    return [sign * (1 - driven[f] / driven[-1]) for f in frames]


@pytest.mark.parametrize("task,poses", [
    # the folder says _left, the yaw grows by 70 degrees: the reference's "right", progress positive
    ("task1_left", arc_poses(15, -3.0, 0.5, 90.0, 70.0)),
    ("task0_right", arc_poses(20, 1.0, 2.0, 10.0, -60.0)),  # yaw falls: "left", negative
])
def test_progress_item(small_dataset, task, poses):
    cfg = DataConfig(item_number=3)
    samples, _ = scan_split(small_dataset, "train", cfg)
    s = next(s for s in samples if s.task_dir.endswith(task) and s.frame == 2)
    assert s.tokens.shape == (93,)
    last = len(poses) - 1
    frames = [min(2 + 3 * (k + 1), last) for k in range(s.num_points)]
    expected = [int((p + 1) / 2 * 1199) for p in _reference_progress(poses, frames)]
    np.testing.assert_array_equal(s.tokens[3:1 + 3 * s.num_points:3], expected)
    assert s.tokens[1 + 3 * s.num_points] == 1201


def test_progress_from_uneven_steps_and_a_wrapped_yaw(tmp_path):
    """Frames unevenly spaced (progress is distance, not frame count) and a yaw crossing ±180."""
    poses = arc_poses(12, 0.0, 0.0, 150.0, 80.0)
    poses[:, 0] *= np.linspace(1.0, 2.5, 12)
    poses[:, 4] = (poses[:, 4] + 180.0) % 360.0 - 180.0  # stored wrapped: 150 ... -130
    write_task(tmp_path, "train", "s", "t", poses)
    samples, _ = scan_split(tmp_path, "train", DataConfig(item_number=3))
    s = samples[0]
    frames = [min(3 * (k + 1), 11) for k in range(s.num_points)]
    expected = [int((p + 1) / 2 * 1199) for p in _reference_progress(poses, frames)]
    assert min(expected) >= 599 < expected[0]  # the yaw grew by 80 degrees across ±180: positive
    np.testing.assert_array_equal(s.tokens[3:1 + 3 * s.num_points:3], expected)
    assert s.yaw_change_deg == pytest.approx(80.0)


def test_tasks_the_reference_refuses_are_read_and_named(small_dataset, capsys):
    from jparking.data.inspect import main as inspect_main

    samples, skips = scan_split(small_dataset, "train", DataConfig())
    assert skips == [] and len({s.task_dir for s in samples}) == 3  # all read here
    assert inspect_main([str(small_dataset)]) == 0
    out = capsys.readouterr().out
    # scene1/task0_left turns 55 degrees: outside the 60-120 the reference's loader reads
    assert "reference refuses: " + str(small_dataset / "train" / "scene1" / "task0_left") + " (yaw change +55.0 deg)" in out
    assert "task1_left (" not in out  # 70 degrees: read there too
    assert inspect_main([str(small_dataset), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert {r["task"].rsplit("/", 2)[-2] + "/" + r["task"].rsplit("/", 1)[-1]: round(r["yaw_change_deg"], 6)
            for r in rec["reference_refuses"]}.get("scene1/task0_left") == 55.0


def test_image_normalisation_and_intrinsics(small_dataset):
    cfg = DataConfig(image_size=(32, 64))
    samples, _ = scan_split(small_dataset, "train", cfg)
    s = samples[3]
    out = DecodeSample(cfg).map(s)
    # the pipeline sends the resized bytes; the model normalises them on the device
    assert out["images"].shape == (4, 32, 64, 3) and out["images"].dtype == np.uint8
    raw = cv2.cvtColor(cv2.imread(s.image_paths[2]), cv2.COLOR_BGR2RGB)
    # nearest neighbour as the reference's PIL Image.NEAREST (pixel centres)
    resized = np.asarray(Image.fromarray(raw).resize((64, 32), resample=Image.NEAREST))
    np.testing.assert_array_equal(out["images"][2], resized)
    from jparking.models.parking_model import normalise_images
    want = (resized / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    got = np.asarray(normalise_images(jnp.asarray(out["images"]), cfg))
    assert got.dtype == np.float32
    np.testing.assert_allclose(got[2], want, atol=1e-5)
    # and an image already normalised (float) passes unchanged
    np.testing.assert_array_equal(np.asarray(normalise_images(jnp.asarray(got), cfg)), got)
    f = CAM_W / (2 * math.tan(math.radians(127) / 2))
    k = s.intrinsics[0]
    np.testing.assert_allclose([k[0, 0], k[1, 1], k[0, 2], k[1, 2]],
                               [f * 64 / CAM_W, f * 32 / CAM_H, CAM_W / 2 * 64 / CAM_W, CAM_H / 2 * 32 / CAM_H], rtol=1e-6)


def _task(root):
    return root / "train" / "scene0" / "task0_right"


@pytest.mark.parametrize("case", ["missing_png", "corrupt_png", "bad_json", "missing_field", "gap",
                                  "non_finite", "no_camera_config", "out_of_range"])
def test_bad_input_is_named(small_dataset, case):
    t = _task(small_dataset)
    frame = None
    if case == "missing_png":
        (t / "rgb_left" / "0004.png").unlink()
        reason = "missing image rgb_left/0004.png"
    elif case == "corrupt_png":
        (t / "rgb_rear" / "0002.png").write_bytes(b"not a png")
        reason = "rgb_rear/0002.png is not a readable PNG"
    elif case == "bad_json":
        (t / "measurements" / "0003.json").write_text('{"x": 1.0, "y":')
        reason = "measurements/0003.json is not valid JSON"
    elif case == "missing_field":
        (t / "measurements" / "0007.json").write_text(json.dumps({"x": 1, "y": 2, "z": 0, "roll": 0, "yaw": 0}))
        reason = "lacks pose field(s) ['pitch']"
    elif case == "non_finite":
        p = json.loads((t / "measurements" / "0005.json").read_text())
        (t / "measurements" / "0005.json").write_text(json.dumps({**p, "y": float("nan"), "yaw": float("inf")}))
        reason = "measurements/0005.json has non-finite pose field(s) y = nan, yaw = inf"
    elif case == "gap":
        (t / "measurements" / "0010.json").unlink()
        reason = "gap in frame numbering, missing measurements/0010.json"
    elif case == "no_camera_config":
        (t / "camera_config_right_hand.json").unlink()
        reason = "missing camera_config_right_hand.json"
    else:
        p = json.loads((t / "measurements" / "0019.json").read_text())
        p["x"] += 30.0
        (t / "measurements" / "0019.json").write_text(json.dumps(p))
        reason = "beyond xy_max"
        frame = 0
    samples, skips = scan_split(small_dataset, "train", DataConfig())
    assert skips, case
    assert any(reason in k.reason and k.task == str(t) for k in skips), [str(k) for k in skips]
    if frame is None:
        assert len(samples) == 15 + 12 and len(skips) == 1  # the whole task, nothing else
    else:
        assert any(k.frame == frame for k in skips)
        assert all(not s.task_dir == str(t) or s.frame not in {k.frame for k in skips} for s in samples)
    with pytest.raises(DatasetError, match=str(t)):
        scan_split(small_dataset, "train", DataConfig(on_bad_sample="error"))


def test_missing_split(tmp_path):
    with pytest.raises(DatasetError, match="no 'train' split"):
        scan_split(tmp_path, "train", DataConfig())


def _inspect(*args):
    return subprocess.run([sys.executable, "-m", "jparking.data.inspect", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_inspect_cli(small_dataset):
    r = _inspect(small_dataset)
    assert r.returncode == 0, r.stderr
    assert "47 samples in 3 tasks (train); 0 skipped" in r.stdout
    r = _inspect(small_dataset, "--sample", 5, "--json")
    rec = json.loads(r.stdout)
    pts, toks, tgt = _expected(arc_poses(20, 1.0, 2.0, 10.0, -60.0), 5)
    assert rec["frame"] == 5 and rec["task"].endswith("task0_right")
    assert rec["tokens"] == toks.tolist()
    np.testing.assert_allclose(rec["target"], tgt, atol=1e-5)
    (_task(small_dataset) / "rgb_front" / "0001.png").unlink()
    r = _inspect(small_dataset)
    assert r.returncode == 1 and "missing image rgb_front/0001.png" in r.stdout


def test_frame_step_keeps_every_kth_frame(small_dataset):
    every, _ = scan_split(small_dataset, "train", DataConfig())
    third, _ = scan_split(small_dataset, "train", DataConfig(frame_step=3))
    assert [(s.task_dir, s.frame) for s in third] == [(s.task_dir, s.frame) for s in every if s.frame % 3 == 0]
    same = {(s.task_dir, s.frame): s for s in every}
    for s in third:  # waypoints still come from every frame
        np.testing.assert_array_equal(s.tokens, same[(s.task_dir, s.frame)].tokens)


def test_target_heading_in_ego_frame(small_dataset):
    samples, _ = scan_split(small_dataset, "train", DataConfig())
    poses = arc_poses(20, 1.0, 2.0, 10.0, -60.0)
    for j in (0, 7):
        rot_j = _euler(*poses[j][[3, 4, 5]])
        rot_l = _euler(*poses[-1][[3, 4, 5]])
        rel = rot_j.T @ rot_l
        assert abs(samples[j].target_yaw - math.atan2(rel[1, 0], rel[0, 0])) < 1e-9
    assert abs(samples[19].target_yaw) < 1e-9


def test_split_folders_from_the_reference_config(small_dataset, tmp_path_factory, capsys):
    """training_dir / validation_dir of the reference's file name the split folders read."""
    from jparking.data.inspect import main as inspect_main
    from jparking.train.trainer import ensure_dataset

    (small_dataset / "train").rename(small_dataset / "fit")
    (small_dataset / "val").rename(small_dataset / "holdout")
    conf = tmp_path_factory.mktemp("conf") / "training_real.yaml"
    conf.write_text(f"data_dir: '{small_dataset}'\ntraining_dir: fit\nvalidation_dir: holdout\n")
    cfg = load_config(conf)
    ensure_dataset(cfg, small_dataset)  # finds the dataset under fit/, generates nothing
    assert sorted(p.name for p in small_dataset.iterdir()) == ["fit", "holdout"]
    assert inspect_main([str(small_dataset), "--config", str(conf)]) == 0
    assert "47 samples in 3 tasks (fit)" in capsys.readouterr().out
    val, _ = scan_split(small_dataset, cfg.data.val_split, cfg.data)
    assert len(val) == 10 and all("/holdout/" in s.task_dir for s in val)
    conf.write_text(f"data_dir: '{small_dataset}'\n")
    with pytest.raises(FileNotFoundError, match="train"):
        ensure_dataset(load_config(conf), small_dataset)


TINY_GRID = BevGrid((-10.0, 10.0, 0.4), (-10.0, 10.0, 0.4))  # configs/tiny.yaml's BEV grid


def test_bev_gt_maps_are_read_with_a_grid(tmp_path):
    root = write_small_dataset(tmp_path, bev_bounds=(TINY_GRID.x_bound, TINY_GRID.y_bound))
    cfg = DataConfig(image_size=(32, 64))
    samples, skips = scan_split(root, "train", cfg, TINY_GRID)
    assert skips == [] and len(samples) == 20 + 15 + 12
    for s in (samples[0], samples[7], samples[-1]):
        path = Path(s.task_dir) / "bev_gt" / f"{s.frame:04d}.png"
        assert s.bev_gt_path == str(path)
        got = DecodeSample(cfg).map(s)["bev_gt"]
        assert got.shape == (50, 50) and got.dtype == np.int32
        np.testing.assert_array_equal(got, cv2.imread(str(path), cv2.IMREAD_UNCHANGED))
    batch = next(eval_batches(samples, cfg, 4))
    assert batch["bev_gt"].shape == (4, 50, 50)
    # without a grid the samples are the reference layout's, the maps unread
    plain, _ = scan_split(root, "train", cfg)
    assert plain[0].bev_gt_path == "" and "bev_gt" not in DecodeSample(cfg).map(plain[0])


@pytest.mark.parametrize("case", ["no_folder", "other_grid", "missing_map", "wrong_size"])
def test_bad_bev_gt_is_named(tmp_path, case):
    root = write_small_dataset(tmp_path, bev_bounds=(TINY_GRID.x_bound, TINY_GRID.y_bound))
    t = _task(root)
    if case == "no_folder":
        shutil.rmtree(t / "bev_gt")
        reason = "no bev_gt/ folder, which model.bev_seg_head needs"
    elif case == "other_grid":
        (t / "bev_gt" / "grid.json").write_text(json.dumps({"x_bound": [-10, 10, 0.1], "y_bound": [-10, 10, 0.1]}))
        reason = "bev_gt/grid.json has x_bound [-10.0, 10.0, 0.1]"
    elif case == "missing_map":
        (t / "bev_gt" / "0005.png").unlink()
        reason = "missing image bev_gt/0005.png"
    else:
        cv2.imwrite(str(t / "bev_gt" / "0003.png"), np.zeros((50, 40), np.uint8))
        reason = "bev_gt/0003.png is 40×50, the BEV grid says 50×50"
    samples, skips = scan_split(root, "train", DataConfig(), TINY_GRID)
    assert [(k.task, k.frame) for k in skips] == [(str(t), None)] and reason in skips[0].reason, skips
    assert len(samples) == 15 + 12
    with pytest.raises(DatasetError, match=re.escape(reason)):
        scan_split(root, "train", DataConfig(on_bad_sample="error"), TINY_GRID)
