"""What moves the network: how far its camera BEV, its encoded camera map, the fused map the
decoder reads and its plan move when the images change, against when the target moves.

    python -m jparking.eval.sensitivity --workdir runs/NAME [--checkpoint best] [--episodes 16]
        [--split val] [--seed 5] [--out DIR] [--set section.key=value ...]

The views are the start poses of `episodes` evaluation episodes (`closed_loop.make_episodes`,
the lots and starts `evaluate.py` drives from), each rendered as the car's cameras see it. Each
perturbation changes one input of all of them at once:

    sky          every camera pitched to look at the sky (the rig of `--blind-check sky`)
    other lot    the images of the next episode's lot (the views rolled by one): real views of a
                 parking lot, the wrong one
    target 1 m   the target moved 1 m to the car's left, the images unchanged: the scale the
                 others are read against

and for each the relative change ‖a′ − a‖ / ‖a‖ (over the whole batch) of the lift-splat's
camera BEV, of the camera path's encoded map (before fusion), and of the fused map, and how far
the greedy plan moves: the mean distance between matching points and the median distance between
the plans' last points (m). A network whose fused map moves a few percent when it is shown
another lot, where a 1 m move of the target moves it tens of percent, plans from the target
alone whatever its camera path computes (docs/metrics.md, "What moves the network").
Writes sensitivity.json and sensitivity.md into --out.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from jparking.config import Config
from jparking.errors import UserError

PERTURBATIONS = ("sky", "other lot", "target 1 m")
MAPS = ("camera BEV", "encoded camera map", "fused map")
# The target's move of the "target 1 m" perturbation: 1 m towards the car's left (ego y).
TARGET_SHIFT = (0.0, 1.0)


def relative_change(a: np.ndarray, b: np.ndarray) -> float:
    """‖b − a‖ / ‖a‖ over all elements (Frobenius norms); inf where a is all zeros and b is not."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    num, den = float(np.linalg.norm(b - a)), float(np.linalg.norm(a))
    return num / den if den > 0 else (0.0 if num == 0 else float("inf"))


def render_views(cfg: Config, episodes: int, seed: int, split: str) -> dict[str, np.ndarray]:
    """{'images' (B, 4, H, W, 3) uint8 resized as the network reads them, 'sky' the same poses
    with the sky rig, 'target' (B, 2) float32 ego metres} at the start of `episodes` episodes."""
    from jparking.data.transforms import resize_images
    from jparking.eval.closed_loop import make_episodes, resolve_episode, sky_camera_config
    from jparking.geometry import load_camera_config, se2_to_ego
    from jparking.sim.renderer import Renderer
    from jparking.sim.rig import render_size_for

    rig = load_camera_config(cfg.sim.camera_config)
    size = render_size_for(rig, cfg.sim.render_size)
    images, sky, target = [], [], []
    for spec in make_episodes(cfg, episodes, seed=seed, split=split):
        scene, start, _ = resolve_episode(spec, cfg)
        images.append(resize_images(Renderer(scene, rig, render_size=size).render(start), cfg.data))
        sky.append(resize_images(Renderer(scene, sky_camera_config(rig), render_size=size).render(start), cfg.data))
        target.append(se2_to_ego(start, np.asarray(scene.target_pose(), np.float64)[:2]))
    return {"images": np.stack(images), "sky": np.stack(sky), "target": np.stack(target).astype(np.float32)}


def sensitivity(cfg: Config, variables, views: dict[str, np.ndarray]) -> dict:
    """{perturbation: {map: relative change, 'plan points moved (m)': mean, 'plan end moved
    (m)': median}} for PERTURBATIONS on `views` (`render_views`)."""
    import jax
    import jax.numpy as jnp

    from jparking.eval.planners import ModelPlanner
    from jparking.models import ParkingModel

    if cfg.model.decoder_method != "transformer":
        raise UserError(f"model.decoder_method = {cfg.model.decoder_method!r}: expected 'transformer' "
                        "(the planner of evaluate.py)")
    images, target = views["images"], views["target"]
    b = images.shape[0]
    if b < 2:
        raise UserError(f"{b} view: expected two or more (the other-lot perturbation shows each view the next one's images)")
    planner = ModelPlanner(cfg, variables, batch_size=b)
    k = np.broadcast_to(planner.intrinsics, (b, *planner.intrinsics.shape))
    e = np.broadcast_to(planner.extrinsics, (b, *planner.extrinsics.shape))
    model = ParkingModel(cfg)
    encode = jax.jit(lambda v, im, t: model.apply(v, im, k, e, t, False, method=ParkingModel.encode_with_bev))

    def run(im, tgt):
        fused, bev, _, cam, _ = encode(planner.variables, jnp.asarray(im), jnp.asarray(tgt))
        maps = dict(zip(MAPS, (np.asarray(bev), np.asarray(cam), np.asarray(fused))))
        return maps, planner.plan_arrays(im, tgt)["points"]

    base_maps, base_plan = run(images, target)
    inputs = {"sky": (views["sky"], target), "other lot": (np.roll(images, 1, axis=0), target),
              "target 1 m": (images, target + np.asarray(TARGET_SHIFT, np.float32))}
    out = {}
    for name in PERTURBATIONS:
        maps, plan = run(*inputs[name])
        row = {m: relative_change(base_maps[m], maps[m]) for m in MAPS}
        moved = np.linalg.norm(plan - base_plan, axis=-1)  # (B, P) m
        row["plan points moved (m)"] = float(np.mean(moved))
        row["plan end moved (m)"] = float(np.median(moved[:, -1]))
        out[name] = row
    return out


def markdown(result: dict, title: str) -> str:
    cols = [*MAPS, "plan points moved (m)", "plan end moved (m)"]
    lines = [f"# What moves the network: {title}", "",
             "| perturbation | " + " | ".join(cols) + " |", "| --- |" + " ---: |" * len(cols)]
    for name in PERTURBATIONS:
        row = result["perturbations"][name]
        lines.append(f"| {name} | " + " | ".join(f"{row[c]:.3f}" for c in cols) + " |")
    lines += ["", f"{result['views']} views: the starts of the {result['split']} episodes from seed {result['seed']}. "
              "Map columns: relative change ‖a′ − a‖ / ‖a‖ (docs/metrics.md).", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    from jparking.eval.compare import show_and_write
    from jparking.train.checkpoint import load_for_inference

    ap = argparse.ArgumentParser(prog="python -m jparking.eval.sensitivity", description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", required=True, help="run directory of train.py")
    ap.add_argument("--checkpoint", default="best", help="best, latest or a checkpoint step directory")
    ap.add_argument("--episodes", type=int, default=16, help="views: the starts of this many episodes (default 16)")
    ap.add_argument("--split", default="val", choices=("val", "test"), help="the episodes' worlds (default val)")
    ap.add_argument("--seed", type=int, help="seed of the first episode (default: eval.seed)")
    ap.add_argument("--out", help="directory to write sensitivity.json and sensitivity.md into")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = ap.parse_args(argv)
    try:
        if args.episodes < 2:
            raise UserError(f"--episodes {args.episodes}: expected 2 or more (the other-lot perturbation shows each "
                            "view the next one's images)")
        cfg, variables = load_for_inference(args.workdir, args.checkpoint, overrides=args.overrides)
        seed = cfg.eval.seed if args.seed is None else args.seed
        views = render_views(cfg, args.episodes, seed, args.split)
        result = {"workdir": str(args.workdir), "checkpoint": args.checkpoint, "split": args.split, "seed": seed,
                  "views": int(views["images"].shape[0]), "perturbations": sensitivity(cfg, variables, views)}
    except (FileNotFoundError, UserError) as e:
        print(f"sensitivity: error: {e}", file=sys.stderr)
        return 2
    show_and_write(result, markdown(result, f"{args.workdir} ({args.checkpoint})"), args.out, "sensitivity")
    return 0


if __name__ == "__main__":
    sys.exit(main())
