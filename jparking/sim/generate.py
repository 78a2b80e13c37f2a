"""Write a simulated dataset in the reference's layout (docs/design.md §2).

    python -m jparking.sim.generate --out DIR --tasks N --val-tasks M --seed S [--scenes A,B,C] [--workers K]
                                    [--config CONFIG.yaml] [--set sim.KEY=VALUE] [--shard I/N] [--check]

gives
```
DIR/train/scene_<A|B|C>/task_<NNNN>_<left|right>/      DIR/val/...
    camera_config_right_hand.json
    rgb_front/0000.png rgb_left/0000.png rgb_right/0000.png rgb_rear/0000.png ...
    measurements/0000.json     {"x", "y", "z", "roll", "yaw", "pitch"}: world pose, degrees
    parking_goal/0001.json     {"x", "y", "z", "yaw"}: the parked pose
    scene.json                 {"scene": Scene.to_dict(), "start": [x, y, yaw], ...}
    bev_gt/0000.png ...        the frame's true bird's-eye map: 0 free, 1 occupied, 2 target slot
    bev_gt/grid.json           its grid (the model's BEV grid) and labels (jparking's: bev_map.py)
    depth_gt/0000.png ...      the frame's true depth per pixel: uint16 millimetres along each
                               camera's optical axis (0: sky), the four cameras stacked top to
                               bottom (front, left, right, rear) at the render size
    depth_gt/info.json         that layout
```
One task is one reverse-in maneuver of the expert in its own procedurally generated lot: a
random start in the aisle, the expert's path, frames every `expert_speed / record_hz` metres of
it (the car driving at `expert_speed` and recorded at `record_hz`), the last frame being the
parked pose. Only tasks whose yaw change lies strictly inside `sim.yaw_change_deg` are kept:
by default 60°–120°, the tasks the reference's loader reads (its data toolkit keeps 50°–135°,
but its loader raises on a task outside 60°–120°). The yaw change and the folder suffix follow
the reference (`tokens.task_yaw_change`, `tokens.task_direction`): the last frame's stored yaw
minus the first's, in degrees, wrapped once; task folders end in `_right` when it is positive,
`_left` otherwise.

Recovery tasks (`sim.recovery_fraction` of the tasks, none by default): the expert starts
part-way along such a maneuver, displaced sideways and turned a little, and plans back into the
slot (no yaw-change filter then: the reference's loader refuses those outside 60°–120°, which
`jparking.data.inspect` names), so a learned planner sees how to correct drift.

Determinism: task i of a split draws everything from (seed, split, i), so the bytes written do
not depend on the number of workers or their scheduling, nor on how the tasks are split over
machines (`--shard I/N`; `--check` tells whether a dataset is complete). Scene seeds of
different splits are disjoint by construction (`scene_seed`), whatever the seeds. Each task's
rig is the configured one, or drawn per task with rig randomisation (`jparking.sim.rig`).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from jparking import geometry, tokens
from jparking.geometry import wrap_angle
from jparking.config import ModelConfig, SimConfig
from jparking.errors import UserError
from jparking.sim import expert, rig
from jparking.sim.bev_map import LABELS, BevGrid, bev_ground_truth
from jparking.sim.renderer import Renderer
from jparking.sim.scene import SCENE_TYPES, generate_scene

SPLITS = {"train": 0, "val": 1, "test": 2}  # scene seeds of split k are ≡ k (mod 4)
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # zlib level 1: encoding is most of the writing time


def scene_seed(seed: int, split: str, index: int, attempt: int = 0) -> int:
    """The lot seed of task `index` of `split`; different splits never share one."""
    h = int(np.random.SeedSequence([int(seed), SPLITS[split], int(index), int(attempt)]).generate_state(1)[0])
    return (h >> 2) * 4 + SPLITS[split]


@dataclass(frozen=True)
class TaskSpec:
    split: str
    index: int
    scene_type: str
    seed: int
    out_dir: str
    folder: str = ""  # the split's folder under out_dir ("" = the split's name)


def camera_config_for(sim_cfg: SimConfig) -> dict:
    """The configured rig of `sim_cfg` at the render size (what the PNGs of a task are when
    the rig is not randomised)."""
    return rig.at_render_size(geometry.load_camera_config(sim_cfg.camera_config or None), sim_cfg.render_size)


def _frames(man, step: float) -> np.ndarray:
    """Poses every `step` metres of a maneuver, aligned so that the last one is the parked pose."""
    n = int(math.floor(man.length / step + 1e-9)) + 1
    return man.poses(man.length - step * np.arange(n - 1, -1, -1))


def _stored_yaw(pose) -> float:
    """The yaw a measurements/*.json file holds for a frame (degrees)."""
    return float(math.degrees(pose[2]))


def stored_yaw_change(frames: np.ndarray) -> float:
    """A task's yaw change (degrees) as the reference's loader computes it from the files written."""
    return tokens.task_yaw_change(_stored_yaw(frames[0]), _stored_yaw(frames[-1]))


def is_recovery_task(spec: TaskSpec, sim_cfg: SimConfig) -> bool:
    """Whether task `spec` is a recovery task (drawn from (seed, split, index) alone)."""
    if sim_cfg.recovery_fraction <= 0:
        return False
    u = np.random.default_rng([scene_seed(spec.seed, spec.split, spec.index), 13]).random()
    return bool(u < sim_cfg.recovery_fraction)


def recovery_maneuver(scene, frames: np.ndarray, sim_cfg: SimConfig, rng: np.random.Generator,
                      tries: int = 20):
    """(start, maneuver) of a recovery task: a pose 30–85% of the way along `frames` (an expert
    maneuver), moved sideways by up to `recovery_offset_m` and turned by up to
    `recovery_yaw_deg`, from which the expert finds a new collision-free maneuver of at least
    1.5 m; None when no try gives one."""
    for _ in range(tries):
        x, y, yaw = frames[int(rng.uniform(0.3, 0.85) * (len(frames) - 1))]
        off = rng.uniform(-1.0, 1.0) * sim_cfg.recovery_offset_m
        turn = math.radians(rng.uniform(-1.0, 1.0) * sim_cfg.recovery_yaw_deg)
        start = np.array([x - math.sin(yaw) * off, y + math.cos(yaw) * off, float(wrap_angle(yaw + turn))])
        man = expert_maneuver(scene, start, sim_cfg, rng)
        if man is not None and man.length >= 1.5:
            return start, man
    return None


def expert_maneuver(scene, start, sim_cfg: SimConfig, rng: np.random.Generator):
    """The generator's expert maneuver from `start` (or None): planned for the closed-loop
    oracle's car (`expert.expert_sim_config`) with `sim.expert_steer_reserve`, else for the car
    itself; with `rng`'s human-like draw unless `sim.expert_variation` is false."""
    car = expert.expert_sim_config(sim_cfg) if sim_cfg.expert_steer_reserve else sim_cfg
    return expert.plan_maneuver(scene, start, car, rng=rng if sim_cfg.expert_variation else None)


def plan_task(spec: TaskSpec, sim_cfg: SimConfig, max_starts: int = 30, max_scenes: int = 20):
    """(scene, start, maneuver, frames (F, 3), recovery) of a task, retrying starts, then lots.
    A recovery task (`is_recovery_task`) starts from a displaced pose along the maneuver found;
    `recovery` is False when it is not one or no displaced start could be planned (the
    maneuver found is kept then)."""
    step = sim_cfg.expert_speed / sim_cfg.record_hz
    for attempt in range(max_scenes):
        sseed = scene_seed(spec.seed, spec.split, spec.index, attempt)
        scene = generate_scene(sseed, spec.scene_type, sim_cfg)
        rng = np.random.default_rng([sseed, 7])
        for _ in range(max_starts):
            try:
                start = expert.sample_start(scene, rng, sim_cfg)
            except RuntimeError:
                break
            man = expert_maneuver(scene, start, sim_cfg, rng)
            if man is None:
                continue
            frames = _frames(man, step)
            lo, hi = sim_cfg.yaw_change_deg
            if lo < abs(stored_yaw_change(frames)) < hi and len(frames) >= 2:
                rec = None
                if is_recovery_task(spec, sim_cfg):
                    rec = recovery_maneuver(scene, frames, sim_cfg, np.random.default_rng([sseed, 17]))
                    if rec is not None:
                        start, man = rec
                        frames = _frames(man, step)
                return scene, start, man, frames, rec is not None
    raise RuntimeError(f"{spec.split} task {spec.index}: no valid maneuver after {max_scenes} lots")


def write_task(spec: TaskSpec, sim_cfg: SimConfig, bev_grid: BevGrid | None = None) -> str:
    """Render and write one task (its bev_gt maps on `bev_grid`) with its rig
    (`rig.task_rig`); returns its folder."""
    scene, start, man, frames, recovery = plan_task(spec, sim_cfg)
    folder = Path(spec.out_dir) / (spec.folder or spec.split) / f"scene_{spec.scene_type}"
    info = {"split": spec.split, "index": spec.index, "seed": spec.seed, "recovery": recovery}
    cam_cfg = rig.task_rig(sim_cfg, scene_seed(spec.seed, spec.split, spec.index))
    return str(write_task_folder(folder, f"task_{spec.index:04d}", scene, start, man, frames, sim_cfg, info,
                                 bev_grid, cam_cfg))


def task_side(frames: np.ndarray) -> str:
    """The folder suffix of a task whose poses are `frames` (F, 3), named as the reference's
    toolkit names them (from the stored yaw change: positive is "right")."""
    return tokens.task_direction(stored_yaw_change(frames))


def write_task_folder(folder: Path, stem: str, scene, start, man, frames: np.ndarray, sim_cfg: SimConfig,
                      info: dict, bev_grid: BevGrid | None = None, cam_cfg: dict | None = None) -> Path:
    """Render the maneuver `man` (its poses `frames` (F, 3), the last one parked) in `scene` and
    write it as task `<folder>/<stem>_<side>` of the reference layout, with `info` added to its
    scene.json. Written to a temporary folder first, so a task folder is always complete. The
    bev_gt maps (when `sim_cfg.write_bev_gt`) are on `bev_grid` (default: ModelConfig's). The
    frames are rendered with `cam_cfg` (a rig at its render size; default: the configured
    rig, `camera_config_for`), which the task's camera_config_right_hand.json holds."""
    final = Path(folder) / f"{stem}_{task_side(frames)}"
    tmp = final.with_name(final.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    for folder in (*geometry.CAMERA_FOLDERS, "measurements", "parking_goal"):
        (tmp / folder).mkdir(parents=True)
    cam_cfg = cam_cfg or camera_config_for(sim_cfg)
    _write_json(tmp / "camera_config_right_hand.json", cam_cfg)
    size = (cam_cfg["CAM_FRONT"]["intrinsics"]["width"], cam_cfg["CAM_FRONT"]["intrinsics"]["height"])
    renderer = Renderer(scene, cam_cfg, render_size=size)
    if sim_cfg.write_bev_gt:
        bev_grid = bev_grid or BevGrid.from_model(ModelConfig())
        (tmp / "bev_gt").mkdir()
        _write_json(tmp / "bev_gt" / "grid.json", {**bev_grid.to_dict(), "labels": LABELS})
    if sim_cfg.write_depth_gt:
        (tmp / "depth_gt").mkdir()
        _write_json(tmp / "depth_gt" / "info.json", DEPTH_INFO)
    for f, pose in enumerate(frames):
        imgs = renderer.render(pose)
        for folder, img in zip(geometry.CAMERA_FOLDERS, imgs):
            ok = cv2.imwrite(str(tmp / folder / f"{f:04d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), PNG_PARAMS)
            if not ok:
                raise OSError(f"cannot write {tmp / folder / f'{f:04d}.png'}")
        _write_json(tmp / "measurements" / f"{f:04d}.json",
                    {"x": float(pose[0]), "y": float(pose[1]), "z": 0.0, "roll": 0.0,
                     "yaw": _stored_yaw(pose), "pitch": 0.0})
        if sim_cfg.write_bev_gt:
            _write_png(tmp / "bev_gt" / f"{f:04d}.png", bev_ground_truth(scene, pose, bev_grid))
        if sim_cfg.write_depth_gt:
            _write_png(tmp / "depth_gt" / f"{f:04d}.png", depth_png(renderer.depth(pose)))
    goal = frames[-1]
    _write_json(tmp / "parking_goal" / "0001.json",
                {"x": float(goal[0]), "y": float(goal[1]), "z": 0.0, "yaw": float(math.degrees(goal[2]))})
    _write_json(tmp / "scene.json", {
        "scene": scene.to_dict(), "start": [float(v) for v in start],
        "target_pose": [float(v) for v in scene.target_pose(sim_cfg)],
        "maneuver": {"radius": man.radius, "straight": man.straight, "length": man.length,
                     "wobble": list(man.wobble)},
        **info,
        "car": {"wheelbase": sim_cfg.wheelbase, "length": sim_cfg.length, "width": sim_cfg.width,
                "rear_overhang": sim_cfg.rear_overhang, "max_steer_deg": sim_cfg.max_steer_deg},
        "frame_step_m": sim_cfg.expert_speed / sim_cfg.record_hz,
    })
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


DEPTH_INFO = {"unit": "mm", "axis": "along each camera's optical axis", "none": 0,
              "layout": "the cameras stacked top to bottom: " + ", ".join(geometry.CAMERA_FOLDERS)}


def depth_png(depth_nhw: np.ndarray) -> np.ndarray:
    """(4, H, W) depths in metres (0: none) -> the (4·H, W) uint16 millimetres of depth_gt/NNNN.png
    (beyond 65.535 m: 65535)."""
    mm = np.clip(np.round(depth_nhw.astype(np.float64) * 1000.0), 0, np.iinfo(np.uint16).max)
    return mm.astype(np.uint16).reshape(-1, depth_nhw.shape[-1])


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1) + "\n")


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img, PNG_PARAMS):
        raise OSError(f"cannot write {path}")


def _worker_init():
    cv2.setNumThreads(1)  # one process per core: OpenCV's own threads would only compete


def _run(args):
    spec, sim_cfg, bev_grid = args
    return write_task(spec, sim_cfg, bev_grid)


def task_specs(out_dir, train_tasks: int, val_tasks: int, seed: int, scenes=("A", "B", "C"),
               split_dirs: tuple[str, str] = ("train", "val")) -> list[TaskSpec]:
    """Every task of a dataset, train then val, scene types cycling through `scenes`."""
    folders = dict(zip(("train", "val"), split_dirs))
    return [TaskSpec(split, i, scenes[i % len(scenes)], int(seed), str(out_dir), folders[split])
            for split, n in (("train", train_tasks), ("val", val_tasks)) for i in range(n)]


def shard_of(specs: list[TaskSpec], shard: tuple[int, int]) -> list[TaskSpec]:
    """The tasks of shard I of N: every N-th task of `specs`, from the I-th (0-based)."""
    i, n = shard
    return specs[i::n]


def task_folder_of(spec: TaskSpec) -> Path | None:
    """The complete folder of task `spec` when one is written (folders are complete or absent:
    a task is written under a .partial name and renamed), else None."""
    scene_dir = Path(spec.out_dir) / (spec.folder or spec.split) / f"scene_{spec.scene_type}"
    found = [p for p in scene_dir.glob(f"task_{spec.index:04d}_*") if not p.name.endswith(".partial")]
    return found[0] if len(found) == 1 else None


def generate_dataset(out_dir, train_tasks: int, val_tasks: int, seed: int, scenes=("A", "B", "C"),
                     workers: int = 2, sim_cfg: SimConfig | None = None, progress: bool = True,
                     overwrite: bool = False, split_dirs: tuple[str, str] = ("train", "val"),
                     bev_grid: BevGrid | None = None, shard: tuple[int, int] | None = None,
                     on_task=None) -> list[str]:
    """Write `train_tasks` + `val_tasks` tasks under out_dir/train and out_dir/val (the folder
    names `split_dirs`), scene types cycling through `scenes`, over `workers` processes. Returns
    the task folders. A split folder that already holds tasks is an error unless `overwrite`
    (which removes it first). The bev_gt maps are written on `bev_grid` (default: the default
    ModelConfig's BEV grid).

    `shard` (I, N) writes only shard I of N (`shard_of`), into folders other shards may be
    writing too: the tasks of the shard already complete are kept (a rerun of a killed shard
    goes on where it stopped) unless `overwrite`, which rewrites them; other tasks are never
    touched. Task i draws everything from (seed, split, i), so N shards together write the very
    bytes one run writes; `check_dataset` tells whether they are all there. `on_task()`, when
    given, is called after each task written."""
    sim_cfg = sim_cfg or SimConfig()
    scenes = tuple(scenes)
    bad = [s for s in scenes if s not in SCENE_TYPES]
    if bad or not scenes:
        raise ValueError(f"scenes {scenes!r}: expected a non-empty subset of {list(SCENE_TYPES)}")
    if train_tasks < 1 or val_tasks < 0:
        raise ValueError(f"train_tasks={train_tasks}, val_tasks={val_tasks}: need >= 1 train task and >= 0 val tasks")
    if shard is not None and not (len(shard) == 2 and 0 <= shard[0] < shard[1]):
        raise ValueError(f"shard = {shard!r}: expected (I, N) with 0 <= I < N")
    rig.load_rig_files(sim_cfg)  # a bad rig file fails here, naming it, before any worker starts
    out = Path(out_dir)
    folders = dict(zip(("train", "val"), split_dirs))
    if shard is None:
        for split in ("train", "val"):
            d = out / folders[split]
            if d.exists() and any(d.iterdir()):
                if not overwrite:
                    raise FileExistsError(f"{d} already holds data; choose another --out or pass --overwrite")
                shutil.rmtree(d)
    out.mkdir(parents=True, exist_ok=True)
    specs = task_specs(out, train_tasks, val_tasks, seed, scenes, split_dirs)
    results = []
    if shard is not None:
        specs = shard_of(specs, shard)
        if not overwrite:
            done = {s: task_folder_of(s) for s in specs}
            results = [str(f) for f in done.values() if f is not None]
            specs = [s for s in specs if done[s] is None]
    jobs = [(s, sim_cfg, bev_grid) for s in specs]
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(jobs), desc="tasks", unit="task", file=sys.stderr)

    def finished(folder: str) -> None:
        results.append(folder)
        if bar is not None:
            bar.update()
        if on_task is not None:
            on_task()

    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            finished(_run(job))
    else:
        ctx = mp.get_context("spawn")  # safe even when the caller has JAX/threads running
        with ctx.Pool(min(workers, len(jobs)), initializer=_worker_init) as pool:
            for r in pool.imap(_run, jobs):
                finished(r)
    if bar is not None:
        bar.close()
    return results


def check_dataset(out_dir, train_tasks: int, val_tasks: int, seed: int, scenes=("A", "B", "C"),
                  split_dirs: tuple[str, str] = ("train", "val")) -> list[str]:
    """What is wrong with the dataset `generate_dataset` would write with these arguments (for
    instance from N shards): each problem one line (a task missing, half-written, written twice
    or from other arguments, a task folder no task of these arguments has); [] when complete."""
    specs = task_specs(out_dir, train_tasks, val_tasks, seed, tuple(scenes), split_dirs)
    problems, expected = [], set()
    for s in specs:
        scene_dir = Path(s.out_dir) / (s.folder or s.split) / f"scene_{s.scene_type}"
        found = sorted(scene_dir.glob(f"task_{s.index:04d}_*"))
        complete = [p for p in found if not p.name.endswith(".partial")]
        expected.update(found)
        if not complete:
            half = " (only a half-written .partial folder)" if found else ""
            problems.append(f"{s.split} task {s.index} (scene {s.scene_type}): missing under {scene_dir}{half}")
            continue
        if len(complete) > 1:
            problems.append(f"{s.split} task {s.index}: written {len(complete)} times: {[p.name for p in complete]}")
        for p in found:
            if p.name.endswith(".partial"):
                problems.append(f"{p}: a half-written task folder (its writer was stopped); rerun that shard")
        try:
            info = json.loads((complete[0] / "scene.json").read_text())
        except (OSError, ValueError) as e:
            problems.append(f"{complete[0]}: unreadable scene.json ({e})")
            continue
        got = {k: info.get(k) for k in ("split", "index", "seed")}
        want = {"split": s.split, "index": s.index, "seed": int(seed)}
        if got != want:
            problems.append(f"{complete[0]}: written for {got}, expected {want} (another --seed or dataset?)")
    for split in ("train", "val"):
        root = Path(out_dir) / split_dirs[("train", "val").index(split)]
        for p in sorted(root.glob("scene_*/task_*")) if root.is_dir() else []:
            if p not in expected:
                problems.append(f"{p}: no task of these arguments (more --tasks, other --scenes?)")
    return problems


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def _positive_int(flag: str, minimum: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {v}")
        return v
    parse.__name__ = flag
    return parse


def parse_scenes(text: str) -> tuple[str, ...]:
    items = tuple(t.strip().upper() for t in text.split(",") if t.strip())
    bad = [t for t in items if t not in SCENE_TYPES]
    if bad or not items:
        raise argparse.ArgumentTypeError(f"unknown scene letter(s) {bad or [text]}: expected a comma-separated "
                                         f"subset of {','.join(SCENE_TYPES)}")
    return items


def check_writable(parser: argparse.ArgumentParser, flag: str, path: Path) -> None:
    """argparse error naming `flag` unless `path` (a folder) can be created and written."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".jparking_write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        parser.error(f"argument {flag}: cannot write to {path}: {e.strerror or e}")


def parse_shard(text: str) -> tuple[int, int]:
    """'I/N' (0 <= I < N) -> (I, N)."""
    try:
        i, n = (int(t) for t in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected I/N (shard I of N, 0 <= I < N), got {text!r}") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"expected I/N with 0 <= I < N, got {text!r}")
    return i, n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jparking.sim.generate", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=Path, help="dataset root (train/ and val/ go under it)")
    p.add_argument("--tasks", required=True, type=_positive_int("--tasks", 1), help="training tasks (>= 1)")
    p.add_argument("--val-tasks", type=_positive_int("--val-tasks", 0), default=0, help="validation tasks (>= 0)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed")
    p.add_argument("--scenes", type=parse_scenes, default=SCENE_TYPES, help="scene types, e.g. A,B,C")
    p.add_argument("--workers", type=_positive_int("--workers", 1), default=2, help="processes")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing train/ and val/ folders (with --shard: this shard's tasks only)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--config", type=Path, default=None,
                   help="a jparking YAML config: its sim section (render size, clutter, rig randomisation, "
                        "...) and its model's BEV grid (default: the built-in defaults)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a value of --config (or of the defaults), e.g. sim.rig_move_m=0.05")
    p.add_argument("--bev-config", type=Path, default=None,
                   help="a jparking YAML config whose model BEV grid the bev_gt maps are written on "
                        "(default: --config's, else the reference's 200x200 grid)")
    p.add_argument("--shard", type=parse_shard, default=None, metavar="I/N",
                   help="write only shard I of N (0-based): N machines, one shard each, write together "
                        "the bytes one machine writes; a rerun keeps the shard's finished tasks")
    p.add_argument("--check", action="store_true",
                   help="write nothing: check that the dataset these arguments describe is complete "
                        "(every task once, none half-written, none extra); exit 1 if not")
    args = p.parse_args(argv)
    if args.check:
        problems = check_dataset(args.out, args.tasks, args.val_tasks, args.seed, args.scenes)
        for line in problems[:50]:
            print(line)
        if len(problems) > 50:
            print(f"... and {len(problems) - 50} more")
        total = args.tasks + args.val_tasks
        print(f"{args.out}: {'complete' if not problems else 'INCOMPLETE'}: {total} tasks expected, "
              f"{len(problems)} problem(s)")
        return 0 if not problems else 1
    check_writable(p, "--out", args.out)
    from jparking.config import ConfigError, load_config
    try:
        cfg = load_config(args.config, args.set)
    except ConfigError as e:
        p.error(f"argument --config/--set: {e}")
    except FileNotFoundError as e:
        p.error(f"argument --config: {e}")
    bev_grid = BevGrid.from_model(cfg.model) if args.config is not None else None
    if args.bev_config is not None:
        try:
            bev_grid = BevGrid.from_model(load_config(args.bev_config).model)
        except ConfigError as e:
            p.error(f"argument --bev-config: {e}")
    try:
        tasks = generate_dataset(args.out, args.tasks, args.val_tasks, args.seed, args.scenes, args.workers,
                                 sim_cfg=cfg.sim, progress=not args.no_progress, overwrite=args.overwrite,
                                 bev_grid=bev_grid, shard=args.shard)
    except FileExistsError as e:
        p.error(f"argument --out: {e}")
    except (FileNotFoundError, UserError) as e:  # a rig file of sim.rig_files / sim.camera_config
        p.error(f"argument --config: {e}")
    where = f" (shard {args.shard[0]}/{args.shard[1]})" if args.shard else ""
    print(f"wrote {len(tasks)} tasks under {args.out}{where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
