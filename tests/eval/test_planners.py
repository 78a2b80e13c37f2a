"""The model planner's plan from the network's points: clipped at the target
(`eval.clip_plan_at_target`), bent onto it (`eval.bend_plan_to_target`), driven in reverse or in
the directions read from it (`eval.plan_directions`)."""

import dataclasses

import numpy as np

from jparking.config import EvalConfig
from jparking.eval.planners import bend_to_point, clip_at_closest_approach, model_plan
from jparking.sim.controller import split_path


def _dense_closest(xy, point, n=20001):
    """Closest point of the polyline to `point`, by sampling it densely (independent of the
    projection formula), and the arc length there."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.linspace(0.0, s[-1], n)
    pts = np.stack([np.interp(u, s, xy[:, 0]), np.interp(u, s, xy[:, 1])], axis=1)
    k = int(np.argmin(np.linalg.norm(pts - point, axis=1)))
    return pts[k], u[k]


def test_a_path_past_the_target_ends_at_its_closest_point():
    # reversing along -x, then curving; the target lies beside the path at x = -3
    t = np.linspace(0, 1, 40)
    xy = np.stack([-6 * t, 0.8 * t ** 2], axis=1)
    target = np.array([-3.0, 0.6])
    out = clip_at_closest_approach(xy, target)
    want, arc = _dense_closest(xy, target)
    np.testing.assert_allclose(out[-1], want, atol=1e-3)
    np.testing.assert_allclose(out[:-1], xy[:len(out) - 1])  # a prefix of the plan
    length = np.sum(np.linalg.norm(np.diff(out, axis=0), axis=1))
    assert abs(length - arc) < 1e-3


def test_a_path_that_stops_short_is_kept_whole():
    xy = np.stack([-np.linspace(0, 2, 21), np.zeros(21)], axis=1)
    out = clip_at_closest_approach(xy, np.array([-5.0, 0.3]))
    np.testing.assert_allclose(out, xy)


def test_a_target_behind_the_start_leaves_only_the_start():
    xy = np.stack([-np.linspace(0, 2, 21), np.zeros(21)], axis=1)
    out = clip_at_closest_approach(xy, np.array([1.0, 0.0]))
    np.testing.assert_allclose(out, xy[:1])


def _pull_forward_points():
    """Points 0.3 m apart (as the network's): 1.2 m straight ahead, then back and round to the
    left to a target 2 m behind and 1 m to the side; and a Bézier-like rounding of them."""
    fwd = np.stack([0.3 * np.arange(1, 5), np.zeros(4)], axis=1)
    t = np.linspace(0, 1, 12)[1:]
    back = np.stack([1.2 - 3.2 * t, 1.0 * t ** 2], axis=1)
    raw = np.concatenate([fwd, back])
    smooth = np.stack([np.linspace(0.1, raw[-1, 0], 30), np.linspace(0.0, raw[-1, 1], 30)], axis=1)
    return raw, smooth, raw[-1].copy()


def test_reverse_plans_are_the_smoothed_points_driven_in_reverse():
    raw, smooth, target = _pull_forward_points()
    plan = model_plan(raw, smooth, target, EvalConfig())
    assert not plan.read_directions and plan.yaw is None
    np.testing.assert_allclose(plan.xy[0], [0.0, 0.0])
    np.testing.assert_allclose(plan.xy[1:], smooth)  # the smoothed path ends at the target: nothing clipped
    assert [s.direction for s in split_path(plan.xy, plan.yaw, read_directions=plan.read_directions)] == [-1]


def test_path_directions_drive_raw_points_that_turn_back():
    raw, smooth, target = _pull_forward_points()
    cfg = dataclasses.replace(EvalConfig(), plan_directions="path")
    plan = model_plan(raw, smooth, target, cfg)
    assert plan.read_directions
    np.testing.assert_allclose(plan.xy, np.concatenate([np.zeros((1, 2)), raw]))  # the cusp kept, not rounded off
    assert [s.direction for s in split_path(plan.xy, None, read_directions=True)] == [1, -1]
    # points that only reverse keep their smoothing
    rev = raw[4:] - raw[4]
    plan = model_plan(rev[1:], rev[1:], rev[-1], cfg)
    np.testing.assert_allclose(plan.xy[1:], rev[1:])
    assert [s.direction for s in split_path(plan.xy, None, read_directions=True)] == [-1]
    # a turn back after the closest approach to the target is clipped away with the plan's end
    over = np.concatenate([rev[1:], rev[-1:] + [[0.3, 0.0]]])
    plan = model_plan(over, rev[1:], rev[-1], cfg)
    np.testing.assert_allclose(plan.xy[1:], rev[1:], atol=1e-9)
    assert [s.direction for s in split_path(plan.xy, None, read_directions=True)] == [-1]


def test_a_bent_plan_ends_on_the_point_with_its_headings_kept():
    # 4 m straight back along -x in 0.1 m steps; the point 0.1 m to its left at the end
    xy = np.stack([-np.linspace(0.0, 4.0, 41), np.zeros(41)], axis=1)
    out = bend_to_point(xy, np.array([-4.0, 0.1]), max_added_curvature=1.0)
    np.testing.assert_allclose(out[:, 0], xy[:, 0])  # the offset is sideways only
    np.testing.assert_allclose(out[-1], [-4.0, 0.1], atol=1e-12)
    np.testing.assert_allclose(out[20], [-2.0, 0.05], atol=1e-12)  # w(1/2) = 3/4 - 2/8 = 1/2
    np.testing.assert_allclose(out[10, 1], 0.1 * (3 / 16 - 2 / 64), atol=1e-12)  # w(1/4) = 5/32
    np.testing.assert_allclose(out[0], [0.0, 0.0])
    # both end headings kept: w'(0) = w'(1) = 0, so the first and last steps turn by O(step²)
    for a, b in ((out[0], out[1]), (out[-2], out[-1])):
        assert abs(np.arctan2(b[1] - a[1], a[0] - b[0])) < 2e-3
    # the added curvature 6 · 0.1 / 4² = 0.0375 1/m; a cap of 0.01 moves the end 0.01/0.0375 of the way
    capped = bend_to_point(xy, np.array([-4.0, 0.1]), max_added_curvature=0.01)
    np.testing.assert_allclose(capped[-1], [-4.0, 0.1 * 0.01 / 0.0375], atol=1e-12)


def test_a_plan_beside_the_target_is_clipped_then_bent_onto_it():
    t = np.linspace(0, 1, 40)
    smooth = np.stack([-6 * t, 0.8 * t ** 2], axis=1)[1:]
    target = np.array([-3.0, 0.6])
    clipped = model_plan(smooth, smooth, target, EvalConfig()).xy
    bent = model_plan(smooth, smooth, target, dataclasses.replace(EvalConfig(), bend_plan_to_target=1.0),
                      max_curvature=1.0).xy
    assert len(bent) == len(clipped)
    np.testing.assert_allclose(bent[-1], target, atol=1e-12)
    np.testing.assert_allclose(bent[0], [0.0, 0.0])
    # off (the default) leaves the clipped plan as it is
    np.testing.assert_allclose(model_plan(smooth, smooth, target, EvalConfig(), max_curvature=0.25).xy, clipped)


def _project(k, veh2cam_m, points_ego):
    """Pixel (u, v) and depth of ego points (P, 3) through one camera."""
    cam = points_ego @ veh2cam_m[:3, :3].T + veh2cam_m[:3, 3]
    uvw = cam @ k.T
    return uvw[:, :2] / uvw[:, 2:], cam[:, 2]


def test_the_mirrored_rig_sees_the_mirrored_world_in_flipped_images():
    from jparking.geometry import MIRRORED_CAMERAS, REFERENCE_CAMERA_CONFIG, camera_matrices, mirror_rig

    w = 96
    k, e, _ = camera_matrices(REFERENCE_CAMERA_CONFIG, (48, w))
    k_m, e_m = mirror_rig(k, e, w)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-8, -8, 0], [8, 8, 2], (400, 3))
    flip = np.array([1.0, -1.0, 1.0])
    for c in range(4):
        np.testing.assert_allclose(np.linalg.det(e_m[c][:3, :3]), 1.0, atol=1e-9)  # a rotation, not a reflection
        src = MIRRORED_CAMERAS[c]
        uv, z = _project(k[src], e[src], pts)
        uv_m, z_m = _project(k_m[c], e_m[c], pts * flip)
        np.testing.assert_allclose(z_m, z, atol=1e-9)
        np.testing.assert_allclose(uv_m[:, 0], w - 1 - uv[:, 0], atol=1e-6)  # the column flipped
        np.testing.assert_allclose(uv_m[:, 1], uv[:, 1], atol=1e-6)
    # mirroring twice gives the rig back
    k2, e2 = mirror_rig(k_m, e_m, w)
    np.testing.assert_allclose(k2, k, atol=1e-12)
    np.testing.assert_allclose(e2, e, atol=1e-12)


def _mirror_observation(obs):
    from jparking.eval.planners import Observation
    from jparking.geometry import MIRRORED_CAMERAS

    return Observation(obs.time_s, obs.target_ego * np.array([1.0, -1.0]),
                       np.ascontiguousarray(obs.images[list(MIRRORED_CAMERAS), :, ::-1]), None, obs.pose,
                       -obs.target_yaw_ego)


def test_mirror_averaged_plans_are_mirror_symmetric():
    """A car that sees the world mirrored, through the mirrored rig, drives the mirror image
    of the plan: exactly, for any network, with eval.mirror_average; not without it."""
    import jax

    from jparking.config import load_config
    from jparking.eval.planners import ModelPlanner, Observation
    from jparking.models import init_variables

    cfg = load_config("configs/tiny.yaml", ["eval.clip_plan_at_target=false"])
    variables = init_variables(cfg, jax.random.PRNGKey(4))
    rng = np.random.default_rng(1)
    h, w = cfg.data.image_size
    obs = [Observation(0.0, np.array([-4.0 - i, 3.0 - 2 * i]), rng.integers(0, 256, (4, h, w, 3), np.uint8), None,
                       np.zeros(3), 0.3 * i) for i in range(3)]
    mirrored = [_mirror_observation(o) for o in obs]
    flip = np.array([1.0, -1.0])

    def planners(average: bool):
        c = cfg.replace(eval=dataclasses.replace(cfg.eval, mirror_average=average))
        seen, other = ModelPlanner(c, variables, batch_size=8), ModelPlanner(c, variables, batch_size=8)
        # the second car's calibration is the first's mirrored rig (and its mirror the first's)
        other.intrinsics, other.extrinsics = seen.mirrored
        other.mirrored = (seen.intrinsics, seen.extrinsics)
        return seen, other

    seen, other = planners(True)
    plans, plans_m = seen.plan(obs), other.plan(mirrored)
    for p, q in zip(plans, plans_m):
        assert len(p.xy) > 2
        np.testing.assert_allclose(q.xy, p.xy * flip, atol=1e-5)
    seen, other = planners(False)
    gaps = [np.abs(q.xy[:min(len(p.xy), len(q.xy))] - (p.xy * flip)[:min(len(p.xy), len(q.xy))]).max()
            for p, q in zip(seen.plan(obs), other.plan(mirrored))]
    assert max(gaps) > 1e-2  # a network on its own is not mirror-symmetric
