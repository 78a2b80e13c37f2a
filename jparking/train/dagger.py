"""Closed-loop learning by DAgger: train, drive, let the oracle label where the policy went, repeat.

    python -m jparking.train.dagger --config configs/quickstart.yaml --workdir runs/dagger
    python -m jparking.train.dagger --workdir runs/dagger --rounds 4      # continue for more rounds

A policy trained on the expert's own states only (behaviour cloning) never sees the states its
own errors lead to, and in closed loop those errors compound. DAgger (Ross, Gordon and Bagnell,
AISTATS 2011) closes that gap: each round drives the current policy in closed loop, asks the
oracle what it should have done from every state it visited, adds those answers to the data and
trains again. Here one round k >= 1 is

    roll out    the checkpoint of round k-1 (its best, or its interpolation below) on
                `dagger.rollout_episodes` training-split worlds (seed dagger.seed + k; lots of the
                "train" seed space, which no validation or evaluation lot can have), with
                beta-mixing (`dagger.beta`): a re-plan is the oracle's with probability
                beta·beta_decay^(k-1)
    label       `dagger.states_per_episode` (`states_per_failed_episode` for a roll-out that did
                not park) of the states the car was in when it re-planned,
                each with the oracle's maneuver from exactly that pose (the simulator's
                reverse-in planner, which knows the lot); a state the oracle cannot plan from,
                one in collision, or one whose maneuver is shorter than dagger.min_maneuver_m
                is skipped and counted by reason
    aggregate   every labelled state becomes one task of the reference layout under
                <workdir>/data/train/scene_<S>/dagger_r<k>_e<episode>_s<j>_<side>/, rendered
                like every generated task (first frame: the visited pose; last: the parked pose),
                so the reader, the inspector and the reference's loader read it unchanged
    fine-tune   `dagger.epochs_per_round` epochs over the whole aggregate (the base data and
                every round's tasks) in <workdir>/round_<k>/, warm-started from round k-1's
                checkpoint with a fresh optimiser at dagger.lr_scale × train.learning_rate
    interpolate with dagger.interpolate = a < 1: (1 - a)·start + a·the new best checkpoint,
                written to <workdir>/round_<k>/interpolated_<a>/, then stands for round k
    evaluate    the round's checkpoint in closed loop on `dagger.eval_episodes`
                validation-split worlds (seed dagger.eval_seed; never the seeds of evaluate.py)

Round 0 is the plain training run of the config (<workdir>/round_00/) on the generated base
data, evaluated the same way. Each stage leaves a file behind when it is complete (rollouts.json,
labels.json, the run's final checkpoint, eval/report.json), so a killed run resumes at the stage
it was in: the roll-outs are redone, the labelling skips the tasks already written (each is
written whole or not at all), training resumes from its latest checkpoint with the same data
order, and the dataset is the same as without the kill. A round's evaluation is made with the
command's closed-loop settings (eval.*, dagger.eval_episodes / eval_seed) and made again when a
resumed run changes them. <workdir>/metrics.jsonl holds one line
per finished round and <workdir>/dagger.png plots PSR and collision rate per round with their
95% intervals. The last round's run directory is an ordinary run: `python evaluate.py
--workdir <workdir>/round_<R>` evaluates its best checkpoint on the held-out evaluation worlds,
and `--checkpoint <workdir>/round_<R>/interpolated_<a>` its interpolation.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from jparking.config import Config, command_config, save_config
from jparking.errors import UserError

log = logging.getLogger("jparking.dagger")

SKIP_REASONS = ("in collision", "no oracle maneuver", "maneuver too short")


class Interrupted(RuntimeError):
    """A stage was stopped by SIGTERM/SIGINT after saving what it had."""


def round_dir(workdir: Path, k: int) -> Path:
    return Path(workdir) / f"round_{k:02d}"


def round_checkpoint(cfg: Config, workdir: Path, k: int) -> Path:
    """The checkpoint step directory that stands for round k: its best checkpoint, or for k >= 1
    with dagger.interpolate < 1 its interpolation with its start (`interpolate_round`)."""
    from jparking.train.checkpoint import resolve_checkpoint

    if k >= 1 and cfg.dagger.interpolate < 1.0:
        # named by a, so that a report or evaluation stamped with the path is of one a only
        return (round_dir(workdir, k) / f"interpolated_{cfg.dagger.interpolate:g}").absolute()
    return resolve_checkpoint(round_dir(workdir, k), "best")


def interpolate_round(cfg: Config, workdir: Path, k: int) -> Path:
    """The checkpoint step directory that stands for round k (`round_checkpoint`), written first
    when it is an interpolation: (1 − a)·start + a·fine-tuned (a = dagger.interpolate, every
    array of params and batch_stats; start: round k−1's checkpoint) to round_<k>/interpolated_<a>/
    unless it is there from the same a and checkpoints. Written beside and renamed into place,
    so a kill leaves the old one or none."""
    import shutil

    import jax
    import orbax.checkpoint as ocp

    from jparking.train.checkpoint import resolve_checkpoint

    out = round_checkpoint(cfg, workdir, k)
    if k == 0 or cfg.dagger.interpolate >= 1.0:
        return out
    a = cfg.dagger.interpolate
    start, tuned = round_checkpoint(cfg, workdir, k - 1), resolve_checkpoint(round_dir(workdir, k), "best")
    stamp = {"interpolate": a, "start": str(start), "fine_tuned": str(tuned)}
    done = out / "INTERPOLATED.json"
    if done.is_file() and json.loads(done.read_text()) == stamp:
        return out
    ckptr = ocp.StandardCheckpointer()
    try:
        v0, v1 = (ckptr.restore(Path(d) / "variables") for d in (start, tuned))
        shapes = [jax.tree.map(np.shape, v) for v in (v0, v1)]
        if shapes[0] != shapes[1]:
            raise UserError(f"dagger.interpolate: {start} and {tuned} are checkpoints of different "
                            "networks (their arrays' names or shapes differ); a round fine-tunes its "
                            "start, so both must be of this workdir's model config")
        mixed = jax.tree.map(lambda x, y: ((1.0 - a) * np.asarray(x, np.float64) + a * np.asarray(y, np.float64))
                             .astype(np.asarray(y).dtype), v0, v1)
        tmp = out.with_name(out.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        ckptr.save(tmp / "variables", mixed)
        ckptr.wait_until_finished()
    finally:
        ckptr.close()
    _write_json(tmp / "INTERPOLATED.json", stamp)
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


def round_config(cfg: Config, k: int, data_dir: Path) -> Config:
    """The training config of round k: round 0 is `cfg` itself; later rounds fine-tune."""
    data = replace(cfg.data, data_dir=str(Path(data_dir).absolute()))
    if k == 0:
        return cfg.replace(data=data)
    d = cfg.dagger
    train = replace(cfg.train, epochs=d.epochs_per_round, learning_rate=cfg.train.learning_rate * d.lr_scale,
                    val_every_epochs=d.epochs_per_round)
    return cfg.replace(data=data, train=train)


def beta_of_round(cfg: Config, k: int) -> float:
    """The probability that a re-plan of round k's roll-outs is the oracle's."""
    return cfg.dagger.beta * cfg.dagger.beta_decay ** (k - 1) if k >= 1 else 0.0


# ----------------------------------------------------------------------------------------------
# Roll out
# ----------------------------------------------------------------------------------------------


class MixedPlanner:
    """beta-mixing: each re-plan is the oracle's with probability `beta`, else the policy's.
    The draw is a function of (seed, the lot, the time), so a roll-out is reproducible."""

    def __init__(self, policy, oracle, beta: float, seed: int):
        self.policy, self.oracle, self.beta, self.seed = policy, oracle, float(beta), int(seed)
        self.needs_images = policy.needs_images
        self.name = f"{policy.name}+{oracle.name}"

    def plan(self, observations):
        if self.beta <= 0.0:
            return self.policy.plan(observations)
        pick = [np.random.default_rng([self.seed, int(o.scene.seed), int(round(o.time_s * 1000))]).random() < self.beta
                for o in observations]
        own = self.policy.plan([o for o, p in zip(observations, pick) if not p])
        expert = self.oracle.plan([o for o, p in zip(observations, pick) if p])
        return [expert.pop(0) if p else own.pop(0) for p in pick]


def policy_planner(cfg: Config, variables, k: int) -> MixedPlanner:
    """Round k's driver: the network `variables`, beta-mixed with the oracle."""
    from jparking.eval.evaluate import MODEL_CHUNK
    from jparking.eval.planners import ExpertPlanner, ModelPlanner

    return MixedPlanner(ModelPlanner(cfg, variables, MODEL_CHUNK), ExpertPlanner(cfg.sim), beta_of_round(cfg, k),
                        cfg.dagger.seed + k)


def rollout(cfg: Config, planner, k: int, progress: bool = True) -> list[dict]:
    """Round k's roll-outs of `planner` on training-split worlds: per episode its index, scene
    type, lot (Scene.to_dict()), outcome and the (K, 4) world (x, y, yaw, t) poses of its
    re-plans."""
    from jparking.eval.closed_loop import make_episodes, run_episodes
    from jparking.eval.evaluate import MODEL_CHUNK

    specs = make_episodes(cfg, cfg.dagger.rollout_episodes, seed=cfg.dagger.seed + k, split="train")
    bar = _bar(len(specs), f"round {k}: roll out", "ep", progress)
    out = []
    for i in range(0, len(specs), MODEL_CHUNK):
        for r in run_episodes(specs[i:i + MODEL_CHUNK], planner, cfg):
            out.append({"index": r.spec.index, "scene_type": r.spec.scene_type, "scene": r.scene,
                        "outcome": r.outcome.outcome, "plan_poses": r.plan_poses.tolist()})
        bar.update(len(specs[i:i + MODEL_CHUNK]))
    bar.close()
    return out


# ----------------------------------------------------------------------------------------------
# Label
# ----------------------------------------------------------------------------------------------


def select_states(num_replans: int, n: int) -> list[int]:
    """Indices of up to `n` of an episode's `num_replans` re-plans: never the first (the start,
    a state the expert data already has), spread evenly over the rest, the last one always."""
    if num_replans <= 1:
        return []
    pool = np.arange(1, num_replans)
    if len(pool) <= n:
        return pool.tolist()
    picks = np.round(np.linspace(0, len(pool) - 1, n)).astype(int)
    return sorted(set(pool[picks].tolist()))


def candidate_order(num_replans: int, n: int) -> list[int]:
    """The order in which an episode's re-plans are offered to the oracle: the evenly spread
    `select_states` first, then every other re-plan after the start, the latest first (the
    closer to where an episode ended, the more it has to teach). Labelling stops at `n`
    labelled states, so a state the oracle cannot plan from gives way to the next."""
    first = select_states(num_replans, n)
    return first + [j for j in range(num_replans - 1, 0, -1) if j not in first]


@dataclass(frozen=True)
class LabelJob:
    """One roll-out's labelling: up to `n` tasks from `candidates` ((re-plan index, world x, y,
    yaw, time), in the order of `candidate_order`), written under `folder`."""

    folder: str  # the scene folder of the tasks
    stem: str  # task name prefix; a task is <stem>_s<re-plan>_<side>
    scene: dict
    candidates: tuple[tuple[int, float, float, float, float], ...]
    n: int
    info: dict


def states_to_label(cfg: Config, outcome: str) -> int:
    """How many states of a roll-out that ended in `outcome` are labelled."""
    d = cfg.dagger
    return d.states_per_failed_episode if outcome != "success" and d.states_per_failed_episode else d.states_per_episode


def label_jobs(cfg: Config, rollouts: Sequence[dict], k: int, data_dir: Path) -> list[LabelJob]:
    jobs = []
    for ep in rollouts:
        poses = np.asarray(ep["plan_poses"], np.float64).reshape(-1, 4)
        n = states_to_label(cfg, ep["outcome"])
        order = candidate_order(len(poses), n)
        jobs.append(LabelJob(str(Path(data_dir) / cfg.data.train_split / f"scene_{ep['scene_type']}"),
                             f"dagger_r{k:02d}_e{ep['index']:04d}", ep["scene"],
                             tuple((j, *map(float, poses[j])) for j in order), n,
                             {"split": "train", "dagger_round": k, "episode": ep["index"],
                              "rollout_outcome": ep["outcome"], "recovery": True}))
    return jobs


def existing_task(folder: Path, stem: str) -> Path | None:
    for side in ("left", "right"):
        p = Path(folder) / f"{stem}_{side}"
        if p.is_dir():
            return p
    return None


def label_state(scene, pose_xyyaw: np.ndarray, cfg: Config):
    """(the oracle's maneuver from exactly `pose_xyyaw`, its goal's (lateral m, yaw deg) offset
    from the parked pose, None) or (None, None, the skip reason). The offset is (0, 0) unless
    `dagger.oracle_lateral_m` / `oracle_yaw_deg` let the oracle aim off the parked pose; the
    maneuver is a `PullOut` (forward leg, cusp, reverse in) only where no reverse-in maneuver
    exists and `dagger.oracle_pullout_m` allows one."""
    from jparking.sim import expert, vehicle

    if vehicle.collisions(scene, pose_xyyaw[None], cfg.sim, 0.0)[0]:
        return None, None, SKIP_REASONS[0]
    d, sim_cfg = cfg.dagger, expert.expert_sim_config(cfg.sim)
    man, offset = expert.plan_near_goal(scene, pose_xyyaw, sim_cfg, d.oracle_lateral_m, d.oracle_yaw_deg)
    if man is None and d.oracle_pullout_m > 0:
        man, offset = expert.plan_pullout(scene, pose_xyyaw, sim_cfg, d.oracle_pullout_m, d.oracle_lateral_m,
                                          d.oracle_yaw_deg)
    if man is None:
        return None, None, SKIP_REASONS[1]
    if man.length < cfg.dagger.min_maneuver_m:
        return None, None, SKIP_REASONS[2]
    return man, offset, None


def label_one(job: LabelJob, cfg: Config) -> list[tuple[str, str]]:
    """Label one roll-out: for each candidate tried, ("written" | a skip reason, the task
    folder or ""); stops after `job.n` tasks. A task already on disk (a resumed run) counts as
    written without being planned again; the oracle is deterministic, so the tasks chosen are
    the same as without the interruption."""
    from jparking.sim.bev_map import BevGrid
    from jparking.sim import rig
    from jparking.sim.generate import write_task_folder
    from jparking.sim.expert import PullOut
    from jparking.sim.scene import Scene

    scene = Scene.from_dict(job.scene)
    out: list[tuple[str, str]] = []
    written = 0
    for j, x, y, yaw, t in job.candidates:
        if written >= job.n:
            break
        stem = f"{job.stem}_s{j:02d}"
        done = existing_task(Path(job.folder), stem)
        if done is not None:
            out.append(("written", str(done)))
            written += 1
            continue
        pose = np.array([x, y, yaw], np.float64)
        man, offset, reason = label_state(scene, pose, cfg)
        if man is None:
            out.append((reason, ""))
            continue
        frames = man.sample(cfg.sim.expert_speed / cfg.sim.record_hz)
        frames[0] = pose  # exactly the visited state (the maneuver's start agrees to < 1 mm)
        info = {**job.info, "replan": j, "visited_pose": [x, y, yaw], "visited_time_s": t,
                "goal_offset": {"lateral_m": offset[0], "yaw_deg": offset[1]},
                "forward_leg_m": float(man.leg.length) if isinstance(man, PullOut) else 0.0}
        # with rig randomisation on, each labelled task draws its own rig too (lot seed, re-plan)
        cam_cfg = rig.task_rig(cfg.sim, int(np.random.SeedSequence([scene.seed, j]).generate_state(1)[0]))
        path = write_task_folder(Path(job.folder), stem, scene, pose, man, frames, cfg.sim, info,
                                 BevGrid.from_model(cfg.model), cam_cfg)
        out.append(("written", str(path)))
        written += 1
    return out


def oracle_aids(task: str | Path) -> tuple[bool, bool]:
    """Whether a labelled task's oracle aimed off the parked pose, and whether it drove forward
    before reversing in (`label_state`), from the task's scene.json."""
    info = json.loads((Path(task) / "scene.json").read_text())
    off = info.get("goal_offset") or {}
    return any(v != 0 for v in off.values()), info.get("forward_leg_m", 0.0) > 0


_CFG: dict = {}


def _init(cfg: Config) -> None:
    import cv2

    cv2.setNumThreads(1)
    _CFG["cfg"] = cfg


def _label(job: LabelJob):
    return label_one(job, _CFG["cfg"])


def label(cfg: Config, jobs: Sequence[LabelJob], workers: int, progress: bool = True, desc: str = "label") -> dict:
    """Label and write `jobs` (one per roll-out) over `workers` processes: the states tried,
    their outcomes counted by kind, and the task folders written."""
    bar = _bar(len(jobs), desc, "ep", progress)
    results = []
    if workers <= 1 or len(jobs) <= 1:
        _init(cfg)
        for job in jobs:
            results.append(_label(job))
            bar.update()
    else:
        with mp.get_context("spawn").Pool(min(workers, len(jobs)), initializer=_init, initargs=(cfg,)) as pool:
            for r in pool.imap(_label, jobs):
                results.append(r)
                bar.update()
    bar.close()
    tried = [r for per_episode in results for r in per_episode]
    counts = {"written": 0, **{r: 0 for r in SKIP_REASONS}}
    for what, _ in tried:
        counts[what] += 1
    aids = [oracle_aids(p) for _, p in tried if p]
    counts["written with a moved goal"] = sum(moved for moved, _ in aids)
    counts["written with a forward leg"] = sum(forward for _, forward in aids)
    return {"states": len(tried), "counts": counts, "tasks": [p for _, p in tried if p]}


# ----------------------------------------------------------------------------------------------
# Evaluate
# ----------------------------------------------------------------------------------------------


def eval_stamp(cfg: Config, episodes: str = "dagger") -> dict:
    """The closed-loop settings a report is made with, as its meta.eval records them: a report
    whose stamp differs from the command's is made again. `episodes` "dagger": a round's
    evaluation (dagger.eval_episodes / eval_seed, not eval.episodes / seed); "eval": a held-out
    one. eval.workers changes no result, so it is left out."""
    stamp = {k: v for k, v in asdict(cfg.eval).items() if k != "workers"}
    if episodes == "dagger":
        del stamp["episodes"], stamp["seed"]
        stamp.update({"dagger.eval_episodes": cfg.dagger.eval_episodes, "dagger.eval_seed": cfg.dagger.eval_seed})
    return json.loads(json.dumps(stamp))


def evaluate_round(cfg: Config, variables, out_dir: Path, progress: bool = True, checkpoint: str | None = None) -> dict:
    """Closed-loop report of `variables` (of step directory `checkpoint`) on the
    validation-split worlds of `dagger.eval_seed`."""
    from jparking.eval import run_evaluation

    return run_evaluation(cfg, "model", variables, out_dir, episodes=cfg.dagger.eval_episodes,
                          seed=cfg.dagger.eval_seed, split="val", workers=1, gif_episodes=0, checkpoint=checkpoint,
                          progress=progress, meta={"split": "val", "eval": eval_stamp(cfg)})


def round_record(k: int, report: dict, labels: dict | None, train_samples: int | None) -> dict:
    o = report["overall"]
    rec = {"kind": "dagger", "round": k, "episodes": o["episodes"], "psr": o["psr"],
           "collision_rate": o["collision_rate"], "nsr": o["nsr"], "pvr": o["pvr"],
           "timeout_rate": o["timeout_rate"], "ape_m": o["ape_m"], "aoe_deg": o["aoe_deg"],
           "scenes": {s: m["psr"] for s, m in report["scenes"].items()}}
    if labels is not None:
        rec.update({"labelled_states": labels["states"], **{f"states_{k_.replace(' ', '_')}": v
                                                            for k_, v in labels["counts"].items()}})
    if train_samples is not None:
        rec["train_samples"] = train_samples
    return rec


def chosen_round(records: Sequence[dict], choose: str = "best") -> int:
    """The round that stands for the run (`dagger.choose`). "best": the round whose checkpoint
    parks most often on the validation worlds (the records' `psr`), a tie to the later round,
    which has trained on more states; chosen on validation-split worlds only, so the evaluation
    worlds stay unseen. "last": the last round."""
    if not records:
        raise ValueError("chosen_round: no round records")
    if choose == "last":
        return max(r["round"] for r in records)
    if choose != "best":
        raise ValueError(f"chosen_round: choose = {choose!r}, expected 'best' or 'last'")
    return max(records, key=lambda r: (r["psr"], r["round"]))["round"]


def plot_rounds(records: Sequence[dict], path: Path) -> None:
    """PSR and collision rate per round, each with its 95% Wilson interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jparking.eval.metrics import wilson_interval

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=120)
    rounds = [r["round"] for r in records]
    for key, label, color in (("psr", "PSR", "tab:green"), ("collision_rate", "collision", "tab:red")):
        vals = np.array([r[key] for r in records], float)
        ci = np.array([wilson_interval(round(r[key] / 100 * r["episodes"]), r["episodes"]) for r in records], float) * 100
        ax.errorbar(rounds, vals, yerr=np.maximum([vals - ci[:, 0], ci[:, 1] - vals], 0.0), marker="o", capsize=3, label=label,
                    color=color)
    ax.set_xlabel("DAgger round (0: behaviour cloning)")
    ax.set_ylabel("% of episodes (95% interval)")
    ax.set_xticks(rounds)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="center right")
    ax.set_title(f"closed loop on {records[-1]['episodes']} validation-world episodes per round", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# The rounds
# ----------------------------------------------------------------------------------------------


def _bar(total: int, desc: str, unit: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=not enabled, dynamic_ncols=True)


def _write_json(path: Path, obj) -> None:
    """Write whole or not at all (a kill leaves either the old file or none)."""
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(obj) + "\n")
    os.replace(tmp, path)




def run_dagger(cfg: Config, workdir: str | Path, rounds: int | None = None, progress: bool = True) -> list[dict]:
    """Run (or resume) round 0 and `rounds` (default dagger.rounds) DAgger rounds in
    `workdir`; returns the per-round records of metrics.jsonl."""
    from jparking.data.reader import scan_split
    from jparking.kernels import resolve_config
    from jparking.train.checkpoint import load_for_inference
    from jparking.train.trainer import ensure_dataset, train_and_evaluate

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    rounds = cfg.dagger.rounds if rounds is None else rounds
    cfg = resolve_config(cfg)  # model.kernels "auto" -> this backend's, as train.py's runs record it
    save_config(cfg, workdir / "config.yaml")
    data_dir = workdir / "data"
    ensure_dataset(cfg, data_dir, progress=progress,
                   hint="put one there (the rounds add their tasks to it) or set data.source: synthetic")
    records = []
    for k in range(rounds + 1):
        run = round_dir(workdir, k)
        run.mkdir(parents=True, exist_ok=True)
        rcfg = round_config(cfg, k, data_dir)
        labels = None
        if k >= 1:
            start = round_checkpoint(cfg, workdir, k - 1)
            roll_file, label_file = run / "rollouts.json", run / "labels.json"
            if not label_file.is_file():
                if not roll_file.is_file():
                    _, variables = load_for_inference(round_dir(workdir, k - 1), str(start))
                    _write_json(roll_file, {"checkpoint": str(start), "beta": beta_of_round(cfg, k),
                                            "episodes": rollout(cfg, policy_planner(cfg, variables, k), k, progress)})
                rolls = json.loads(roll_file.read_text())["episodes"]
                jobs = label_jobs(cfg, rolls, k, data_dir)
                got = label(cfg, jobs, cfg.sim.workers, progress, desc=f"round {k}: label")
                outcomes = {}
                for ep in rolls:
                    outcomes[ep["outcome"]] = outcomes.get(ep["outcome"], 0) + 1
                _write_json(label_file, {**got, "rollout_outcomes": outcomes})
            labels = json.loads(label_file.read_text())
            init_from = start
        else:
            init_from = None
        trained = run / "TRAINED.json"
        if not trained.is_file():
            # the samples this round trains on (later rounds add tasks to the same folder)
            samples = len(scan_split(data_dir, rcfg.data.train_split, rcfg.data)[0])
            last = train_and_evaluate(rcfg, run, str(data_dir), init_from=init_from, progress=progress)
            if last["step"] < last["total_steps"]:  # stopped by SIGTERM/SIGINT, saved
                raise Interrupted(f"round {k}: training stopped at step {last['step']} of "
                                  f"{last['total_steps']}; run the same command again to resume")
            _write_json(trained, {"round": k, "steps": last["step"], "train_samples": samples})
        samples = json.loads(trained.read_text())["train_samples"]
        step_dir = interpolate_round(cfg, workdir, k)
        # evaluated with this command's settings (a resumed run may change eval.*), not the
        # round's saved ones, and again when what stands for the round changed
        report_file = run / "eval" / "report.json"
        report = json.loads(report_file.read_text()) if report_file.is_file() else None
        meta = (report or {}).get("meta", {})
        if report is None or meta.get("eval") != eval_stamp(rcfg) or meta.get("checkpoint") != str(step_dir):
            _, variables = load_for_inference(run, str(step_dir), cfg=rcfg)
            report = evaluate_round(rcfg, variables, run / "eval", progress, checkpoint=str(step_dir))
        records.append(round_record(k, report, labels, samples))
        (workdir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
        plot_rounds(records, workdir / "dagger.png")
        o = report["overall"]
        print(f"round {k}: PSR {o['psr']:.1f}%  collision {o['collision_rate']:.1f}%  "
              f"({o['episodes']} validation-world episodes; {samples} training samples)", flush=True)
    return records


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jparking.train.dagger", description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", required=True, type=Path, help="run directory (resumed when it exists)")
    p.add_argument("--config", help="YAML config (default: <workdir>/config.yaml of a run being resumed)")
    p.add_argument("--rounds", type=int, help="DAgger rounds after round 0 (default: dagger.rounds)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value, e.g. dagger.rollout_episodes=60")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.rounds is not None and args.rounds < 0:
        p.error(f"argument --rounds: expected an integer >= 0, got {args.rounds}")
    path = args.config or (args.workdir / "config.yaml")
    if not args.config and not Path(path).is_file():
        p.error(f"argument --config: needed for a new run ({path} does not exist)")
    cfg = command_config(p, path, args.set)
    try:
        run_dagger(cfg, args.workdir, args.rounds, progress=not args.no_progress)
    except Interrupted as e:
        print(f"dagger: {e}", file=sys.stderr)
        return 1
    except (UserError, FileNotFoundError) as e:  # bad input or a missing file: named, no traceback
        print(f"dagger: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from jparking.hostmem import keep_freed_memory

    keep_freed_memory()
    sys.exit(main())
