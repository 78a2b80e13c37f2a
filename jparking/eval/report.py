"""Evaluation report: report.json, report.md (the paper's Table I, and Table II with open-loop
metrics), one BEV plot per outcome class and a GIF of a few episodes.

report.json:
    {"meta": {...planner, checkpoint, seed, config, ablation, blind_check...},
     "overall": {psr, nsr, pvr, collision_rate, timeout_rate, ape_m, aoe_deg, apt_s, aps, episodes,
                 psr_ci, nsr_ci, pvr_ci, collision_rate_ci, timeout_rate_ci},
     "scenes": {"A": {...same keys...}, ...},
     "open_loop": {"l2", "hausdorff", "fourier", "samples"}          (with --open-loop)
     "episodes": [{index, scene, scene_seed, outcome, time_s, lateral_m, longitudinal_m, yaw_deg}],
     "blind": {"ablation", "overall", "scenes", "episodes"}          (with --blind-check)
     "sighted_minus_blind": {"episodes", "overall": {rate: cell}, "scenes": {scene: {rate: cell}}}}
Rates and their 95% Wilson intervals (<rate>_ci: [lo, hi]) are percentages; a cell of
sighted_minus_blind is {sighted, blind, diff, ci, sighted_only, blind_only, n}
(compare.paired_rates: diff and ci in points). NaN (no success to average) is written as null.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from jparking.config import Config
from jparking.eval.closed_loop import EpisodeResult
from jparking.eval.compare import difference_table, paired_rates
from jparking.eval.metrics import OUTCOMES, RATES, metrics_by_scene

COLUMNS = (("psr", "PSR (%)", 1), ("nsr", "NSR (%)", 1), ("pvr", "PVR (%)", 1),
           ("collision_rate", "Collision (%)", 1), ("timeout_rate", "Time-out (%)", 1),
           ("ape_m", "APE (m)", 3), ("aoe_deg", "AOE (°)", 2), ("apt_s", "APT (s)", 1),
           ("aps", "APS", 1), ("episodes", "Episodes", 0))


def current_report(out_dir: str | Path, key: str, stamp: dict) -> dict | None:
    """`out_dir`/report.json when its meta[`key`] equals `stamp` (the checkpoint and closed-loop
    settings a command evaluates with), else None: the command evaluates again. The quickstart and
    train.replicate stamp their reports this way, so a resumed command redoes only what changed."""
    done = Path(out_dir) / "report.json"
    if not done.is_file():
        return None
    report = json.loads(done.read_text())
    return report if report.get("meta", {}).get(key) == stamp else None


def _clean(x):
    """NaN/inf -> None and numpy scalars -> Python, recursively (strict JSON)."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _groups(results: Sequence[EpisodeResult], cfg: Config) -> tuple[dict, dict]:
    e = cfg.eval
    groups = metrics_by_scene([r.outcome for r in results], max_lateral=e.max_lateral_error,
                              max_longitudinal=e.max_longitudinal_error, max_yaw_deg=e.max_yaw_error_deg)
    overall = groups.pop("overall")
    return overall, groups


def _rows(results: Sequence[EpisodeResult]) -> list[dict]:
    return [{"index": r.spec.index, "scene_seed": r.scene["seed"], **r.outcome.to_dict()} for r in results]


def build_report(results: Sequence[EpisodeResult], cfg: Config, meta: dict,
                 open_loop: dict | None = None, blind: Sequence[EpisodeResult] | None = None) -> dict:
    """The report dict (module docstring) from episode results; `blind`: the same episodes run
    with the cameras ablated (their EpisodeSpec.ablation), for the blind figures and the paired
    difference sighted − blind."""
    overall, groups = _groups(results, cfg)
    report = {"meta": meta, "overall": overall, "scenes": groups}
    if open_loop is not None:
        report["open_loop"] = open_loop
    report["episodes"] = _rows(results)
    if blind:
        ablations = sorted({r.spec.ablation for r in blind})
        if len(ablations) != 1 or ablations[0] == "none":
            raise ValueError(f"blind results: expected episodes of one camera ablation, got {ablations}")
        b_overall, b_groups = _groups(blind, cfg)
        report["blind"] = {"ablation": ablations[0], "overall": b_overall, "scenes": b_groups,
                           "episodes": _rows(blind)}
        report["sighted_minus_blind"] = paired_rates(report["blind"]["episodes"], report["episodes"],
                                                     "blind", "sighted", "the blind episodes",
                                                     "the sighted episodes")
    return _clean(report)


def _fmt(value, digits: int, ci=None) -> str:
    if value is None:
        return "–"
    text = f"{value:.{digits}f}" if digits else f"{int(value)}"
    if ci is not None:
        text += f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
    return text


ABLATION_WORDS = {"blank": "blank images (every pixel 0)",
                  "sky": "the sky rig (every camera pitched to -85°, looking up)",
                  "other-lot": "another lot (its expert maneuver's views, as far along as the car has driven)"}
RATE_KEYS = {r for r, _ in RATES}


def _table_one(overall: dict, scenes: dict) -> list[str]:
    lines = ["| Scene | " + " | ".join(c[1] for c in COLUMNS) + " |", "|---|" + "---:|" * len(COLUMNS)]
    for name, m in list(scenes.items()) + [("**Avg**", overall)]:
        cells = [_fmt(m.get(k), d, m.get(f"{k}_ci") if k in RATE_KEYS else None) for k, _, d in COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def markdown(report: dict) -> str:
    """report.md: Table I by scene, the rates with their 95% intervals (and Table II-style
    open-loop metrics, the blind Table I and sighted − blind when present)."""
    meta = report["meta"]
    lines = [f"# Closed-loop evaluation: {meta.get('planner', '?')} planner", ""]
    for key in ("checkpoint", "config", "split", "seed", "episodes", "scenes", "timeout_s", "rig", "calibration"):
        if meta.get(key) is not None:
            lines.append(f"- {key}: {meta[key]}")
    ablation = meta.get("ablation") or "none"
    if ablation != "none":
        lines.append(f"- cameras ablated: {ABLATION_WORDS.get(ablation, ablation)} (every figure below is blind)")
    lines += ["", "## Table I: closed loop by scene", "", *_table_one(report["overall"], report["scenes"]),
              "", "PSR success, NSR stopped outside the target slot, PVR stopped in the slot beyond a "
              "tolerance; each rate with its 95% Wilson interval in brackets; APE/AOE/APT over successes; "
              "APS 0–100 (docs/metrics.md).", ""]
    if "blind" in report:
        blind, diff = report["blind"], report["sighted_minus_blind"]
        words = ABLATION_WORDS.get(blind["ablation"], blind["ablation"])
        psr = diff["overall"]["psr"]
        ci = "" if psr["ci"] is None else f" [{psr['ci'][0]:+.1f}, {psr['ci'][1]:+.1f}]"
        lines += [f"## Table I, blind: the same episodes, the cameras showing {words}", "",
                  *_table_one(blind["overall"], blind["scenes"]), "",
                  "## What the cameras are worth: sighted − blind on the same episodes", "",
                  f"PSR sighted − blind: {psr['diff']:+.1f} points{ci} over {diff['episodes']} episodes "
                  f"({psr['sighted_only']} parked only sighted, {psr['blind_only']} only blind).", "",
                  *difference_table(diff, "blind", "sighted"), "",
                  "Differences in percentage points with their 95% interval for paired proportions "
                  "(docs/metrics.md); 'only' columns: episodes the rate counts in one run and not the other.", ""]
    if "open_loop" in report:
        ol = report["open_loop"]
        lines += ["## Table II: open loop on the validation split", "",
                  "| Method | L2 (m) | Hausdorff (m) | Fourier | Samples |", "|---|---:|---:|---:|---:|",
                  f"| {meta.get('planner', 'model')} | {_fmt(ol.get('l2'), 3)} | {_fmt(ol.get('hausdorff'), 3)} "
                  f"| {_fmt(ol.get('fourier'), 2)} | {_fmt(ol.get('samples'), 0)} |", ""]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# Plots
# ----------------------------------------------------------------------------------------------


def _box_corners(center, yaw: float, length: float, width: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * (length / 2, width / 2)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center)[:2]


def draw_bev(ax, result: EpisodeResult, cfg: Config, expert_path: np.ndarray | None = None,
             upto: float | None = None, car_pose: np.ndarray | None = None, legend: bool = True) -> None:
    """Bird's-eye view of an episode on a matplotlib axis: slots (target in green), obstacles,
    the expert's path from the start, the plans, the driven path and the car. `upto` limits
    plans and the driven path to that time (animation frames)."""
    from matplotlib.patches import Polygon

    from jparking.sim.scene import Scene
    from jparking.sim.vehicle import footprint

    scene = Scene.from_dict(result.scene)
    for slot in scene.slots:
        ax.add_patch(Polygon(np.asarray(slot.corners), closed=True, fill=False, ec="0.6", lw=0.8))
    ax.add_patch(Polygon(np.asarray(scene.target.corners), closed=True, fc=(0.2, 0.8, 0.2, 0.25),
                         ec="green", lw=1.5, label="target slot"))
    for box in scene.obstacles:
        ax.add_patch(Polygon(_box_corners(box.center, box.yaw, box.length, box.width), closed=True,
                             fc="0.35", ec="0.1", lw=0.5))
    if expert_path is not None and len(expert_path):
        ax.plot(expert_path[:, 0], expert_path[:, 1], "--", color="tab:green", lw=1.2, label="expert", zorder=4)
    plans = [p for t, p in result.plans if upto is None or t <= upto + 1e-9]
    for k, p in enumerate(plans):
        last = k == len(plans) - 1
        ax.plot(p[:, 0], p[:, 1], "-", color="tab:orange", lw=1.5 if last else 0.6, alpha=1.0 if last else 0.35,
                label="planned" if last else None)
    driven = result.driven
    if upto is not None:
        n = max(int(round(upto * 10.0)) + 1, 1)  # the trace is at TRACE_HZ = 10
        driven = driven[:n]
    ax.plot(driven[:, 0], driven[:, 1], "-", color="tab:blue", lw=1.8, label="driven", zorder=3)
    pose = driven[-1] if car_pose is None else car_pose
    ax.add_patch(Polygon(np.asarray(footprint(pose[0], pose[1], pose[2], cfg.sim)), closed=True, fill=False,
                         ec="tab:blue", lw=1.2))
    ax.add_patch(Polygon(np.asarray(footprint(*result.start, cfg.sim)), closed=True, fill=False,
                         ec="tab:blue", ls=":", lw=0.8))
    pts = np.concatenate([driven[:, :2], np.asarray(scene.target.corners)] + [p for _, p in result.plans[:1]])
    lo, hi = pts.min(0) - 4.0, pts.max(0) + 4.0
    span = max(hi - lo) / 2
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[1] - span, mid[1] + span)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)
    if legend:
        ax.legend(loc="upper right", fontsize=6)


def plot_outcomes(results: Sequence[EpisodeResult], cfg: Config, out_dir: Path) -> list[Path]:
    """bev_<outcome>.png for the first episode of each outcome class present."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for cls in OUTCOMES:
        r = next((r for r in results if r.outcome.outcome == cls), None)
        if r is None:
            continue
        fig, ax = plt.subplots(figsize=(6, 6), dpi=110)
        draw_bev(ax, r, cfg, r.expert_path)
        o = r.outcome
        ax.set_title(f"{cls}: episode {r.spec.index}, scene {o.scene}, t={o.time_s:.1f} s\n"
                     f"lat {o.lateral_m:+.2f} m, lon {o.longitudinal_m:+.2f} m, yaw {o.yaw_deg:+.1f}°", fontsize=8)
        path = out_dir / f"bev_{cls}.png"
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def write_gif(results: Sequence[EpisodeResult], cfg: Config, path: Path, fps: float = 4.0) -> Path | None:
    """An animation of the episodes with recorded frames: the four cameras (front, left /
    right, rear) beside the BEV at that moment."""
    import cv2
    import imageio.v2 as imageio
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_frames = [r for r in results if r.frames]
    if not with_frames:
        return None
    out = []
    for r in with_frames:
        for t, pose, images in r.frames:
            h, w = images.shape[1:3]
            images = images.copy()
            for im, name in zip(images, ("front", "left", "right", "rear")):
                cv2.putText(im, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
            grid = np.concatenate([np.concatenate([images[0], images[1]], 1),
                                   np.concatenate([images[2], images[3]], 1)], 0)  # (2h, 2w, 3)
            fig = plt.figure(figsize=(2 * h / 100, 2 * h / 100), dpi=100)
            ax = fig.add_axes((0.08, 0.06, 0.9, 0.86))
            draw_bev(ax, r, cfg, r.expert_path, upto=t, car_pose=pose, legend=False)
            ax.set_title(f"ep {r.spec.index} ({r.outcome.scene}) t={t:4.1f}s → {r.outcome.outcome}", fontsize=6)
            fig.canvas.draw()
            bev = np.asarray(fig.canvas.buffer_rgba())[..., :3]
            plt.close(fig)
            if bev.shape[0] != grid.shape[0]:
                bev = cv2.resize(bev, (int(bev.shape[1] * grid.shape[0] / bev.shape[0]), grid.shape[0]))
            out.append(np.concatenate([grid, bev], 1))
    imageio.mimsave(path, out, duration=1.0 / fps, loop=0)
    return path


def write_report(report: dict, results: Sequence[EpisodeResult], cfg: Config, out_dir: str | Path,
                 gif: bool = True) -> dict[str, Path]:
    """Write report.json, report.md, bev_<outcome>.png and episodes.gif into out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"json": out_dir / "report.json", "md": out_dir / "report.md"}
    files["json"].write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    files["md"].write_text(markdown(report))
    for p in plot_outcomes(results, cfg, out_dir):
        files[p.stem] = p
    if gif:
        g = write_gif(results, cfg, out_dir / "episodes.gif")
        if g is not None:
            files["gif"] = g
    return files
