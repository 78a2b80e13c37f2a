"""The dataset writer: layout, determinism, the reader's view of it, CLI errors."""

import json
import re
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from jparking import geometry
from jparking.sim.generate import SPLITS, check_dataset, generate_dataset, main, scene_seed
from jparking.sim.scene import Scene

from jparking.config import SimConfig
from tests._datasets import digest

TINY_SIM = SimConfig(render_size=(96, 54))  # as in conftest.py's tiny_dataset


def test_layout(tiny_dataset, tiny_sim):
    assert tiny_sim == TINY_SIM
    out, tasks = tiny_dataset
    assert len(tasks) == 3
    train = sorted((out / "train").glob("*/*"))
    val = sorted((out / "val").glob("*/*"))
    assert len(train) == 2 and len(val) == 1
    for task in train + val:
        assert task.name.endswith(("_left", "_right"))
        cam = json.loads((task / "camera_config_right_hand.json").read_text())
        assert geometry.load_camera_config(task / "camera_config_right_hand.json") == cam
        frames = sorted((task / "measurements").glob("*.json"))
        n = len(frames)
        assert n > 30 and [p.stem for p in frames] == [f"{i:04d}" for i in range(n)]
        for folder in geometry.CAMERA_FOLDERS:
            pngs = sorted((task / folder).glob("*.png"))
            assert [p.stem for p in pngs] == [f"{i:04d}" for i in range(n)]
        img = cv2.imread(str(task / "rgb_front" / "0000.png"))
        assert img.shape == (TINY_SIM.render_size[1], TINY_SIM.render_size[0], 3)
        poses = [json.loads(p.read_text()) for p in frames]
        assert set(poses[0]) == {"x", "y", "z", "roll", "yaw", "pitch"}
        # the reference's loader: last yaw minus first (degrees, wrapped once), strictly inside
        # 60-120 or it raises; its toolkit names a positive change "_right"
        change = poses[-1]["yaw"] - poses[0]["yaw"]
        change = change + 360 if change <= -180 else change - 360 if change > 180 else change
        assert 60 < abs(change) < 120
        assert task.name.endswith("_right" if change > 0 else "_left")
        # frames every expert_speed / record_hz metres, the last one the parked pose
        xy = np.array([[p["x"], p["y"]] for p in poses])
        step = np.hypot(*np.diff(xy, axis=0).T)
        np.testing.assert_allclose(step, TINY_SIM.expert_speed / TINY_SIM.record_hz, rtol=0.01)
        info = json.loads((task / "scene.json").read_text())
        scene = Scene.from_dict(info["scene"])
        goal = json.loads((task / "parking_goal" / "0001.json").read_text())
        np.testing.assert_allclose([goal["x"], goal["y"]], scene.target_pose()[:2], atol=1e-9)
        np.testing.assert_allclose([poses[-1]["x"], poses[-1]["y"]], scene.target_pose()[:2], atol=1e-9)
        assert scene.scene_type in task.parent.name


def test_val_lots_are_not_train_lots(tiny_dataset):
    out, _ = tiny_dataset
    seeds = {split: {json.loads(p.read_text())["scene"]["seed"] for p in (out / split).glob("*/*/scene.json")}
             for split in ("train", "val")}
    assert not seeds["train"] & seeds["val"]
    for i in range(50):
        assert scene_seed(0, "train", i) % 4 == SPLITS["train"]
        assert scene_seed(0, "val", i) % 4 == SPLITS["val"]


def test_same_seed_same_bytes(tiny_dataset, tmp_path):
    """Rewriting the tiny dataset with 2 worker processes gives the very same files."""
    out, _ = tiny_dataset
    generate_dataset(tmp_path, 2, 1, seed=5, scenes=("B", "C"), workers=2, sim_cfg=TINY_SIM, progress=False)
    assert digest(tmp_path) == digest(out)


def test_reader_reads_every_frame(tiny_dataset):
    reader = pytest.importorskip("jparking.data.reader")
    from jparking.config import DataConfig

    out, _ = tiny_dataset
    for split in ("train", "val"):
        samples, skips = reader.scan_split(out, split, DataConfig())
        assert skips == []
        n_frames = sum(len(list(t.glob("measurements/*.json"))) for t in (out / split).glob("*/*"))
        assert len(samples) == n_frames


def test_progress_tokens_of_generated_data(tiny_dataset):
    """item_number 3 on data the generator wrote: the progress item against the reference's
    rule computed here from the measurement files (distance driven, sign of the yaw change)."""
    from jparking.config import DataConfig
    from jparking.data.reader import scan_split

    out, _ = tiny_dataset
    samples, _ = scan_split(out, "train", DataConfig(item_number=3))
    for task in sorted((out / "train").glob("*/*")):
        poses = [json.loads(p.read_text()) for p in sorted((task / "measurements").glob("*.json"))]
        driven = np.concatenate([[0.0], np.cumsum([np.hypot(b["x"] - a["x"], b["y"] - a["y"])
                                                   for a, b in zip(poses[:-1], poses[1:])])])
        change = poses[-1]["yaw"] - poses[0]["yaw"]
        change = change + 360 if change <= -180 else change - 360 if change > 180 else change
        sign = 1.0 if change > 0 else -1.0
        last = len(poses) - 1
        for s in (s for s in samples if s.task_dir == str(task) and s.frame in (0, 17)):
            frames = [min(s.frame + 3 * (k + 1), last) for k in range(s.num_points)]
            want = [int((sign * (1 - driven[f] / driven[-1]) + 1) / 2 * 1199) for f in frames]
            assert s.tokens[3:1 + 3 * s.num_points:3].tolist() == want


def test_split_folder_names(tmp_path):
    generate_dataset(tmp_path, 1, 1, seed=5, scenes=("C",), workers=1, sim_cfg=TINY_SIM, progress=False,
                     split_dirs=("fit", "holdout"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit", "holdout"]
    assert len(list((tmp_path / "holdout").glob("scene_C/task_0000_*/measurements"))) == 1


def test_existing_data_is_not_overwritten_silently(tiny_dataset):
    out, _ = tiny_dataset
    with pytest.raises(FileExistsError, match="overwrite"):
        generate_dataset(out, 1, 0, seed=5, workers=1, sim_cfg=TINY_SIM, progress=False)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "jparking.sim.generate", *args], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("args,flag,words", [
    (["--tasks", "0"], "--tasks", ">= 1"),
    (["--tasks", "1", "--scenes", "A,X"], "--scenes", "unknown scene"),
    (["--tasks", "1", "--shard", "2/2"], "--shard", "0 <= I < N"),
    (["--tasks", "1", "--shard", "first"], "--shard", "expected I/N"),
    (["--tasks", "1", "--set", "sim.rig_files=[no_such_rig.json]"], "--config", "no_such_rig.json: camera config not found"),
    (["--tasks", "1", "--set", "sim.rig_move_m=-1"], "--config/--set", "rig_move_m"),
])
def test_cli_rejects_bad_arguments(tmp_path, args, flag, words):
    r = _cli("--out", str(tmp_path / "d"), *args)
    assert r.returncode == 2
    assert f"argument {flag}" in r.stderr and words in r.stderr, r.stderr


def test_cli_rejects_an_unwritable_directory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = _cli("--out", str(blocker / "data"), "--tasks", "1")
    assert r.returncode == 2
    assert "argument --out" in r.stderr and "cannot write" in r.stderr, r.stderr


def test_shards_write_the_bytes_of_one_run_and_the_check_finds_what_is_missing(tmp_path, capsys):
    """N machines, one shard each, write exactly the files one machine writes; the check names a
    missing task, a half-written one and an extra one; a rerun of a shard fills in what it lacks."""
    one, many = tmp_path / "one", tmp_path / "many"
    args = dict(train_tasks=3, val_tasks=2, seed=5, scenes=("B", "C"))
    generate_dataset(one, **args, workers=1, sim_cfg=TINY_SIM, progress=False)
    for i in range(3):
        generate_dataset(many, **args, workers=1, sim_cfg=TINY_SIM, progress=False, shard=(i, 3))
    assert digest(many) == digest(one)
    assert check_dataset(many, **args) == []
    assert main(["--out", str(many), "--tasks", "3", "--val-tasks", "2", "--seed", "5", "--scenes", "B,C",
                 "--check"]) == 0
    assert "complete: 5 tasks expected" in capsys.readouterr().out

    import shutil
    lost = next((many / "val" / "scene_C").glob("task_0001_*"))  # val task 1 is in shard (3 + 1) % 3 = 1
    shutil.rmtree(lost)
    half = many / "train" / "scene_B" / "task_0002_left.partial"
    half.mkdir()
    extra = many / "train" / "scene_B" / "task_0008_left"
    extra.mkdir()
    problems = check_dataset(many, **args)
    assert len(problems) == 3, problems
    assert any("val task 1 (scene C): missing" in p for p in problems)
    assert any(".partial" in p and "half-written" in p for p in problems)
    assert any("task_0008_left" in p and "no task of these arguments" in p for p in problems)
    assert main(["--out", str(many), "--tasks", "3", "--val-tasks", "2", "--seed", "5", "--scenes", "B,C",
                 "--check"]) == 1
    assert "INCOMPLETE" in capsys.readouterr().out
    half.rmdir()
    extra.rmdir()
    written = generate_dataset(many, **args, workers=1, sim_cfg=TINY_SIM, progress=False, shard=(1, 3))
    assert len(written) == 2  # the shard's kept task and the one written again
    assert digest(many) == digest(one)
    assert check_dataset(many, **args) == []
    # another seed's dataset is not this one
    assert all("another --seed" in p for p in check_dataset(many, 3, 2, 6, ("B", "C")))


def _outside_and_inside(box, pts_w):
    """(distance outside the box, depth inside it) of world points (N, 3): both near 0 on a face."""
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    d = pts_w[:, :2] - box.center
    local = np.stack([np.abs(c * d[:, 0] + s * d[:, 1]) - box.length / 2,
                      np.abs(-s * d[:, 0] + c * d[:, 1]) - box.width / 2,
                      np.abs(pts_w[:, 2] - (box.z0 + box.height / 2)) - box.height / 2], -1)
    return np.linalg.norm(np.maximum(local, 0), axis=-1), np.maximum(-local.max(-1), 0)


def test_depth_maps_put_each_feature_ray_on_what_it_sees(tiny_dataset):
    """The reader's depth of each camera feature cell, taken along the lift-splat's own ray (the
    sample's K and veh2cam, the frustum's pixels), lands on the ground or on a face of one of the
    lot's boxes (but on an object's outline), or a garage's ceiling; the cells without one look
    above the horizon."""
    from jparking.config import DataConfig
    from jparking.data.pipeline import DecodeSample
    from jparking.data.reader import scan_split

    out, _ = tiny_dataset
    cfg = DataConfig(image_size=(32, 64))
    samples, skips = scan_split(out, "train", cfg, depth_downsample=8)
    assert skips == [] and samples
    us, vs = geometry.feature_pixels(cfg.image_size, 8)
    uv1 = np.stack(np.broadcast_arrays(us[None, :], vs[:, None], 1.0), -1)  # (4, 8, 3)
    kinds = {"ground": 0, "box": 0, "sky": 0, "neither": 0}
    for s in samples[::9]:
        task = s.task_dir
        png = cv2.imread(f"{task}/depth_gt/{s.frame:04d}.png", cv2.IMREAD_UNCHANGED)
        assert png.shape == (4 * TINY_SIM.render_size[1], TINY_SIM.render_size[0]) and png.dtype == np.uint16
        depth = DecodeSample(cfg).map(s)["depth_gt"]
        assert depth.shape == (4, 4, 8) and depth.dtype == np.float32
        scene = Scene.from_dict(json.loads(open(f"{task}/scene.json").read())["scene"])
        pose = json.loads(open(f"{task}/measurements/{s.frame:04d}.json").read())
        ego = geometry.pose_dict_to_matrix(pose)
        for c in range(4):
            cam2veh = np.linalg.inv(s.extrinsics[c])
            rays = uv1 @ np.linalg.inv(s.intrinsics[c]).T  # optical, z = 1
            pts_ego = (rays * depth[c][..., None]) @ cam2veh[:3, :3].T + cam2veh[:3, 3]
            pts_w = pts_ego.reshape(-1, 3) @ ego[:3, :3].T + ego[:3, 3]
            seen = depth[c].ravel() > 0
            # a ray through an input pixel and its nearest native pixel differ by up to half a
            # native pixel (0.5° here): 2 cm per metre of range, more on a face seen edge-on
            tol = 0.05 + 0.02 * depth[c].ravel()
            on_ground = np.abs(pts_w[:, 2]) < tol  # or on a garage's ceiling
            if scene.kind == "underground":
                on_ground |= np.abs(pts_w[:, 2] - scene.ceiling_height) < tol
            on_box = np.zeros_like(seen)
            for box in scene.obstacles:
                outside, inside = _outside_and_inside(box, pts_w)
                on_box |= (outside < 2 * tol) & (inside < 2 * tol)
            kinds["neither"] += int((seen & ~on_ground & ~on_box).sum())
            dirs = (rays @ cam2veh[:3, :3].T).reshape(-1, 3)
            elevation = np.degrees(np.arcsin(dirs[:, 2] / np.linalg.norm(dirs, axis=-1)))
            assert (elevation[~seen] > -1.0).all(), (task, s.frame, c)  # the sky, to within a pixel
            kinds["ground"] += int((seen & on_ground).sum())
            kinds["box"] += int((seen & on_box & ~on_ground).sum())
            kinds["sky"] += int((~seen).sum())
    assert min(kinds["ground"], kinds["box"], kinds["sky"]) > 20, kinds
    # a cell on an object's outline may take the depth of the pixel beside its ray
    assert kinds["neither"] <= 0.02 * (kinds["ground"] + kinds["box"]), kinds


@pytest.mark.parametrize("case", ["no_folder", "wrong_size"])
def test_bad_depth_maps_are_named(tiny_dataset, tmp_path, case):
    from jparking.config import DataConfig
    from jparking.data.reader import DatasetError, scan_split

    out, _ = tiny_dataset
    shutil.copytree(out / "train", tmp_path / "train")
    task = sorted((tmp_path / "train").glob("*/*"))[0]
    if case == "no_folder":
        shutil.rmtree(task / "depth_gt")
        reason = "no depth_gt/ folder, which train.depth_weight needs"
    else:
        cv2.imwrite(str(task / "depth_gt" / "0002.png"), np.zeros((54, 96), np.uint16))
        reason = "depth_gt/0002.png is 96×54, four stacked cameras of the camera config says 96×216"
    samples, skips = scan_split(tmp_path, "train", DataConfig(), depth_downsample=8)
    assert [(k.task, k.frame) for k in skips] == [(str(task), None)] and reason in skips[0].reason, skips
    with pytest.raises(DatasetError, match=re.escape(reason)):
        scan_split(tmp_path, "train", DataConfig(on_bad_sample="error"), depth_downsample=8)
