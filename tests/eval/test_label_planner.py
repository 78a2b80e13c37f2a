"""The label planner: the oracle's path in the form of a training sample's label (the points the
reader makes of a task the oracle wrote), driven as the network's plans are."""

from pathlib import Path

import numpy as np

from jparking import tokens
from jparking.config import load_config
from jparking.data.reader import read_task
from jparking.eval.closed_loop import make_episodes, resolve_episode, run_episodes
from jparking.eval.metrics import closed_loop_metrics
from jparking.eval.planners import LabelPlanner, Observation
from jparking.geometry import se2_to_ego
from jparking.sim.expert import expert_sim_config, plan_maneuver
from jparking.sim.generate import write_task_folder

REPO = Path(__file__).resolve().parents[2]
CFG = load_config(REPO / "configs" / "tiny.yaml", ["sim.render_size=[96, 54]"])


def test_label_points_are_the_readers_label_of_the_oracles_task(tmp_path):
    """From an episode's start pose: the oracle's maneuver written as a task (as a closed-loop
    learning round writes its labels: frames every expert_speed / record_hz metres from that
    pose) and read back by the reader gives, for its first frame, the points the planner plans."""
    planner = LabelPlanner(CFG)
    d = CFG.data
    for spec in make_episodes(CFG, 3, ("A", "B", "C"), split="val"):
        scene, start, _ = resolve_episode(spec, CFG)
        man = plan_maneuver(scene, start, expert_sim_config(CFG.sim))
        frames = man.sample(CFG.sim.expert_speed / CFG.sim.record_hz)
        frames[0] = start
        task = write_task_folder(tmp_path, f"ep{spec.index}", scene, start, man, frames, CFG.sim, {})
        samples, skips = read_task(task, d)
        assert not skips
        label = samples[0]
        want, n = tokens.sequence_to_points(label.tokens, token_nums=d.token_nums, xy_max=d.xy_max)
        got = planner.label_points(scene, start)
        assert len(got) == n == label.num_points
        # the same tokens up to a bin where a coordinate lies on a bin's edge
        np.testing.assert_allclose(got, want, atol=2 * d.xy_max / (d.token_nums - 1) + 1e-6)
        # the last point is the parked pose, within a bin
        parked = se2_to_ego(start, np.asarray(scene.target_pose(), np.float64)[:2])
        if n < d.num_points:
            np.testing.assert_allclose(got[-1], parked, atol=2 * 2 * d.xy_max / (d.token_nums - 1))


def test_its_plan_is_the_bezier_curve_through_the_label_clipped_at_the_target():
    planner = LabelPlanner(CFG)
    spec = make_episodes(CFG, 1, ("B",), split="val")[0]
    scene, start, _ = resolve_episode(spec, CFG)
    target = se2_to_ego(start, np.asarray(scene.target_pose(), np.float64)[:2])
    obs = Observation(time_s=0.0, target_ego=target, images=None, scene=scene, pose=start)
    plan = planner.plan([obs])[0]
    raw = planner.label_points(scene, start)
    np.testing.assert_allclose(plan.raw_xy, raw)
    assert plan.yaw is None  # driven in reverse, as the network's plans
    np.testing.assert_allclose(plan.xy[0], [0.0, 0.0])  # from the car
    # every point of the driven path lies within the control points' convex hull's bounding box
    lo, hi = np.minimum(raw.min(0), 0.0), np.maximum(raw.max(0), 0.0)
    assert np.all(plan.xy >= lo - 1e-9) and np.all(plan.xy <= hi + 1e-9)
    # ends where it passes closest to the target: no point of the path is closer
    ends = np.linalg.norm(plan.xy - target, axis=1)
    assert ends[-1] <= ends.min() + 1e-9


def test_a_network_that_predicted_its_labels_exactly_parks():
    """Closed loop on held-out episodes of every scene: the label form of the oracle's path,
    Bézier-smoothed and driven in reverse like a model plan, parks (nearly) as the oracle does."""
    specs = make_episodes(CFG, 21, ("A", "B", "C"))
    results = run_episodes(specs, LabelPlanner(CFG), CFG)
    m = closed_loop_metrics([r.outcome for r in results])
    failures = [(r.spec.index, r.outcome.outcome) for r in results if r.outcome.outcome != "success"]
    assert m["psr"] >= 90.0, failures
    assert m["ape_m"] < 0.15
