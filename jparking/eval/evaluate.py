"""`run_evaluation`: closed-loop episodes in parallel, optional open-loop metrics, the report.

    from jparking.eval import run_evaluation
    report = run_evaluation(cfg, "expert", None, "runs/eval_expert", episodes=30)

Episodes are split into chunks; with `workers` > 1 a 'spawn' process pool runs the chunks, each
worker building its planner once (the model's jitted plan compiles once per worker); with one
worker they run in this process. Within a chunk the episodes run in lockstep so the model plans
them in one batch.

`ablation` evaluates the planner with its cameras ablated (`closed_loop.ABLATIONS`); `blind_check`
runs every episode a second time, ablated, in the same pool, and the report carries the blind
figures and the paired difference sighted − blind beside the sighted ones.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Sequence


from jparking.config import Config
from jparking.errors import UserError
from jparking.eval.closed_loop import ABLATIONS, EpisodeResult, EpisodeSpec, make_episodes, run_episodes
from jparking.eval.open_loop import greedy_open_loop
from jparking.eval.planners import PLANNERS, ModelPlanner, make_planner
from jparking.eval.report import build_report, write_report

# Episodes per chunk (and per planner batch) for the model, and for the expert (which plans one
# episode at a time anyway; small chunks keep the progress bar moving).
MODEL_CHUNK = 8
EXPERT_CHUNK = 2

_WORKER: dict = {}


def _init_worker(cfg: Config, kind: str, variables, batch: int, frame_specs: frozenset) -> None:
    _WORKER.update(cfg=cfg, planner=make_planner(kind, cfg, variables, batch), frames=frame_specs)


def _frame_key(spec: EpisodeSpec) -> tuple[int, str]:
    return spec.index, spec.ablation


def _run_chunk(offset: int, specs: Sequence[EpisodeSpec]) -> tuple[int, list[EpisodeResult]]:
    frames = _WORKER["frames"]
    return offset, run_episodes(specs, _WORKER["planner"], _WORKER["cfg"],
                                record_frames=lambda s: _frame_key(s) in frames)


def episode_chunks(specs: Sequence[EpisodeSpec], size: int) -> list[tuple[int, list[EpisodeSpec]]]:
    """(offset into `specs`, up to `size` consecutive specs of one ablation) chunks, the lockstep
    batches of `run_episodes`, in the order they run: by their first episode, so that where
    `specs` holds the same episodes sighted and ablated (a blind check), a chunk of ablated
    episodes runs right after the sighted chunk of the same lots and renders them with its
    textures (`renderer.scene_textures`)."""
    out, start = [], 0
    while start < len(specs):
        end = start + 1
        while end < len(specs) and end - start < size and specs[end].ablation == specs[start].ablation:
            end += 1
        out.append((start, list(specs[start:end])))
        start = end
    return sorted(out, key=lambda c: c[1][0].index)  # stable: the sighted chunk of a tie first


def run_closed_loop(cfg: Config, planner_kind: str, variables, specs: Sequence[EpisodeSpec], *,
                    workers: int = 1, gif_episodes: int = 2, progress: bool = True) -> list[EpisodeResult]:
    """Run `specs` and return their results in the order of `specs`, with frames for the first
    `gif_episodes`."""
    if planner_kind not in PLANNERS:
        raise UserError(f"planner = {planner_kind!r}: expected one of {list(PLANNERS)}")
    if planner_kind == "model" and variables is None:
        raise UserError("the model planner needs trained variables (give --workdir)")
    if planner_kind != "model" and any(s.ablation != "none" for s in specs):
        raise UserError(f"a camera ablation needs the model planner: the {planner_kind} planner does not "
                         "look at the cameras")
    chunk = MODEL_CHUNK if planner_kind == "model" else EXPERT_CHUNK
    chunk = max(min(chunk, -(-len(specs) // max(workers, 1))), 1)
    chunks = episode_chunks(specs, chunk)
    frame_specs = frozenset(_frame_key(s) for s in specs[:gif_episodes])
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(specs), desc=f"episodes ({planner_kind})", unit="ep", file=sys.stderr)
    results: list[EpisodeResult | None] = [None] * len(specs)

    def put(offset: int, got: list[EpisodeResult]) -> None:
        results[offset:offset + len(got)] = got
        if bar is not None:
            bar.update(len(got))

    try:
        if workers <= 1 or len(chunks) == 1:
            _init_worker(cfg, planner_kind, variables, chunk, frame_specs)
            for offset, c in chunks:
                put(*_run_chunk(offset, c))
        else:
            if variables is not None:  # ship host arrays, not device buffers, to the workers
                import jax
                variables = jax.device_get(variables)
            # 'spawn': JAX is not fork-safe. An executor (unlike multiprocessing.Pool) fails with
            # BrokenProcessPool when a worker's start-up fails, instead of respawning it forever.
            with ProcessPoolExecutor(min(workers, len(chunks)), mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_init_worker,
                                     initargs=(cfg, planner_kind, variables, chunk, frame_specs)) as pool:
                for fut in as_completed([pool.submit(_run_chunk, offset, c) for offset, c in chunks]):
                    put(*fut.result())
    finally:
        if bar is not None:
            bar.close()
    return results


def open_loop_evaluation(cfg: Config, planner: ModelPlanner, data_dir: str | Path, batch_size: int = 8,
                         max_samples: int = 0) -> dict:
    """Mean L2 / Hausdorff / Fourier (docs/metrics.md) of the model's de-tokenized points against the
    ground truth over the validation split of `data_dir` (the first `max_samples`; 0 = all)."""
    from jparking.data.reader import scan_split

    samples, _ = scan_split(data_dir, cfg.data.val_split, cfg.data)
    if max_samples:
        samples = samples[:max_samples]

    def plan(images, intrinsics, extrinsics, target):
        res = planner.plan_arrays(images, target, intrinsics, extrinsics)
        return res["raw_points"], res["num_valid"]

    out = greedy_open_loop(samples, cfg, batch_size, plan)
    out["samples"] = len(samples)
    return out


def run_evaluation(cfg: Config, planner_kind: str, variables, out_dir: str | Path, episodes: int | None = None,
                   scenes: Sequence[str] | None = None, seed: int | None = None, *, workers: int | None = None,
                   open_loop: bool = False, data_dir: str | Path | None = None, checkpoint: str | None = None,
                   gif_episodes: int = 2, progress: bool = True, meta: dict | None = None,
                   split: str = "test", ablation: str = "none", blind_check: str | None = None) -> dict:
    """Evaluate a planner ("model" with `variables`, or "expert") in closed loop on held-out
    episodes (EvalConfig.episodes / seed unless given; lots of the generator's `split` seed
    space, "test" unless closed-loop learning asks for "val"), optionally in open loop on the
    validation split under `data_dir`, and write the report into `out_dir`. Returns the report
    dict (jparking.eval.report).

    ablation: what the cameras show the planner ("none", "blank", "sky", "other-lot"; closed_loop.py).
    blind_check: an ablation other than "none"; every episode runs again with it, and the report
    gives the blind figures and the paired difference sighted − blind (needs ablation "none")."""
    if ablation not in ABLATIONS:
        raise UserError(f"ablation = {ablation!r}: expected one of {list(ABLATIONS)}")
    if blind_check is not None:
        if blind_check not in ABLATIONS[1:]:
            raise UserError(f"blind check = {blind_check!r}: expected one of {list(ABLATIONS[1:])}")
        if ablation != "none":
            raise UserError(f"a blind check compares against the sighted planner; it cannot be combined with "
                             f"ablation {ablation!r}")
    specs = make_episodes(cfg, episodes, scenes, seed, split)
    if ablation != "none":
        specs = [dataclasses.replace(s, ablation=ablation) for s in specs]
    blind_specs = [dataclasses.replace(s, ablation=blind_check) for s in specs] if blind_check else []
    workers = cfg.eval.workers if workers is None else workers
    t0 = time.perf_counter()
    everything = run_closed_loop(cfg, planner_kind, variables, specs + blind_specs, workers=workers,
                                 gif_episodes=min(gif_episodes, len(specs)), progress=progress)
    wall = time.perf_counter() - t0
    results, blind = everything[:len(specs)], everything[len(specs):]
    ol = None
    if open_loop:
        if planner_kind != "model":
            raise UserError("--open-loop scores the model's predictions; it needs --planner model")
        if not data_dir:
            raise UserError("--open-loop needs the dataset (data.data_dir or <workdir>/data)")
        ol = open_loop_evaluation(cfg, ModelPlanner(cfg, variables, MODEL_CHUNK), data_dir)
    info = {"planner": planner_kind, "checkpoint": checkpoint, "seed": specs[0].seed, "split": split,
            "episodes": len(specs), "scenes": ",".join(sorted({s.scene_type for s in specs})),
            "timeout_s": cfg.eval.timeout_s, "ablation": ablation, "blind_check": blind_check,
            "rig": cfg.sim.camera_config or "the reference car's rig (built in)",
            "calibration": (cfg.eval.calibration or "the rig rendered") if planner_kind == "model" else None,
            "workers": workers, "wall_s": round(wall, 2),
            "episodes_per_min": round(60.0 * len(everything) / wall, 2) if wall > 0 else None}
    info.update(meta or {})
    report = build_report(results, cfg, info, ol, blind=blind or None)
    write_report(report, results, cfg, out_dir, gif=gif_episodes > 0)
    return report
