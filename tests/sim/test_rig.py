"""Camera rigs: parsing with clear errors, perturbed rigs, per-task rig randomisation read back
with the right matrices, and evaluation on another rig or with a wrong calibration."""

import copy
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from jparking import geometry
from jparking.config import DataConfig, SimConfig, load_config
from jparking.data.reader import scan_split
from jparking.sim import rig
from jparking.sim.generate import camera_config_for, generate_dataset, scene_seed

TINY_SIM = SimConfig(render_size=(96, 54))  # low resolution, as the other simulator tests

# A different car: four 400x300 pinhole cameras with a 100° field of view, mounted as on the
# CARLA vehicle of E2E-Carla (front and rear on the car's axis, left and right on its sides),
# in this project's frame (rear axle, positive pitch looks down).
CARLA_RIG = "configs/rigs/carla_400x300_fov100.json"


def _write(path, cfg):
    path.write_text(json.dumps(cfg))
    return path


def _forward(ext):
    """A camera's forward axis on the ego frame, by hand from its yaw and pitch (degrees)."""
    y, p = math.radians(ext["yaw"]), math.radians(ext["pitch"])
    return np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), -math.sin(p)])


@pytest.mark.parametrize("edit, words", [
    (lambda c: c.pop("CAM_LEFT"), "missing camera 'CAM_LEFT'"),
    (lambda c: c["CAM_REAR"]["extrinsics"].pop("pitch"), "CAM_REAR.extrinsics lacks ['pitch']"),
    (lambda c: c["CAM_FRONT"].pop("intrinsics"), "CAM_FRONT.intrinsics missing"),
    (lambda c: c["CAM_RIGHT"]["intrinsics"].update(fov=0), "CAM_RIGHT.intrinsics.fov = 0: expected degrees in (0, 180)"),
    (lambda c: c["CAM_RIGHT"]["intrinsics"].update(fov=180.0), "CAM_RIGHT.intrinsics.fov = 180.0"),
    (lambda c: c["CAM_LEFT"]["intrinsics"].update(width=0), "CAM_LEFT.intrinsics.width = 0: expected a positive"),
    (lambda c: c["CAM_LEFT"]["intrinsics"].update(height=10.5), "CAM_LEFT.intrinsics.height = 10.5"),
    (lambda c: c["CAM_FRONT"]["extrinsics"].update(x="1.5"), "CAM_FRONT.extrinsics.x = '1.5': expected a finite number"),
])
def test_a_bad_rig_file_names_camera_and_field(tmp_path, edit, words):
    cfg = copy.deepcopy(geometry.REFERENCE_CAMERA_CONFIG)
    edit(cfg)
    path = _write(tmp_path / "rig.json", cfg)
    with pytest.raises(ValueError) as e:
        geometry.load_camera_config(path)
    assert str(path) in str(e.value) and words in str(e.value)


def test_the_shipped_rig_of_another_car_loads():
    cfg = geometry.load_camera_config(CARLA_RIG)
    for cam in geometry.CAMERAS:
        assert cfg[cam]["intrinsics"] == {"width": 400, "height": 300, "fov": 100}
    ext = {c: cfg[c]["extrinsics"] for c in geometry.CAMERAS}
    assert ext["CAM_FRONT"]["y"] == ext["CAM_REAR"]["y"] == 0.0  # on the car's axis
    assert ext["CAM_LEFT"]["y"] > 0 > ext["CAM_RIGHT"]["y"]  # left is +y in the right-handed frame
    np.testing.assert_allclose(_forward(ext["CAM_REAR"])[:2] / np.linalg.norm(_forward(ext["CAM_REAR"])[:2]),
                               [-1.0, 0.0], atol=1e-9)


def test_the_shipped_reference_rig_is_the_built_in_one():
    # configs/rigs/reference.json is the nominal calibration to hand evaluate.py --calibration
    assert geometry.load_camera_config("configs/rigs/reference.json") == geometry.load_camera_config("")


def test_an_exact_perturbation_moves_and_turns_every_camera_by_the_amounts_asked():
    base = geometry.REFERENCE_CAMERA_CONFIG
    moved = rig.perturb_rig(base, np.random.default_rng(3), move_m=0.05, tilt_deg=2.0, fov_deg=1.5, exact=True)
    for cam in geometry.CAMERAS:
        a, b = base[cam]["extrinsics"], moved[cam]["extrinsics"]
        d = np.array([b[k] - a[k] for k in ("x", "y", "z")])
        assert np.linalg.norm(d) == pytest.approx(0.05, abs=1e-9)
        cos = float(np.dot(_forward(a), _forward(b)))
        assert math.degrees(math.acos(min(cos, 1.0))) == pytest.approx(2.0, abs=1e-6)
        assert abs(moved[cam]["intrinsics"]["fov"] - base[cam]["intrinsics"]["fov"]) == pytest.approx(1.5)
    # the directions differ from camera to camera and from seed to seed
    other = rig.perturb_rig(base, np.random.default_rng(4), move_m=0.05, tilt_deg=2.0, exact=True)
    assert other["CAM_FRONT"]["extrinsics"] != moved["CAM_FRONT"]["extrinsics"]
    with pytest.raises(ValueError, match="CAM_FRONT: field of view 127"):
        rig.perturb_rig(base, np.random.default_rng(0), fov_deg=60.0, exact=True)


def test_the_rig_cli_writes_a_moved_rig(tmp_path, capsys):
    out = tmp_path / "moved.json"
    assert rig.main(["--move-m", "0.05", "--tilt-deg", "2", "--seed", "1", "--out", str(out)]) == 0
    moved = geometry.load_camera_config(out)
    d = [moved[c]["extrinsics"]["x"] - geometry.REFERENCE_CAMERA_CONFIG[c]["extrinsics"]["x"] for c in geometry.CAMERAS]
    assert any(abs(v) > 1e-4 for v in d)
    with pytest.raises(SystemExit):
        rig.main(["--move-m", "-1", "--out", str(out)])
    assert "--move-m: expected a non-negative number" in capsys.readouterr().err


def test_without_randomisation_every_task_has_the_configured_rig():
    for index in range(3):
        assert rig.task_rig(TINY_SIM, scene_seed(5, "train", index)) == camera_config_for(TINY_SIM)
    assert camera_config_for(TINY_SIM)["CAM_FRONT"]["intrinsics"] == {"width": 96, "height": 54, "fov": 127.0}


def test_a_4_by_3_rig_is_rendered_at_its_own_aspect():
    cfg = geometry.load_camera_config(CARLA_RIG)
    assert rig.render_size_for(cfg, (96, 54)) == (96, 72)
    assert rig.render_size_for(geometry.REFERENCE_CAMERA_CONFIG, (96, 54)) == (96, 54)


def test_randomised_rigs_are_written_per_task_and_read_back_with_their_matrices(tmp_path):
    sim = dataclasses.replace(TINY_SIM, rig_files=(CARLA_RIG, ""), rig_move_m=0.05, rig_tilt_deg=3.0,
                              rig_fov_deg=5.0)
    tasks = generate_dataset(tmp_path, 4, 0, seed=5, scenes=("A",), workers=1, sim_cfg=sim, progress=False)
    data_cfg = DataConfig(image_size=(48, 96))
    samples, skips = scan_split(tmp_path, "train", data_cfg)
    assert not skips
    rigs = {task: json.loads((Path(task) / "camera_config_right_hand.json").read_text()) for task in tasks}
    fronts = {json.dumps(r["CAM_FRONT"]["extrinsics"]) for r in rigs.values()}
    assert len(fronts) == len(tasks)  # every task its own rig
    sizes = {(r["CAM_FRONT"]["intrinsics"]["width"], r["CAM_FRONT"]["intrinsics"]["height"]) for r in rigs.values()}
    assert sizes <= {(96, 54), (96, 72)}
    seen = set()
    for s in samples:
        cam_cfg = rigs[str(Path(s.task_dir))]
        for c, cam in enumerate(geometry.CAMERAS):
            intr, ext = cam_cfg[cam]["intrinsics"], cam_cfg[cam]["extrinsics"]
            # the PNGs are the size the task's rig says
            # intrinsics by hand: f = w / (2 tan(fov/2)) at the native size, scaled to 96x48
            f = intr["width"] / (2.0 * math.tan(math.radians(intr["fov"]) / 2.0))
            sx, sy = 96 / intr["width"], 48 / intr["height"]
            np.testing.assert_allclose(s.intrinsics[c], [[f * sx, 0, 48], [0, f * sy, 24], [0, 0, 1]], rtol=1e-5)
            # extrinsics: veh2cam's optical axis (third row) is the camera's forward axis, and
            # the camera centre -R^T t is where the file puts the camera
            v2c = s.extrinsics[c].astype(np.float64)
            np.testing.assert_allclose(v2c[2, :3], _forward(ext), atol=1e-5)
            np.testing.assert_allclose(-v2c[:3, :3].T @ v2c[:3, 3], [ext["x"], ext["y"], ext["z"]], atol=1e-5)
        seen.add(s.task_dir)
    assert len(seen) == len(tasks)
    # the rig is a function of the task alone: the same task written again has the same rig
    again = rig.task_rig(sim, scene_seed(5, "train", 2))
    assert again == rigs[tasks[2]]


def test_the_model_planner_is_told_the_calibration_not_the_rendered_rig(tmp_path):
    from jparking.eval.planners import ModelPlanner

    moved = _write(tmp_path / "moved.json",
                   rig.perturb_rig(geometry.REFERENCE_CAMERA_CONFIG, np.random.default_rng(0), 0.05, 2.0, exact=True))
    cfg = load_config("configs/tiny.yaml", [f"sim.camera_config={moved}"])
    told = ModelPlanner(cfg, {})
    k_moved, e_moved, _ = geometry.camera_matrices(geometry.load_camera_config(moved), cfg.data.image_size)
    np.testing.assert_allclose(told.extrinsics, e_moved, rtol=1e-6, atol=1e-6)
    miscal = ModelPlanner(cfg.replace(eval=dataclasses.replace(cfg.eval, calibration="")), {})
    assert np.allclose(miscal.extrinsics, e_moved, atol=1e-6)
    nominal = _write(tmp_path / "nominal.json", geometry.REFERENCE_CAMERA_CONFIG)
    miscal = ModelPlanner(cfg.replace(eval=dataclasses.replace(cfg.eval, calibration=str(nominal))), {})
    k_nom, e_nom, _ = geometry.camera_matrices(geometry.REFERENCE_CAMERA_CONFIG, cfg.data.image_size)
    np.testing.assert_allclose(miscal.extrinsics, e_nom, rtol=1e-6, atol=1e-6)
    assert not np.allclose(e_nom, e_moved, atol=1e-3)
