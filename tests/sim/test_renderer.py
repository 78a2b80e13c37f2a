"""The renderer agrees with geometry's cameras, and occludes correctly."""

import dataclasses

import numpy as np
import pytest

from jparking import geometry
from jparking.sim.renderer import Renderer
from jparking.sim.scene import Box, generate_scene

MAGENTA = (255, 0, 255)


def _empty_scene(kind="ground"):
    s = generate_scene(1, "A", kind=kind)
    return dataclasses.replace(s, obstacles=[])


def _project(cam_cfg, cam_index, ego_xyyaw, point_w, size):
    """Pixel (u, v) of a world point in camera `cam_index` by geometry's K and veh2cam."""
    ks, v2c, _ = geometry.camera_matrices(cam_cfg, image_size=(size[1], size[0]))
    p_ego = np.append(geometry.se2_to_ego(np.asarray(ego_xyyaw), np.asarray(point_w[:2])), point_w[2])
    p_opt = v2c[cam_index] @ np.append(p_ego, 1.0)
    uvw = ks[cam_index] @ p_opt[:3]
    return uvw[:2] / uvw[2]


def _blob_centre(img, rgb=MAGENTA):
    """Centroid of the magenta marker, weighted by how magenta each pixel is (the mip levels
    blur it into the asphalt)."""
    f = img.astype(float)
    w = np.clip(np.minimum(f[..., 0], f[..., 2]) - f[..., 1] - 40, 0, None)
    assert w.sum() > 0, "marker not visible"
    ys, xs = np.mgrid[: img.shape[0], : img.shape[1]]
    return np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])


RIG_SMALL = {cam: {"extrinsics": dict(geometry.REFERENCE_CAMERA_CONFIG[cam]["extrinsics"]),
                   "intrinsics": {"width": 320, "height": 200, "fov": 100}} for cam in geometry.CAMERAS}


@pytest.mark.parametrize("cam_cfg,size", [(geometry.REFERENCE_CAMERA_CONFIG, (480, 270)), (RIG_SMALL, (320, 200))])
def test_ground_point_lands_where_geometry_says(cam_cfg, size):
    scene = _empty_scene()
    ego = np.array([1.0, 0.5, 0.4])
    # one marker in front of each camera, 3-4 m away in the ego frame
    markers_ego = {0: (6.5, 0.3), 1: (2.0, 3.2), 2: (2.2, -3.0), 3: (-4.0, -0.4)}
    c, s = np.cos(ego[2]), np.sin(ego[2])
    r = Renderer(scene, cam_cfg, render_size=size)
    worlds = {}
    for cam, (ex, ey) in markers_ego.items():
        worlds[cam] = np.array([ego[0] + c * ex - s * ey, ego[1] + s * ex + c * ey, 0.0])
        r.mark_ground(worlds[cam][:2], 0.1, MAGENTA)
    imgs = r.render(ego)
    assert imgs.shape == (4, size[1], size[0], 3) and imgs.dtype == np.uint8
    for cam, pw in worlds.items():
        want = _project(cam_cfg, cam, ego, pw, size)
        got = _blob_centre(imgs[cam], MAGENTA)
        assert np.abs(got - want).max() < 1.0, (cam, got, want)


def test_box_in_front_of_a_ground_mark_hides_it():
    scene = _empty_scene()
    ego = np.array([0.0, 0.0, 0.0])
    mark = np.array([8.0, 0.0, 0.0])
    r = Renderer(scene, render_size=(480, 270))
    r.mark_ground(mark[:2], 0.3, MAGENTA)
    u, v = np.round(_project(geometry.REFERENCE_CAMERA_CONFIG, 0, ego, mark, (480, 270))).astype(int)
    assert np.abs(r.render(ego)[0, v, u].astype(int) - MAGENTA).sum() < 120
    # a red box standing between the front camera and the mark
    box = Box((6.0, 0.0), 0.0, 0.6, 1.5, 1.2, 0.0, (0.9, 0.05, 0.05), "obstacle")
    r2 = Renderer(dataclasses.replace(scene, obstacles=[box]), render_size=(480, 270))
    r2.mark_ground(mark[:2], 0.3, MAGENTA)
    px = r2.render(ego)[0, v, u].astype(int)
    assert np.abs(px - MAGENTA).sum() > 200
    assert px[0] > 2 * px[1] and px[0] > 2 * px[2]  # red, shaded


@pytest.mark.parametrize("order", [0, 1])
def test_nearer_box_wins_whatever_the_list_order(order):
    scene = _empty_scene()
    ego = np.array([0.0, 0.0, 0.0])
    near = Box((7.0, 0.0), 0.0, 0.5, 1.0, 1.0, 0.0, (0.9, 0.05, 0.05), "obstacle")
    # a long wall behind it, whose closest point to the camera is nearer than the red box's
    far = Box((9.0, 0.0), 1.2, 14.0, 0.3, 2.0, 0.0, (0.05, 0.05, 0.9), "wall")
    boxes = [near, far] if order == 0 else [far, near]
    r = Renderer(dataclasses.replace(scene, obstacles=boxes), render_size=(480, 270))
    u, v = np.round(_project(geometry.REFERENCE_CAMERA_CONFIG, 0, ego, np.array([6.75, 0.0, 0.5]),
                             (480, 270))).astype(int)
    px = r.render(ego)[0, v, u].astype(int)
    assert px[0] > 2 * px[2], px
    # and beside the red box the blue wall shows
    u2, v2 = np.round(_project(geometry.REFERENCE_CAMERA_CONFIG, 0, ego, np.array([9.0, -1.5, 1.0]),
                               (480, 270))).astype(int)
    px2 = r.render(ego)[0, v2, u2].astype(int)
    assert px2[2] > 2 * px2[0], px2


@pytest.mark.parametrize("kind", ["ground", "underground"])
def test_lines_cars_and_sky_or_ceiling_are_visible(kind):
    s = generate_scene(2, "B", kind=kind)
    r = Renderer(s)
    x, y, yaw = s.target_pose()
    imgs = r.render((x, y, yaw))  # parked: neighbours beside, lines all around
    assert imgs.std() > 10
    again = r.render((x, y, yaw))
    np.testing.assert_array_equal(imgs, again)
    top = imgs[0, :20].reshape(-1, 3).mean(0)
    if kind == "ground":
        assert top[2] > top[0]  # bluish sky
    else:
        assert top.mean() < 200


def test_a_lots_textures_are_made_once_and_shared_unchanged():
    """The sighted and the ablated renderers of one lot (another rig) share its textures; a
    renderer made after the cache was emptied draws exactly the same image, and marking one
    renderer's ground changes no other."""
    from jparking.sim import renderer as rmod

    scene = generate_scene(3, "B")
    pose = np.array([*scene.target_pose()[:2] + np.array([0.0, 6.0]), 0.0])
    rmod._TEXTURES.clear()
    first = Renderer(scene, None, render_size=(160, 90))
    other_rig = Renderer(generate_scene(3, "B"), RIG_SMALL, render_size=(160, 90))  # the same lot, rebuilt
    assert other_rig.planes[0][2][0] is first.planes[0][2][0] and len(rmod._TEXTURES) == 1
    image = first.render(pose)
    rmod._TEXTURES.clear()
    fresh = Renderer(scene, None, render_size=(160, 90))
    assert fresh.planes[0][2][0] is not first.planes[0][2][0]
    assert np.array_equal(fresh.render(pose), image)
    fresh.mark_ground(pose[:2] + np.array([0.0, -4.0]), 1.0)
    assert np.array_equal(Renderer(scene, None, render_size=(160, 90)).render(pose), image)
    assert not first.planes[0][2][0].flags.writeable


def _optical_depth(cam_cfg, cam_index, ego_xyyaw, point_w):
    """Depth (m along the optical axis) of a world point in camera `cam_index` by geometry's veh2cam."""
    _, v2c, _ = geometry.camera_matrices(cam_cfg)
    p_ego = np.append(geometry.se2_to_ego(np.asarray(ego_xyyaw), np.asarray(point_w[:2])), point_w[2])
    return (v2c[cam_index] @ np.append(p_ego, 1.0))[2]


def test_depth_is_the_ground_and_the_box_face_each_pixel_shows():
    scene = _empty_scene()
    ego = np.array([1.0, -0.5, 0.3])
    c, s = np.cos(ego[2]), np.sin(ego[2])
    to_world = lambda ex, ey, z: np.array([ego[0] + c * ex - s * ey, ego[1] + s * ex + c * ey, z])
    size = (480, 270)
    cfg = geometry.REFERENCE_CAMERA_CONFIG
    # a box ahead of the ego, turned with it: its rear face is the plane ego x = 6.7
    box = Box(tuple(to_world(7.0, 0.0, 0.0)[:2]), ego[2], 0.6, 1.6, 1.2, 0.0, (0.9, 0.05, 0.05), "obstacle")
    r = Renderer(dataclasses.replace(scene, obstacles=[box]), render_size=size)
    depth = r.depth(ego)
    assert depth.shape == (4, size[1], size[0]) and depth.dtype == np.float32
    # a ground point in front of each camera, and a point on the box's face
    for cam, (ex, ey) in {1: (2.0, 3.2), 2: (2.2, -3.0), 3: (-4.0, -0.4), 0: (4.5, 1.5)}.items():
        pw = to_world(ex, ey, 0.0)
        u, v = np.round(_project(cfg, cam, ego, pw, size)).astype(int)
        # the pixel's own ray meets the ground a little off pw: compare within a pixel's footprint
        assert depth[cam, v, u] == pytest.approx(_optical_depth(cfg, cam, ego, pw), rel=0.02), cam
    face = to_world(6.7, 0.3, 0.8)
    u, v = np.round(_project(cfg, 0, ego, face, size)).astype(int)
    assert depth[0, v, u] == pytest.approx(_optical_depth(cfg, 0, ego, face), rel=0.01)
    # the box hides the ground behind it: nearer than the ground along the same ray
    # and where the image shows one of the box's flat face colours (but on its outline, where a
    # pixel filled with the face may look at the ground just before it)
    plain = Renderer(scene, render_size=size)
    behind = plain.depth(ego)[0]
    hidden = depth[0] != behind
    img = r.render(ego)[0]
    shows_box = np.any(np.all(img[:, :, None] == r.face_colors[0][None, None], axis=-1), axis=-1)
    assert hidden.sum() > 500 and not (hidden & ~shows_box).any() and hidden.sum() > 0.97 * shows_box.sum()
    ground = hidden & (behind > 0)  # the rest hides the sky
    assert ground.any() and (depth[0][ground] < behind[ground]).all()
    assert depth[0][shows_box & ~hidden] == pytest.approx(behind[shows_box & ~hidden])
    # pixels above the horizon see the sky: no depth
    assert (depth[0, 0] == 0).all() and (depth[0, -1] > 0).all()
