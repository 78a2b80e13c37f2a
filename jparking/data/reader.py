"""Reader of the reference's on-disk dataset layout (docs/design.md §2).

```
<data_dir>/<split>/<scene>/<task>/
    camera_config_right_hand.json
    rgb_front/0000.png rgb_left/0000.png rgb_right/0000.png rgb_rear/0000.png ...
    measurements/0000.json      {"x","y","z","roll","yaw","pitch"}: the ego's world pose (degrees)
    bev_gt/0000.png, grid.json  (jparking's simulator only) the frame's true bird's-eye map
    depth_gt/0000.png           (jparking's simulator only) the frame's true depth per pixel
```

`scan_split` turns every (task, frame) into a `Sample` with its ground-truth waypoints in the
ego frame of that frame, its token sequence and its target point. Nothing is decoded here except
the PNG headers; images are decoded by the input pipeline's workers.

Bad input never gives a silent wrong sample: a whole task is skipped (with `on_bad_sample="skip"`)
or the scan stops (`"error"`) when its camera config is missing or invalid, a measurement is
missing, truncated or lacks pose fields, the frame numbering has a gap, or a PNG is missing or
not a readable PNG of the configured size; a single frame is skipped when its trajectory leaves
±xy_max. Every skip is returned as a `Skip` naming the task, the frame and the reason.

The progress item (item_number 3) is computed as the reference's loader does: from the distance
driven, its sign from the task's yaw change (last minus first frame, degrees; positive "right",
"left" negated), whatever the folder is called. The reference's loader refuses a task whose yaw
change is not strictly inside 60°–120°; this reader reads it, and `reference_refusals` names
such tasks (`jparking.data.inspect` prints them).

With a `bev_grid` (the model's BEV grid, for `model.bev_seg_head`), every sample also points at
its frame's bev_gt/NNNN.png; a task without bev_gt/, with a grid.json of another grid, or with a
map missing or of the wrong size is a task-level defect like the others. Likewise with
`depth_downsample` (the model's `bev_down_sample`, for `train.depth_weight`): every sample
points at its frame's depth_gt/NNNN.png and carries `depth_gt_index`, the pixels of that map
(flat indices, (4, h, w)) whose rays are the lift-splat frustum's: feature cell (i, j) of camera c
looks along K_c⁻¹·(u_j, v_i, 1) in the network's input image (`geometry.feature_pixels`), which
is the native pixel K_native·K_c⁻¹·(u_j, v_i, 1), rounded to the nearest.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import struct
from pathlib import Path

import numpy as np

from jparking import geometry, tokens
from jparking.config import DataConfig
from jparking.errors import UserError
from jparking.sim.bev_map import BevGrid

log = logging.getLogger(__name__)

POSE_KEYS = ("x", "y", "z", "roll", "yaw", "pitch")
_FRAME_RE = re.compile(r"^(\d{4})\.json$")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class DatasetError(UserError):
    """The dataset on disk cannot be read as the reference layout."""


@dataclasses.dataclass(frozen=True)
class Sample:
    """One training sample: frame `frame` of task `task_dir` (paths are strings for pickling)."""

    task_dir: str
    frame: int
    image_paths: tuple[str, str, str, str]  # front, left, right, rear
    points: np.ndarray  # (P, 2) float32 ego-frame waypoints, padded by repeating the last
    num_points: int  # valid waypoints (<= P)
    tokens: np.ndarray  # (item_number·P + 3,) int32
    target: np.ndarray  # (2,) float32 target (last frame) in this frame's ego frame
    intrinsics: np.ndarray  # (4, 3, 3) float32, rescaled to DataConfig.image_size
    extrinsics: np.ndarray  # (4, 4, 4) float32 veh2cam
    index: int = -1  # position in the split (scene, task, frame order)
    target_yaw: float = 0.0  # heading (rad) of the parked pose (last frame) in this frame's ego frame
    yaw_change_deg: float = 0.0  # the task's yaw change as the reference computes it (tokens.task_yaw_change)
    bev_gt_path: str = ""  # bev_gt/NNNN.png of this frame when read with a BEV grid, else ""
    depth_gt_path: str = ""  # depth_gt/NNNN.png of this frame when read with depth_downsample, else ""
    depth_gt_index: np.ndarray | None = None  # (4, h, w) int64 flat pixels of that map (module doc)
    progress: np.ndarray | None = None  # (P,) float32 signed progress of the waypoints (item_number 3)

    @property
    def name(self) -> str:
        return f"{self.task_dir}#{self.frame:04d}"


@dataclasses.dataclass(frozen=True)
class Skip:
    task: str
    frame: int | None  # None: the whole task
    reason: str

    def __str__(self) -> str:
        where = self.task if self.frame is None else f"{self.task} frame {self.frame:04d}"
        return f"{where}: {self.reason}"


def list_tasks(data_dir: str | Path, split: str) -> list[Path]:
    """Task folders of a split, sorted by scene then task name."""
    root = Path(data_dir) / split
    if not root.is_dir():
        raise DatasetError(f"{root}: no '{split}' split folder (expected <data_dir>/{split}/<scene>/<task>)")
    tasks = [t for scene in sorted(p for p in root.iterdir() if p.is_dir())
             for t in sorted(p for p in scene.iterdir() if p.is_dir())]
    return tasks


def scan_split(data_dir: str | Path, split: str, cfg: DataConfig, bev_grid: BevGrid | None = None,
               depth_downsample: int = 0) -> tuple[list[Sample], list[Skip]]:
    """Every sample of a split, ordered by scene, task and frame, and the skips with reasons.
    With `bev_grid`, each sample also carries its frame's bev_gt map path (checked); with
    `depth_downsample` > 0 its depth_gt map path and pixels (module doc)."""
    samples: list[Sample] = []
    skips: list[Skip] = []
    tasks = list_tasks(data_dir, split)
    if not tasks:
        raise DatasetError(f"{Path(data_dir) / split}: no task folders")
    for task in tasks:
        try:
            got, frame_skips = read_task(task, cfg, bev_grid, depth_downsample)
        except DatasetError as e:
            if cfg.on_bad_sample == "error":
                raise
            skip = Skip(str(task), None, str(e).removeprefix(f"{task}: "))
            log.warning("skipping %s", skip)
            skips.append(skip)
            continue
        for s in frame_skips:
            if cfg.on_bad_sample == "error":
                raise DatasetError(str(s))
            log.warning("skipping %s", s)
        samples.extend(got)
        skips.extend(frame_skips)
    samples = [dataclasses.replace(s, index=i) for i, s in enumerate(samples)]
    refused = reference_refusals(samples)
    if refused:
        log.info("%s: %d of %d task(s) have a yaw change the reference's loader refuses (outside %g-%g deg): %s",
                 Path(data_dir) / split, len(refused), len(tasks), *tokens.REFERENCE_YAW_CHANGE_DEG,
                 ", ".join(f"{t} ({c:+.1f} deg)" for t, c in refused[:10]) + (" ..." if len(refused) > 10 else ""))
    return samples, skips


def reference_refusals(samples: list[Sample]) -> list[tuple[str, float]]:
    """(task folder, yaw change in degrees) of every task among `samples` that the reference's
    loader would refuse (`tokens.reference_reads`), in order."""
    seen: dict[str, float] = {}
    for s in samples:
        seen.setdefault(s.task_dir, s.yaw_change_deg)
    return [(t, c) for t, c in seen.items() if not tokens.reference_reads(c)]


def read_task(task: Path, cfg: DataConfig, bev_grid: BevGrid | None = None,
              depth_downsample: int = 0) -> tuple[list[Sample], list[Skip]]:
    """All samples of one task folder; raises DatasetError for a task-level defect."""
    cam_file = task / "camera_config_right_hand.json"
    if not cam_file.is_file():
        raise DatasetError(f"{task}: missing camera_config_right_hand.json")
    try:
        cam_cfg = geometry.load_camera_config(cam_file)
    except (ValueError, FileNotFoundError) as e:
        raise DatasetError(f"{task}: {e}") from None
    poses, yaw_deg = _read_poses(task)
    n = len(poses)
    native = [(cam_cfg[c]["intrinsics"]["height"], cam_cfg[c]["intrinsics"]["width"]) for c in geometry.CAMERAS]
    image_paths = []
    for f in range(n):
        paths = tuple(str(task / folder / f"{f:04d}.png") for folder in geometry.CAMERA_FOLDERS)
        for p, size in zip(paths, native):
            _check_png(Path(p), size)
        image_paths.append(paths)
    bev_paths = _bev_gt_paths(task, n, bev_grid) if bev_grid is not None else [""] * n
    depth_paths, depth_index = (_depth_gt(task, n, cam_cfg, cfg.image_size, depth_downsample)
                                if depth_downsample > 0 else ([""] * n, None))
    intrinsics, extrinsics, _ = geometry.camera_matrices(cam_cfg, cfg.image_size)
    intrinsics = intrinsics.astype(np.float32)
    extrinsics = extrinsics.astype(np.float32)

    # The progress sign comes from the trajectory (as the reference's loader), not the folder name.
    change = tokens.task_yaw_change(yaw_deg[0], yaw_deg[-1])
    if cfg.item_number == 3:
        try:
            all_prog = tokens.progress(poses[:, :2, 3], np.arange(n), change)
        except ValueError as e:
            raise DatasetError(f"{task}: {e}") from None
    last = n - 1
    samples, skips = [], []
    for j in range(0, n, cfg.frame_step):
        frames = np.minimum(j + cfg.traj_downsample_stride * (1 + np.arange(cfg.num_points)), last)
        reach = np.nonzero(frames == last)[0]
        num_valid = int(reach[0]) + 1 if reach.size else cfg.num_points
        frames = frames[:num_valid]
        ego = poses[j]
        xy = geometry.world_to_ego(ego, poses[frames][:, :3, 3])[:, :2]
        target = geometry.world_to_ego(ego, poses[last][:3, 3])[:2]
        if np.any(np.abs(xy) > cfg.xy_max) or np.any(np.abs(target) > cfg.xy_max):
            worst = float(max(np.abs(xy).max(), np.abs(target).max()))
            skips.append(Skip(str(task), j, f"trajectory reaches {worst:.2f} m, beyond xy_max ±{cfg.xy_max} m"))
            continue
        points = np.empty((cfg.num_points, 2), np.float32)
        points[:num_valid] = xy
        points[num_valid:] = xy[-1]
        prog = all_prog[frames] if cfg.item_number == 3 else None
        seq = tokens.make_sequence(points, num_valid, token_nums=cfg.token_nums, xy_max=cfg.xy_max,
                                   item_number=cfg.item_number, progress_values=prog)
        if prog is not None:  # kept beside the tokens, padded like the points
            prog = np.concatenate([prog, np.repeat(prog[-1:], cfg.num_points - num_valid)]).astype(np.float32)
        rel = np.linalg.inv(ego)[:3, :3] @ poses[last][:3, :3]
        samples.append(Sample(str(task), j, image_paths[j], points, num_valid, seq,
                              target.astype(np.float32), intrinsics, extrinsics,
                              target_yaw=float(np.arctan2(rel[1, 0], rel[0, 0])), yaw_change_deg=change,
                              bev_gt_path=bev_paths[j], depth_gt_path=depth_paths[j],
                              depth_gt_index=depth_index, progress=prog))
    return samples, skips


def _read_poses(task: Path) -> tuple[np.ndarray, np.ndarray]:
    """World poses (F, 4, 4) of measurements/0000.json ... and their yaw (F,) in degrees as
    stored; checks numbering and fields."""
    mdir = task / "measurements"
    if not mdir.is_dir():
        raise DatasetError(f"{task}: missing measurements/ folder")
    names = sorted(p.name for p in mdir.iterdir() if p.suffix == ".json")
    frames = []
    for name in names:
        m = _FRAME_RE.match(name)
        if not m:
            raise DatasetError(f"{task}: measurements/{name} is not a 4-digit frame name")
        frames.append(int(m.group(1)))
    if not frames:
        raise DatasetError(f"{task}: measurements/ holds no frames")
    expected = list(range(len(frames)))
    if frames != expected:
        missing = sorted(set(range(max(frames) + 1)) - set(frames))
        raise DatasetError(f"{task}: gap in frame numbering, missing measurements/"
                           f"{', '.join(f'{f:04d}.json' for f in missing[:5])}")
    poses = np.empty((len(frames), 4, 4))
    yaw_deg = np.empty(len(frames))
    for f in frames:
        path = mdir / f"{f:04d}.json"
        try:
            rec = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{task}: measurements/{f:04d}.json is not valid JSON ({e})") from None
        if not isinstance(rec, dict):
            raise DatasetError(f"{task}: measurements/{f:04d}.json is not a JSON object")
        missing = [k for k in POSE_KEYS if k not in rec]
        if missing:
            raise DatasetError(f"{task}: measurements/{f:04d}.json lacks pose field(s) {missing}")
        try:
            pose = {k: float(rec[k]) for k in POSE_KEYS}
        except (TypeError, ValueError):
            raise DatasetError(f"{task}: measurements/{f:04d}.json has a non-numeric pose field") from None
        # JSON's NaN and Infinity parse as floats and would reach the tokens and the loss
        bad = [k for k, v in pose.items() if not math.isfinite(v)]
        if bad:
            raise DatasetError(f"{task}: measurements/{f:04d}.json has non-finite pose field(s) "
                               + ", ".join(f"{k} = {pose[k]}" for k in bad))
        poses[f] = geometry.pose_dict_to_matrix(pose)
        yaw_deg[f] = pose["yaw"]
    return poses, yaw_deg


def _bev_gt_paths(task: Path, n: int, grid: BevGrid) -> list[str]:
    """bev_gt/0000.png ... of the n frames, checked against `grid` (grid.json and PNG sizes)."""
    bdir = task / "bev_gt"
    if not bdir.is_dir():
        raise DatasetError(f"{task}: no bev_gt/ folder, which model.bev_seg_head needs (the simulator "
                           "writes it with sim.write_bev_gt: true)")
    try:
        got = json.loads((bdir / "grid.json").read_text())
        got = BevGrid(tuple(map(float, got["x_bound"])), tuple(map(float, got["y_bound"])))
    except FileNotFoundError:
        raise DatasetError(f"{task}: missing bev_gt/grid.json") from None
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{task}: bev_gt/grid.json is not a grid ({type(e).__name__}: {e})") from None
    if not (np.allclose(got.x_bound, grid.x_bound) and np.allclose(got.y_bound, grid.y_bound)):
        raise DatasetError(f"{task}: bev_gt/grid.json has x_bound {list(got.x_bound)}, y_bound "
                           f"{list(got.y_bound)}; model.bev_x_bound/bev_y_bound are {list(grid.x_bound)}, "
                           f"{list(grid.y_bound)} (write the data on the model's grid)")
    paths = [bdir / f"{f:04d}.png" for f in range(n)]
    for p in paths:
        _check_png(p, grid.shape, "the BEV grid")
    return [str(p) for p in paths]


def _depth_gt(task: Path, n: int, cam_cfg: dict, image_hw: tuple[int, int],
              downsample: int) -> tuple[list[str], np.ndarray]:
    """depth_gt/0000.png ... of the n frames (checked: the four cameras' native size, stacked) and
    the (4, h, w) flat pixels of a map that the feature cells look along (module doc)."""
    ddir = task / "depth_gt"
    if not ddir.is_dir():
        raise DatasetError(f"{task}: no depth_gt/ folder, which train.depth_weight needs (the simulator "
                           "writes it with sim.write_depth_gt: true)")
    sizes = {(cam_cfg[c]["intrinsics"]["height"], cam_cfg[c]["intrinsics"]["width"]) for c in geometry.CAMERAS}
    if len(sizes) != 1:
        raise DatasetError(f"{task}: depth_gt needs the four cameras at one size; camera_config_right_hand.json "
                           f"has {sorted(sizes)}")
    (hn, wn), = sizes
    k_native, _, _ = geometry.camera_matrices(cam_cfg)
    k_input, _, _ = geometry.camera_matrices(cam_cfg, image_hw)
    us, vs = geometry.feature_pixels(image_hw, downsample)
    uv1 = np.stack(np.broadcast_arrays(us[None, :], vs[:, None], 1.0), -1)  # (h, w, 3)
    pix = np.einsum("cij,hwj->chwi", k_native @ np.linalg.inv(k_input), uv1)
    col = np.clip(np.round(pix[..., 0] / pix[..., 2]), 0, wn - 1).astype(np.int64)
    row = np.clip(np.round(pix[..., 1] / pix[..., 2]), 0, hn - 1).astype(np.int64)
    index = (np.arange(4)[:, None, None] * hn + row) * wn + col
    paths = [ddir / f"{f:04d}.png" for f in range(n)]
    for p in paths:
        _check_png(p, (4 * hn, wn), "four stacked cameras of the camera config")
    return [str(p) for p in paths], index


def _check_png(path: Path, size_hw: tuple[int, int], expected_by: str = "the camera config") -> None:
    """A cheap check that `path` is a PNG of the expected size (reads only its header)."""
    rel = "/".join(path.parts[-2:])
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except FileNotFoundError:
        raise DatasetError(f"{path.parent.parent}: missing image {rel}") from None
    except OSError as e:
        raise DatasetError(f"{path.parent.parent}: unreadable image {rel} ({e.strerror})") from None
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise DatasetError(f"{path.parent.parent}: {rel} is not a readable PNG")
    w, h = struct.unpack(">II", head[16:24])
    if (h, w) != tuple(size_hw):
        raise DatasetError(f"{path.parent.parent}: {rel} is {w}×{h}, {expected_by} says "
                           f"{size_hw[1]}×{size_hw[0]}")
