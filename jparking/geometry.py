"""Poses, frames and cameras (docs/design.md §1), in numpy.

Conventions: ego frame at the rear-axle centre on the ground, x forward, y left, z up (metres).
A pose (x, y, z, roll, yaw, pitch) maps to the 4×4 matrix with rotation Rz(yaw)·Ry(pitch)·Rx(roll)
and translation (x, y, z). Angles are radians here; files store degrees.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jparking.errors import UserError

CAMERAS = ("CAM_FRONT", "CAM_LEFT", "CAM_RIGHT", "CAM_REAR")
CAMERA_FOLDERS = ("rgb_front", "rgb_left", "rgb_right", "rgb_rear")
# Fields of a camera in camera_config_right_hand.json (metres, degrees, pixels).
EXTRINSIC_KEYS = ("x", "y", "z", "roll", "pitch", "yaw")
INTRINSIC_KEYS = ("width", "height", "fov")

# Axis permutation ego -> optical: optical x = -ego y, optical y = -ego z, optical z = ego x.
EGO_TO_OPTICAL = np.array([[0.0, -1.0, 0.0, 0.0],
                           [0.0, 0.0, -1.0, 0.0],
                           [1.0, 0.0, 0.0, 0.0],
                           [0.0, 0.0, 0.0, 1.0]])

# The reference car's rig (docs/design.md §1): degrees, metres, pixels.
REFERENCE_CAMERA_CONFIG = {
    "CAM_FRONT": {"extrinsics": {"x": 3.67, "y": 0.04, "z": 0.71, "roll": -0.83, "pitch": 4.16, "yaw": 1.79},
                  "intrinsics": {"width": 480, "height": 270, "fov": 127}},
    "CAM_LEFT": {"extrinsics": {"x": 2.09, "y": 0.98, "z": 1.02, "roll": -0.38, "pitch": 35.91, "yaw": 89.91},
                 "intrinsics": {"width": 480, "height": 270, "fov": 127}},
    "CAM_RIGHT": {"extrinsics": {"x": 2.11, "y": -0.95, "z": 1.00, "roll": -3.32, "pitch": 36.07, "yaw": -88.49},
                  "intrinsics": {"width": 480, "height": 270, "fov": 127}},
    "CAM_REAR": {"extrinsics": {"x": -0.90, "y": -0.05, "z": 0.65, "roll": 0.71, "pitch": 21.27, "yaw": -177.36},
                 "intrinsics": {"width": 480, "height": 270, "fov": 127}},
}


def rotation(roll: float, yaw: float, pitch: float) -> np.ndarray:
    """Rz(yaw)·Ry(pitch)·Rx(roll), radians -> (3, 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def pose_to_matrix(x, y, z, roll, yaw, pitch) -> np.ndarray:
    """A pose (metres, radians) -> 4×4 homogeneous matrix (pose frame -> parent frame)."""
    m = np.eye(4)
    m[:3, :3] = rotation(roll, yaw, pitch)
    m[:3, 3] = (x, y, z)
    return m


def matrix_to_pose(m: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """Inverse of `pose_to_matrix`: (x, y, z, roll, yaw, pitch), pitch in [-pi/2, pi/2]."""
    r = m[:3, :3]
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    return float(m[0, 3]), float(m[1, 3]), float(m[2, 3]), roll, yaw, pitch


def pose_dict_to_matrix(p: dict) -> np.ndarray:
    """A pose dict of a measurements/*.json or camera config (degrees) -> 4×4 matrix."""
    return pose_to_matrix(p["x"], p["y"], p["z"], np.deg2rad(p["roll"]), np.deg2rad(p["yaw"]),
                          np.deg2rad(p["pitch"]))


def world_to_ego(ego_pose_w: np.ndarray, points_w: np.ndarray) -> np.ndarray:
    """Express world points (..., 3) in the ego frame whose world pose is `ego_pose_w` (4×4)."""
    inv = np.linalg.inv(ego_pose_w)
    return points_w @ inv[:3, :3].T + inv[:3, 3]


def se2_to_ego(ego_xyyaw: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Planar version: world (x, y) (..., 2) into the frame of an ego at (x, y, yaw)."""
    x0, y0, yaw = ego_xyyaw
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(xy, dtype=np.float64) - (x0, y0)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def intrinsics_from_fov(width: float, height: float, fov_deg: float) -> np.ndarray:
    """Pinhole K: f = width / (2·tan(fov/2)) on both axes, principal point at the centre."""
    f = width / (2.0 * np.tan(np.deg2rad(fov_deg) / 2.0))
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def scale_intrinsics(k: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Rescale K for an image resized by (sx, sy): fx, cx by sx; fy, cy by sy."""
    k = np.array(k, dtype=np.float64, copy=True)
    k[0, :] *= sx
    k[1, :] *= sy
    return k


def feature_pixels(image_hw: tuple[int, int], downsample: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u (w,), v (h,)) of the camera feature map's cells in the network's
    input image: u = linspace(0, W−1, W // downsample), v likewise (the lift-splat's frustum)."""
    h_img, w_img = image_hw
    return (np.linspace(0, w_img - 1, w_img // downsample), np.linspace(0, h_img - 1, h_img // downsample))


def veh2cam(cam_pose_ego: np.ndarray) -> np.ndarray:
    """The extrinsic the model consumes: P · inverse(cam2veh) (ego -> optical camera frame)."""
    return EGO_TO_OPTICAL @ np.linalg.inv(cam_pose_ego)


def load_camera_config(path: str | Path | None) -> dict:
    """Read camera_config_right_hand.json (None: the reference rig) with clear errors: a
    missing camera or field, a value that is not a number, a field of view outside (0°, 180°)
    or an image size that is not a positive integer names the file, the camera and the field."""
    if path is None or str(path) == "":
        return REFERENCE_CAMERA_CONFIG
    path = Path(path)
    try:
        cfg = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: camera config not found") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a folder, expected a camera_config_right_hand.json file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: invalid JSON ({e})") from None
    check_camera_config(cfg, str(path))
    return cfg


def check_camera_config(cfg, where: str = "camera config") -> None:
    """Raise UserError naming `where`, the camera and the field unless `cfg` is a rig in the
    camera_config_right_hand.json format with possible values."""
    if not isinstance(cfg, dict):
        raise UserError(f"{where}: expected an object with cameras {list(CAMERAS)}, got {type(cfg).__name__}")
    for cam in CAMERAS:
        if cam not in cfg:
            raise UserError(f"{where}: missing camera '{cam}' (expected {list(CAMERAS)})")
        for part, keys in (("extrinsics", EXTRINSIC_KEYS), ("intrinsics", INTRINSIC_KEYS)):
            block = cfg[cam].get(part) if isinstance(cfg[cam], dict) else None
            if not isinstance(block, dict):
                raise UserError(f"{where}: {cam}.{part} missing (expected an object with {list(keys)})")
            missing = [k for k in keys if k not in block]
            if missing:
                raise UserError(f"{where}: {cam}.{part} lacks {missing}")
            for k in keys:
                v = block[k]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                    raise UserError(f"{where}: {cam}.{part}.{k} = {v!r}: expected a finite number")
        intr = cfg[cam]["intrinsics"]
        if not 0.0 < intr["fov"] < 180.0:
            raise UserError(f"{where}: {cam}.intrinsics.fov = {intr['fov']!r}: expected degrees in (0, 180)")
        for k in ("width", "height"):
            if intr[k] < 1 or intr[k] != int(intr[k]):
                raise UserError(f"{where}: {cam}.intrinsics.{k} = {intr[k]!r}: expected a positive whole "
                                 "number of pixels")


def camera_matrices(cam_cfg: dict, image_size: tuple[int, int] | None = None):
    """Per camera (front, left, right, rear): intrinsics (4, 3, 3), veh2cam (4, 4, 4), cam2veh.

    `image_size` (H, W) rescales the intrinsics from the rig's native size.
    """
    ks, v2c, c2v = [], [], []
    for cam in CAMERAS:
        intr = cam_cfg[cam]["intrinsics"]
        k = intrinsics_from_fov(intr["width"], intr["height"], intr["fov"])
        if image_size is not None:
            k = scale_intrinsics(k, image_size[1] / intr["width"], image_size[0] / intr["height"])
        pose = pose_dict_to_matrix(cam_cfg[cam]["extrinsics"])
        ks.append(k)
        v2c.append(veh2cam(pose))
        c2v.append(pose)
    return np.stack(ks), np.stack(v2c), np.stack(c2v)


# Camera k of a mirrored rig is the mirror image of camera MIRRORED_CAMERAS[k]: front and rear
# stay, left and right trade places.
MIRRORED_CAMERAS = (0, 2, 1, 3)


def mirror_rig(intrinsics: np.ndarray, veh2cam_m: np.ndarray, image_width: int) -> tuple[np.ndarray, np.ndarray]:
    """The camera matrices (4, 3, 3), (4, 4, 4) that see the world mirrored across the ego x–z
    plane (y -> −y) in images flipped left-right, cameras in `MIRRORED_CAMERAS` order.

    A point X seen by camera (K, E) at pixel column u is, mirrored (S X, S = diag(1, −1, 1)),
    seen at column W − 1 − u by (K', E') with E' = F E S (F = diag(−1, 1, 1) flips the optical
    x axis, so E' is a proper rotation again) and K' = K with c_x' = W − 1 − c_x, W the image
    width in pixels (`image_width`), pixel indices as the lift reads them."""
    s = np.diag([1.0, -1.0, 1.0, 1.0])
    f = np.diag([-1.0, 1.0, 1.0, 1.0])
    idx = list(MIRRORED_CAMERAS)
    k = np.array(intrinsics, dtype=np.float64)[idx]
    k[:, 0, 2] = image_width - 1 - k[:, 0, 2]
    return k, f @ np.asarray(veh2cam_m, dtype=np.float64)[idx] @ s


def wrap_angle(a):
    """Wrap radians to (-pi, pi]."""
    return -((-np.asarray(a) + np.pi) % (2 * np.pi) - np.pi)
