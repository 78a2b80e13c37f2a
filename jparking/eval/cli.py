"""Closed-loop (and open-loop) evaluation of a trained run or of the expert: the
`jparking-evaluate` command (and `python evaluate.py`, the same).

    jparking-evaluate --workdir runs/NAME --out runs/NAME/eval
    jparking-evaluate --workdir runs/NAME --checkpoint latest --episodes 60 --scenes A,B --open-loop --out DIR
    jparking-evaluate --planner expert --episodes 30 --out runs/eval_expert   # no run needed
    jparking-evaluate --workdir runs/NAME --set eval.clip_plan_at_target=false --out DIR
    jparking-evaluate --workdir runs/NAME --blind-check sky --out DIR   # + the same episodes blind
    jparking-evaluate --workdir runs/NAME --split val --out DIR         # validation worlds: choose here
    jparking-evaluate --workdir runs/NAME --ablate blank --out DIR      # the blind figures alone
    jparking-evaluate --workdir runs/NAME --camera-config RIG.json --out DIR   # another car's cameras
    jparking-evaluate --workdir runs/NAME --camera-config MOVED.json --calibration NOMINAL.json --out DIR

Writes report.json, report.md, bev_<outcome>.png and episodes.gif into --out (docs/metrics.md
defines every number). All the work is `jparking.eval.run_evaluation`. Two reports of the same
episodes: `python -m jparking.eval.compare A/report.json B/report.json` (paired differences).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jparking.config import load_config
from jparking.errors import UserError
from jparking.eval.closed_loop import ABLATIONS
from jparking.eval.planners import PLANNERS
from jparking.geometry import load_camera_config

DEFAULT_WORLDS = ("configs/quickstart.yaml", "configs/tiny.yaml")


def parse_args(argv=None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", help="run directory of train.py (needed for --planner model)")
    p.add_argument("--checkpoint", default="best", help="best, latest or a checkpoint step directory")
    p.add_argument("--planner", default="model", choices=PLANNERS,
                   help="model: the trained network; expert: the oracle; labels: the oracle's path in the "
                        "form of a training label, driven as the network's plans are (what the plan's "
                        "form costs; docs/metrics.md)")
    p.add_argument("--episodes", type=int, help="closed-loop episodes (default: eval.episodes)")
    p.add_argument("--scenes", help="comma-separated scene types, e.g. A,B,C (default: sim.scenes)")
    p.add_argument("--seed", type=int, help="seed of the first held-out world (default: eval.seed)")
    p.add_argument("--split", default="test", choices=("test", "val"),
                   help="the generator's seed space the worlds come from: test (held-out, the figures "
                        "to report) or val (validation worlds, to compare recipes and settings on "
                        "without touching the worlds the figures are reported on)")
    p.add_argument("--open-loop", action="store_true", help="also L2/Hausdorff/Fourier on the validation split")
    p.add_argument("--ablate", choices=ABLATIONS[1:],
                   help="evaluate with the cameras ablated: blank (black images), sky (every camera "
                        "pitched to -85°) or other-lot (another lot's expert maneuver, as far along as the "
                        "car has driven); the network keeps the nominal calibration")
    p.add_argument("--blind-check", choices=ABLATIONS[1:],
                   help="also run every episode with this ablation and report the blind figures and the "
                        "paired difference sighted − blind")
    p.add_argument("--camera-config", metavar="RIG.json",
                   help="render the cameras with this rig (a camera_config_right_hand.json; default: "
                        "sim.camera_config, the rig the run was trained with); the network is told it too "
                        "unless --calibration says otherwise")
    p.add_argument("--calibration", metavar="RIG.json",
                   help="tell the network this rig instead of the rendered one: a car whose cameras "
                        "moved after they were calibrated")
    p.add_argument("--config", help="YAML config: the world for --planner expert or labels (default: "
                   + " if it exists, else ".join(DEFAULT_WORLDS) + "); for a model it must match the run")
    p.add_argument("--workers", type=int, help="episode processes (default: eval.workers)")
    p.add_argument("--timeout", type=float, help="episode time-out in seconds (default: eval.timeout_s)")
    p.add_argument("--gif-episodes", type=int, default=2, help="episodes animated in episodes.gif (0: none)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--out", help="output directory (default: <workdir>/eval)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a value of the run's (or --config's) config, e.g. eval.clip_plan_at_target=false")
    return p, p.parse_args(argv)


def main(argv=None) -> int:
    p, args = parse_args(argv)
    try:
        return _main(args)
    except (FileNotFoundError, UserError) as e:  # anything else is a bug: its traceback
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        return 2


def _main(args) -> int:
    from jparking.eval import run_evaluation

    for flag, value in (("--ablate", args.ablate), ("--blind-check", args.blind_check)):
        if value and args.planner != "model":
            raise UserError(f"{flag} needs --planner model: the {args.planner} planner does not look at the cameras")
    if args.ablate and args.blind_check:
        raise UserError("--ablate and --blind-check exclude each other: --blind-check already runs the "
                         "sighted and the ablated episodes")
    variables, data_dir = None, None
    if args.planner == "model":
        if not args.workdir:
            raise UserError("--planner model needs --workdir (a train.py run directory)")
        from jparking.train.checkpoint import load_for_inference
        cfg = load_config(args.config, args.set) if args.config else None
        cfg, variables = load_for_inference(args.workdir, args.checkpoint, cfg=cfg, overrides=args.set)
        data_dir = cfg.data.data_dir or str(Path(args.workdir) / "data")
    else:
        path = args.config or next((p for p in DEFAULT_WORLDS if Path(p).is_file()), None)
        cfg = load_config(path, args.set)
    import dataclasses
    if args.timeout is not None:
        cfg = cfg.replace(eval=dataclasses.replace(cfg.eval, timeout_s=args.timeout))
    if args.calibration and args.planner != "model":
        raise UserError(f"--calibration is what the network is told; the {args.planner} planner has no cameras")
    for flag, path in (("--camera-config", args.camera_config), ("--calibration", args.calibration)):
        if path:
            try:
                load_camera_config(path)
            except (FileNotFoundError, UserError) as e:
                raise UserError(f"argument {flag}: {e}") from None
    if args.camera_config:
        cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, camera_config=str(args.camera_config)))
    if args.calibration:
        cfg = cfg.replace(eval=dataclasses.replace(cfg.eval, calibration=str(args.calibration)))
    out = args.out or (str(Path(args.workdir) / "eval") if args.workdir else None)
    if out is None:
        raise UserError("--out is needed without --workdir")
    scenes = tuple(s.strip() for s in args.scenes.split(",") if s.strip()) if args.scenes else None
    report = run_evaluation(cfg, args.planner, variables, out, args.episodes, scenes, args.seed,
                            workers=args.workers, open_loop=args.open_loop, data_dir=data_dir,
                            checkpoint=args.checkpoint if args.planner == "model" else None,
                            gif_episodes=args.gif_episodes, progress=not args.no_progress,
                            meta={"config": args.config or (f"{args.workdir}/config.yaml" if args.workdir else path)},
                            ablation=args.ablate or "none", blind_check=args.blind_check, split=args.split)
    fmt = lambda v, d=1: "–" if v is None else f"{v:.{d}f}"
    ci = lambda v: "" if v is None else f" [{v[0]:.1f}, {v[1]:.1f}]"

    def line(o: dict, what: str) -> str:
        return (f"{o['episodes']} episodes{what}: PSR {fmt(o['psr'])}%{ci(o['psr_ci'])}  NSR {fmt(o['nsr'])}%  "
                f"PVR {fmt(o['pvr'])}%  collision {fmt(o['collision_rate'])}%  time-out {fmt(o['timeout_rate'])}%  "
                f"APE {fmt(o['ape_m'], 3)} m  AOE {fmt(o['aoe_deg'], 2)}°  APT {fmt(o['apt_s'])} s  APS {fmt(o['aps'])}")

    print(line(report["overall"], f" (cameras ablated: {args.ablate})" if args.ablate else ""))
    if "blind" in report:
        print(line(report["blind"]["overall"], f" blind ({report['blind']['ablation']})"))
        d = report["sighted_minus_blind"]["overall"]["psr"]
        print(f"PSR sighted − blind: {d['diff']:+.1f} points [{d['ci'][0]:+.1f}, {d['ci'][1]:+.1f}]")
    print(f"report: {Path(out) / 'report.md'}")
    return 0


def console_main() -> int:
    """The command (jparking.hostmem.run_command: allocator first, then `main`)."""
    from jparking.hostmem import run_command

    return run_command(main)


if __name__ == "__main__":
    sys.exit(console_main())
