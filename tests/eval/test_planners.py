"""The model planner's clipping of a plan at the target (`eval.clip_plan_at_target`)."""

import numpy as np

from jparking.eval.planners import clip_at_closest_approach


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
