"""The main job: synthetic data -> train -> learn in closed loop -> evaluate, on the embedded default.

    python -m jparking.quickstart [--config configs/quickstart.yaml] [--workdir runs/quickstart]
                                  [--episodes N] [--blind-check other-lot|sky|blank|none] [--set section.key=value ...]
                                  [--no-progress]

Installed, `jparking-quickstart [...]` is the same command.

Training is `jparking.train.dagger`: round 0 trains the config on the generated data
(<workdir>/round_00), and each of the config's `dagger.rounds` rounds drives the policy on
training-split worlds, has the simulator's expert label the states it visited, and fine-tunes on
the aggregate (docs/dagger.md). The round evaluated is the one that parked most often on the
validation-split worlds of the per-round evaluation (a tie: the later one); with
`dagger.interpolate` (the quickstart's 0.5) a round k >= 1 is its fine-tuned weights averaged
with its start's (round_<k>/interpolated_<a>/). Every stage resumes:
the dataset is generated once (a task at a time, so an interrupted generation continues),
training continues from its latest checkpoint, and the evaluation is redone only when the
checkpoint or a closed-loop setting (eval.*, --episodes, --blind-check) changed.
The evaluation runs every held-out episode twice, sighted and with the cameras ablated
(--blind-check, default other-lot: another lot's views, the kind of images the network was
trained on, of the wrong lot), so that the report shows what the cameras are worth
(docs/metrics.md). Prints the Table-I-style report and the paths of the pictures.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from jparking.config import command_config
from jparking.errors import UserError
from jparking.eval.closed_loop import ABLATIONS

REPO_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "quickstart.yaml"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jparking.quickstart", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(REPO_CONFIG))
    ap.add_argument("--workdir", default="runs/quickstart")
    ap.add_argument("--episodes", type=int, default=None, help="closed-loop episodes (default: eval.episodes)")
    ap.add_argument("--blind-check", default="other-lot", choices=(*ABLATIONS[1:], "none"),
                    help="also run every episode with the cameras ablated (default: other-lot; none: skip)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars (logs of background jobs)")
    args = ap.parse_args(argv)
    cfg = command_config(ap, args.config, args.set)
    if args.episodes is not None and args.episodes <= 0:
        ap.error(f"--episodes {args.episodes}: expected a positive number")

    from jparking.eval import run_evaluation
    from jparking.eval.report import current_report
    from jparking.train.checkpoint import load_for_inference
    from jparking.train.dagger import Interrupted, chosen_round, eval_stamp, round_checkpoint, round_dir, run_dagger
    from jparking.train.trainer import NonFiniteLoss

    workdir = Path(args.workdir)
    progress = not args.no_progress
    t0 = time.time()
    rounds = cfg.dagger.rounds
    print(f"[1/3 data + 2/3 train, {rounds} closed-loop round(s)] {workdir} (config {args.config})", flush=True)
    try:
        records = run_dagger(cfg, workdir, rounds, progress=progress)
    except Interrupted as e:
        print(f"stopped: {e}", file=sys.stderr)
        return 1
    except (NonFiniteLoss, FileNotFoundError, UserError) as e:  # anything else is a bug: its traceback
        print(f"error: {e}", file=sys.stderr)
        return 1
    t_train = time.time() - t0

    # The round that parks most often on the validation worlds (a round can also make it
    # worse), or the last one (dagger.choose).
    best = chosen_round(records, cfg.dagger.choose)
    run = round_dir(workdir, best)
    out = workdir / "eval"
    step_dir = round_checkpoint(cfg, workdir, best)  # its best checkpoint, or its interpolation
    val_psr = ", ".join(f"round {r['round']} {r['psr']:.1f}%" for r in records)
    why = "the last" if cfg.dagger.choose == "last" else "the best"
    print(f"[3/3 evaluate] round {best}: {why} (PSR on {records[0]['episodes']} validation-world episodes: "
          f"{val_psr})", flush=True)
    blind_check = None if args.blind_check == "none" else args.blind_check
    # redone when the checkpoint or a closed-loop setting (eval.*, --episodes, --blind-check) changed
    stamp = {"checkpoint": str(step_dir), "episodes": args.episodes or cfg.eval.episodes, "blind_check": blind_check,
             "eval": eval_stamp(cfg, "eval")}
    if current_report(out, "quickstart", stamp) is not None:
        print(f"[3/3 evaluate] up to date: {out / 'report.json'}")
    else:
        print(f"[3/3 evaluate] closed loop on held-out worlds, checkpoint {run.name}/{step_dir.name}", flush=True)
        # the round's network, this command's closed-loop settings
        saved, variables = load_for_inference(run, str(step_dir))
        run_evaluation(saved.replace(eval=cfg.eval), "model", variables, out, episodes=args.episodes,
                       data_dir=str(workdir / "data"), open_loop=True, checkpoint=str(step_dir),
                       meta={"quickstart": stamp}, blind_check=blind_check, progress=progress)
    print((out / "report.md").read_text())
    pictures = sorted(str(p) for p in out.glob("*.png")) + sorted(str(p) for p in out.glob("*.gif"))
    if (workdir / "dagger.png").is_file():
        pictures.append(str(workdir / "dagger.png"))
    print("pictures:\n  " + "\n  ".join(pictures))
    print(f"wall time: train {t_train / 60:.1f} min, total {(time.time() - t0) / 60:.1f} min")
    return 0


def console_main() -> int:
    """The command (jparking.hostmem.run_command: allocator first, then `main`)."""
    from jparking.hostmem import run_command

    return run_command(main)


if __name__ == "__main__":
    sys.exit(console_main())
