"""Camera rigs: the rig a task or an episode is rendered with, perturbed rigs, rig files.

A rig is a dict in the camera_config_right_hand.json format (geometry.load_camera_config):
per camera an extrinsic pose on the ego frame (metres, degrees; positive pitch looks down) and
pinhole intrinsics (width, height in pixels, horizontal field of view in degrees, square pixels,
principal point at the centre).

    python -m jparking.sim.rig --move-m 0.05 --tilt-deg 2 --seed 0 --out moved.json [--base RIG.json]

writes the base rig (default: the reference car's) with every camera moved by exactly
`--move-m` in a random direction and its optical axis turned by exactly `--tilt-deg` about a
random axis, the kind of rig a car has after its cameras were knocked (docs/simulator.md).

Training-data randomisation (`SimConfig.rig_files`, `rig_move_m`, `rig_tilt_deg`, `rig_fov_deg`):
`task_rig` draws each task's rig from its own random stream (seed, split, index), so the bytes
of a task do not depend on which other tasks are written, nor where; with every range 0 and no
rig files it is the configured rig, and no task changes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from jparking import geometry
from jparking.config import SimConfig
from jparking.errors import UserError

# Random stream of a task's rig: (scene seed of the task, RIG_STREAM).
RIG_STREAM = 29


def render_size_for(cam_cfg: dict, render_size) -> tuple[int, int]:
    """(width, height) to render `cam_cfg` at: `render_size`'s width and the front camera's
    aspect ratio (so a 4:3 rig is not squashed into a 16:9 image); `render_size` itself when
    the aspects agree to a pixel."""
    w = int(render_size[0])
    intr = cam_cfg["CAM_FRONT"]["intrinsics"]
    h = max(int(round(w * float(intr["height"]) / float(intr["width"]))), 1)
    if abs(h - int(render_size[1])) <= 1:
        return w, int(render_size[1])
    return w, h


def at_render_size(cam_cfg: dict, render_size) -> dict:
    """The rig with every camera's image size set to `render_size_for(cam_cfg, render_size)`
    (its field of view kept): the rig of the PNGs a task holds."""
    w, h = render_size_for(cam_cfg, render_size)
    return {cam: {"extrinsics": {k: float(cam_cfg[cam]["extrinsics"][k]) for k in geometry.EXTRINSIC_KEYS},
                  "intrinsics": {"width": int(w), "height": int(h), "fov": float(cam_cfg[cam]["intrinsics"]["fov"])}}
            for cam in geometry.CAMERAS}


def _unit(rng: np.random.Generator, n: int = 3) -> np.ndarray:
    v = rng.normal(size=n)
    return v / max(float(np.linalg.norm(v)), 1e-12)


def perturb_rig(cam_cfg: dict, rng: np.random.Generator, move_m: float = 0.0, tilt_deg: float = 0.0,
                fov_deg: float = 0.0, exact: bool = False) -> dict:
    """A copy of `cam_cfg` with each camera moved by up to `move_m` metres in a uniformly random
    direction, its optical axis turned by up to `tilt_deg` degrees about a random axis square to
    it (the image rotates with the camera), and its field of view changed by up to ±`fov_deg`.
    The sizes are drawn uniformly in [0, max] (fov: [-max, max]); `exact` uses the maxima
    themselves (fov: ±max with a random sign). Draws the same numbers whatever the ranges, so a
    range set to 0 leaves the others' draws unchanged."""
    out = {}
    for cam in geometry.CAMERAS:
        ext, intr = cam_cfg[cam]["extrinsics"], cam_cfg[cam]["intrinsics"]
        direction, axis_u = _unit(rng), rng.uniform(0.0, 2.0 * math.pi)
        u_move, u_tilt, u_fov = rng.uniform(0.0, 1.0, size=3)
        dist = move_m if exact else move_m * u_move
        angle = math.radians(tilt_deg if exact else tilt_deg * u_tilt)
        dfov = (fov_deg if u_fov >= 0.5 else -fov_deg) if exact else fov_deg * (2.0 * u_fov - 1.0)
        pose = geometry.pose_dict_to_matrix(ext)
        # turn about an axis square to the camera's forward axis (x of its ego-convention frame)
        axis = np.array([0.0, math.cos(axis_u), math.sin(axis_u)])
        pose[:3, :3] = pose[:3, :3] @ _axis_angle(axis, angle)
        pose[:3, 3] += dist * direction
        x, y, z, roll, yaw, pitch = geometry.matrix_to_pose(pose)
        fov = float(intr["fov"]) + dfov
        if not 0.0 < fov < 180.0:
            raise UserError(f"{cam}: field of view {intr['fov']}° changed by {dfov:+.2f}° leaves (0°, 180°)")
        out[cam] = {"extrinsics": {"x": x, "y": y, "z": z, "roll": math.degrees(roll),
                                   "pitch": math.degrees(pitch), "yaw": math.degrees(yaw)},
                    "intrinsics": {"width": intr["width"], "height": intr["height"], "fov": fov}}
    return out


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation matrix about the unit `axis` by `angle` radians."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def load_rig_files(sim_cfg: SimConfig) -> list[dict]:
    """The rigs of `sim_cfg.rig_files` (clear errors naming the file), or [the configured rig]."""
    if sim_cfg.rig_files:
        return [geometry.load_camera_config(p) for p in sim_cfg.rig_files]
    return [geometry.load_camera_config(sim_cfg.camera_config or None)]


def randomises_rig(sim_cfg: SimConfig) -> bool:
    return bool(sim_cfg.rig_files) or any(v > 0 for v in (sim_cfg.rig_move_m, sim_cfg.rig_tilt_deg,
                                                          sim_cfg.rig_fov_deg))


def task_rig(sim_cfg: SimConfig, scene_seed: int, rigs: list[dict] | None = None) -> dict:
    """The rig a task whose lot seed is `scene_seed` is rendered with, at the render size:
    one of `rigs` (default `load_rig_files(sim_cfg)`) drawn uniformly, perturbed by the
    configured ranges; the configured rig itself when nothing is randomised."""
    rigs = rigs if rigs is not None else load_rig_files(sim_cfg)
    base = rigs[0]
    if randomises_rig(sim_cfg):
        rng = np.random.default_rng([int(scene_seed), RIG_STREAM])
        base = rigs[int(rng.integers(len(rigs)))]
        base = perturb_rig(base, rng, sim_cfg.rig_move_m, sim_cfg.rig_tilt_deg, sim_cfg.rig_fov_deg)
    return at_render_size(base, sim_cfg.render_size)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jparking.sim.rig", description=__doc__.split("\n\n")[0])
    p.add_argument("--base", help="camera_config_right_hand.json to start from (default: the reference rig)")
    p.add_argument("--move-m", type=float, default=0.0, help="every camera moved by exactly this (metres)")
    p.add_argument("--tilt-deg", type=float, default=0.0, help="every camera turned by exactly this (degrees)")
    p.add_argument("--fov-deg", type=float, default=0.0, help="every field of view changed by ± this (degrees)")
    p.add_argument("--seed", type=int, default=0, help="seed of the directions")
    p.add_argument("--out", required=True, type=Path, help="the rig file to write")
    args = p.parse_args(argv)
    for flag, v in (("--move-m", args.move_m), ("--tilt-deg", args.tilt_deg), ("--fov-deg", args.fov_deg)):
        if not (math.isfinite(v) and v >= 0):
            p.error(f"argument {flag}: expected a non-negative number, got {v}")
    try:
        base = geometry.load_camera_config(args.base)
        rig = perturb_rig(base, np.random.default_rng(args.seed), args.move_m, args.tilt_deg, args.fov_deg,
                          exact=True)
    except (FileNotFoundError, UserError) as e:  # anything else is a bug: its traceback
        p.error(str(e))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rig, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
