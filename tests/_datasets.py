"""A tiny dataset in the reference layout, written by the tests themselves."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from jparking import geometry

CAM_W, CAM_H = 48, 27


def digest(root: Path) -> dict[str, str]:
    """SHA-256 of every file under `root`, by its path relative to `root`."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def write_task(root: Path, split: str, scene: str, task: str, poses_deg: np.ndarray,
               seed: int = 0, bev_bounds: tuple | None = None, depth: bool = False) -> Path:
    """Write one task: poses (F, 6) as x, y, z, roll, yaw, pitch (degrees), random tiny PNGs;
    with `bev_bounds` ((x_min, x_max, res), (y_min, y_max, res)) also bev_gt/ maps of random
    labels 0-2 on that grid and its grid.json, as the simulator writes them; with `depth`
    depth_gt/ maps of random depths (0-15 m, the four cameras stacked)."""
    tdir = root / split / scene / task
    rng = np.random.default_rng(seed)
    cam = {name: {"extrinsics": dict(geometry.REFERENCE_CAMERA_CONFIG[name]["extrinsics"]),
                  "intrinsics": {"width": CAM_W, "height": CAM_H, "fov": 127}}
           for name in geometry.CAMERAS}
    tdir.mkdir(parents=True)
    (tdir / "camera_config_right_hand.json").write_text(json.dumps(cam))
    for folder in (*geometry.CAMERA_FOLDERS, "measurements", "parking_goal"):
        (tdir / folder).mkdir()
    if bev_bounds is not None:
        (tdir / "bev_gt").mkdir()
        (tdir / "bev_gt" / "grid.json").write_text(json.dumps({"x_bound": list(bev_bounds[0]),
                                                               "y_bound": list(bev_bounds[1])}))
        shape = [int(round((hi - lo) / res)) for lo, hi, res in bev_bounds]
    if depth:
        (tdir / "depth_gt").mkdir()
    for f, p in enumerate(poses_deg):
        if depth:
            cv2.imwrite(str(tdir / "depth_gt" / f"{f:04d}.png"),
                        rng.integers(0, 15000, (4 * CAM_H, CAM_W), dtype=np.uint16))
        if bev_bounds is not None:
            cv2.imwrite(str(tdir / "bev_gt" / f"{f:04d}.png"), rng.integers(0, 3, shape, dtype=np.uint8))
        rec = dict(zip(("x", "y", "z", "roll", "yaw", "pitch"), map(float, p)))
        (tdir / "measurements" / f"{f:04d}.json").write_text(json.dumps(rec))
        for folder in geometry.CAMERA_FOLDERS:
            img = rng.integers(0, 256, (CAM_H, CAM_W, 3), dtype=np.uint8)
            cv2.imwrite(str(tdir / folder / f"{f:04d}.png"), img)
    last = poses_deg[-1]
    (tdir / "parking_goal" / "0001.json").write_text(
        json.dumps({"x": float(last[0]), "y": float(last[1]), "z": float(last[2]), "yaw": float(last[4])}))
    return tdir


def arc_poses(n: int, x0: float, y0: float, yaw0_deg: float, turn_deg: float, step: float = 0.1) -> np.ndarray:
    """A reversing arc of n frames, `step` metres apart, turning `turn_deg` in total."""
    yaw = np.deg2rad(yaw0_deg) + np.linspace(0.0, np.deg2rad(turn_deg), n)
    x = x0 - np.cumsum(np.cos(yaw)) * step
    y = y0 - np.cumsum(np.sin(yaw)) * step
    poses = np.zeros((n, 6))
    poses[:, 0], poses[:, 1], poses[:, 4] = x, y, np.rad2deg(yaw)
    poses[:, 2] = 0.02 * np.arange(n) / n  # small z and pitch/roll so the 3-D transform matters
    poses[:, 3] = 0.5
    poses[:, 5] = -0.3
    return poses


def write_small_dataset(tmp_path: Path, bev_bounds: tuple | None = None, depth: bool = False) -> Path:
    """Four tasks (three train, one val); `bev_bounds`: with bev_gt/ maps on that grid; `depth`:
    with depth_gt/ maps."""
    b, d = bev_bounds, depth
    write_task(tmp_path, "train", "scene0", "task0_right", arc_poses(20, 1.0, 2.0, 10.0, -60.0), 1, b, d)
    write_task(tmp_path, "train", "scene0", "task1_left", arc_poses(15, -3.0, 0.5, 90.0, 70.0), 2, b, d)
    write_task(tmp_path, "train", "scene1", "task0_left", arc_poses(12, 5.0, -1.0, -30.0, 55.0), 3, b, d)
    write_task(tmp_path, "val", "scene9", "task0_right", arc_poses(10, 0.0, 0.0, 0.0, -50.0), 4, b, d)
    return tmp_path
