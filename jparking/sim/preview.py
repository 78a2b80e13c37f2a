"""A picture of one simulated world: its bird's-eye view with the expert's maneuver, and the
four camera images at the start, halfway and parked.

    python -m jparking.sim.preview --seed S [--scene A|B|C] [--kind ground|underground] [--set sim.KEY=VALUE] --out FILE.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from jparking.config import SimConfig
from jparking.sim import expert, vehicle
from jparking.sim.generate import check_writable
from jparking.sim.renderer import Renderer
from jparking.sim.scene import KINDS, SCENE_TYPES, Scene, generate_scene

KIND_COLORS = {"wall": "0.45", "pillar": "0.6", "building": "0.75", "obstacle": "tab:orange"}


def draw_bev(ax, scene: Scene, path: np.ndarray | None, sim_cfg: SimConfig) -> None:
    """Slots, obstacles, the target and the path with the car's footprint along it."""
    from matplotlib.patches import Polygon

    for sl in scene.slots:
        c = sl.corners
        ax.plot(*np.vstack([c[1], c[0], c[3], c[2]]).T, color=scene.line_color, lw=1)
    t = scene.target.corners
    ax.add_patch(Polygon(t, closed=True, facecolor=(0.2, 0.8, 0.2, 0.25), edgecolor="g", lw=1.5))
    for b in scene.obstacles:
        if b.kind in ("car_cabin", "wheels"):
            continue
        color = tuple(b.color) if b.kind == "car_body" else KIND_COLORS.get(b.kind, "0.5")
        ax.add_patch(Polygon(b.corners, closed=True, facecolor=color, edgecolor="k", lw=0.5))
    if path is not None:
        ax.plot(path[:, 0], path[:, 1], "r-", lw=1.5, label="expert (reverse)")
        for p in path[:: max(len(path) // 6, 1)].tolist() + [path[-1].tolist()]:
            fp = vehicle.footprint(*p, sim_cfg)
            ax.add_patch(Polygon(fp, closed=True, fill=False, edgecolor="r", lw=0.6, alpha=0.7))
        ax.plot(*path[0, :2], "ro")
    x, y, _ = scene.target_pose(sim_cfg)
    ax.set_xlim(x - 14, x + 14)
    ax.set_ylim(-scene.aisle_width / 2 - scene.target.depth - 2, scene.aisle_width / 2 + scene.target.depth + 2)
    ax.set_aspect("equal")
    ax.set_facecolor(tuple(np.asarray(scene.ground_color) * 0.9 + 0.1))
    ax.set_title(f"seed {scene.seed}: scene {scene.scene_type}, {scene.kind}"
                 + (f", {scene.feature}" if scene.feature else ""), fontsize=9)
    ax.tick_params(labelsize=7)


def preview(seed: int, scene_type: str, out: Path, kind: str | None = None, sim_cfg: SimConfig | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sim_cfg = sim_cfg or SimConfig()
    scene = generate_scene(seed, scene_type, sim_cfg, kind=kind)
    rng = np.random.default_rng(seed)
    path = None
    for _ in range(30):
        path = expert.plan_reverse_in(scene, expert.sample_start(scene, rng, sim_cfg), sim_cfg, rng=rng)
        if path is not None:
            break
    renderer = Renderer(scene, render_size=sim_cfg.render_size)
    poses = [path[0], path[len(path) // 2], path[-1]] if path is not None else [scene.target_pose(sim_cfg)]
    fig = plt.figure(figsize=(16, 2.3 * len(poses) + 0.4), dpi=110)
    grid = fig.add_gridspec(len(poses), 5, width_ratios=[2.2, 1, 1, 1, 1], wspace=0.04, hspace=0.12)
    draw_bev(fig.add_subplot(grid[:, 0]), scene, path, sim_cfg)
    names = ("front", "left", "right", "rear")
    labels = ("start", "halfway", "parked") if len(poses) == 3 else ("parked",)
    for r, (pose, label) in enumerate(zip(poses, labels)):
        imgs = renderer.render(pose)
        for c in range(4):
            ax = fig.add_subplot(grid[r, 1 + c])
            ax.imshow(imgs[c])
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(names[c], fontsize=9)
            if c == 0:
                ax.set_ylabel(label, fontsize=9)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jparking.sim.preview", description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--scene", default="A", choices=SCENE_TYPES, help="scene type")
    p.add_argument("--kind", choices=KINDS, help="ground lot or underground garage (default: drawn)")
    p.add_argument("--out", type=Path, required=True, help="PNG file to write")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config default for the lot, e.g. sim.slot_lean_deg=20")
    args = p.parse_args(argv)
    if args.out.suffix.lower() != ".png":
        p.error(f"argument --out: expected a .png file, got {args.out}")
    check_writable(p, "--out", args.out.parent)
    from jparking.config import ConfigError, load_config
    try:
        sim_cfg = load_config(None, args.set).sim
    except ConfigError as e:
        p.error(f"argument --set: {e}")
    print(preview(args.seed, args.scene, args.out, args.kind, sim_cfg))
    return 0


if __name__ == "__main__":
    sys.exit(main())
