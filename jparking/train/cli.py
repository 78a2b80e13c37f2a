"""Train ParkingE2E: the `jparking-train` command (and `python train.py`, the same).

    jparking-train --config configs/X.yaml --workdir runs/NAME [--data DIR] [--set key=value ...]

Resumes from the latest checkpoint in --workdir when there is one. When the config's
data.source is `synthetic` and the data directory holds no dataset, it is generated first.
Multi-host: add --coordinator HOST:PORT --num-processes N --process-id K (or rely on the
environment of TPU pods / SLURM, which jax.distributed detects), see docs/multihost.md.
"""

from __future__ import annotations

import argparse
import sys
import traceback


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Train ParkingE2E (jparking).")
    ap.add_argument("--config", required=True, help="YAML config (ours or the reference's training_real.yaml)")
    ap.add_argument("--workdir", required=True, help="run directory: config, checkpoints, logs")
    ap.add_argument("--data", default=None, help="dataset directory in the reference layout")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a config value (repeatable)")
    ap.add_argument("--max-steps", type=int, default=None, help="stop after this many steps in total")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars (logs of background jobs)")
    ap.add_argument("--coordinator", default=None, help="HOST:PORT of process 0 for multi-process runs")
    ap.add_argument("--num-processes", type=int, default=None)
    ap.add_argument("--process-id", type=int, default=None)
    ap.add_argument("--distributed", action="store_true",
                    help="initialise jax.distributed from the environment (TPU pod, SLURM)")
    args = ap.parse_args(argv)
    explicit = [args.coordinator is not None, args.num_processes is not None, args.process_id is not None]
    if any(explicit) and not all(explicit):
        ap.error("--coordinator, --num-processes and --process-id go together")
    if args.num_processes is not None and not 0 <= args.process_id < args.num_processes:
        ap.error(f"--process-id {args.process_id}: expected 0 <= K < --num-processes {args.num_processes}")
    if args.max_steps is not None and args.max_steps <= 0:
        ap.error(f"--max-steps {args.max_steps}: expected a positive number")
    return ap, args


def main(argv=None) -> int:
    ap, args = parse_args(argv)
    from jparking.config import command_config
    from jparking.errors import UserError

    cfg = command_config(ap, args.config, args.set)  # first: it holds the multi-process time-outs
    from jparking.train.distributed import PeerLost, exit_now, initialize

    initialize(args.coordinator, args.num_processes, args.process_id, auto=args.distributed,
               timeout_s=cfg.train.barrier_timeout_s)
    import jax

    from jparking.train.trainer import NonFiniteLoss, train_and_evaluate

    try:
        last = train_and_evaluate(cfg, args.workdir, args.data, max_steps=args.max_steps,
                                  progress=not args.no_progress)
    except PeerLost as e:
        exit_now(str(e), 3)  # not through JAX's exit handler: it would wait for the lost process
    except (NonFiniteLoss, FileNotFoundError, UserError) as e:  # anything else is a bug: its traceback
        print(f"error: {e}", file=sys.stderr)
        return 1
    except Exception:
        if jax.process_count() == 1:
            raise
        traceback.print_exc()
        exit_now(f"process {jax.process_index()}: stopped by the error above; the others stop at their next "
                 "collective", 1)
    print("final:", {k: round(v, 5) if isinstance(v, float) else v for k, v in last.items()})
    return 0


def console_main() -> int:
    """The command (jparking.hostmem.run_command: allocator first, then `main`)."""
    from jparking.hostmem import run_command

    return run_command(main)


if __name__ == "__main__":
    sys.exit(console_main())
