"""Export a trained planner as serialised StableHLO (`jax.export`), for a car without jparking.

    python -m jparking.interop.export --workdir runs/NAME [--checkpoint best] --out planner.jaxexport
    python -m jparking.interop.export --workdir runs/NAME --out planner.jaxexport --batch 1 --platforms cpu,cuda

Writes `planner.jaxexport` (the jitted plan of `jparking.models.make_plan_fn`, eval mode, with the
checkpoint's variables closed over as constants) and `planner.jaxexport.json` (what goes in and
comes out). The batch size is symbolic unless `--batch` fixes it. Using it needs only jax:

    from jax import export
    plan = export.deserialize(open("planner.jaxexport", "rb").read())
    out = plan.call(images, intrinsics, extrinsics, target)   # a dict of arrays

Inputs (float32): images (B, 4, H, W, 3) RGB resized to data.image_size (nearest, sampling pixel
centres as PIL's Image.NEAREST: `jparking.data.transforms.resize_nearest`), scaled to [0, 1] and
ImageNet-normalised, cameras front, left, right, rear; intrinsics (B, 4, 3, 3) for H×W; extrinsics
(B, 4, 4, 4) veh2cam (ego → optical frame); target (B, 2) ego-frame metres. Outputs: `tokens`
(B, 2·P) int32, `raw_points` (B, P, 2), `num_valid` (B,) int32, `points` (B, P, 2) Bézier-smoothed
ego metres, `headings` (B, P) radians (see `PlanOutput`).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any, Sequence

from jparking.config import Config
from jparking.errors import UserError

OUTPUTS = ("tokens", "raw_points", "num_valid", "points", "headings")


def input_specs(cfg: Config, batch: int | str = "b"):
    """ShapeDtypeStructs of (images, intrinsics, extrinsics, target); a str batch is symbolic."""
    import jax
    import jax.numpy as jnp
    from jax import export

    b = export.symbolic_shape(batch)[0] if isinstance(batch, str) else batch
    h, w = cfg.data.image_size
    n = 4
    f32 = jnp.float32
    return (jax.ShapeDtypeStruct((b, n, h, w, 3), f32), jax.ShapeDtypeStruct((b, n, 3, 3), f32),
            jax.ShapeDtypeStruct((b, n, 4, 4), f32), jax.ShapeDtypeStruct((b, 2), f32))


def export_planner(cfg: Config, variables: Any, batch: int | None = None,
                   platforms: Sequence[str] | None = None):
    """`jax.export.Exported` of plan(images, intrinsics, extrinsics, target) -> dict of arrays,
    with `variables` closed over. `batch` None: symbolic batch size."""
    import jax
    import jax.numpy as jnp
    from jax import export

    from jparking.models import make_plan_fn

    plan = make_plan_fn(cfg)
    consts = jax.tree.map(jnp.asarray, {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})})

    @jax.jit
    def planner(images, intrinsics, extrinsics, target):
        res = plan(consts, images, intrinsics, extrinsics, target)
        return {name: getattr(res, name) for name in OUTPUTS}  # a plain dict: no custom pytree to register

    return export.export(planner, platforms=tuple(platforms) if platforms else None)(
        *input_specs(cfg, "b" if batch is None else batch))


def describe(cfg: Config, exported, source: str) -> dict:
    """The sidecar JSON: inputs, outputs, preprocessing and the config."""
    from jparking.data.transforms import RESIZE_RULE

    d = cfg.data
    shape = lambda a: [str(s) for s in a.shape]
    return {
        "format": "jax.export serialised Exported (StableHLO); load with jax.export.deserialize",
        "source": source,
        "platforms": list(exported.platforms),
        "inputs": {name: {"shape": shape(a), "dtype": str(a.dtype)} for name, a in
                   zip(("images", "intrinsics", "extrinsics", "target"), exported.in_avals)},
        "outputs": {name: {"shape": shape(a), "dtype": str(a.dtype)} for name, a in
                    zip(sorted(OUTPUTS), exported.out_avals)},
        "preprocessing": {"image_size_hw": list(d.image_size), "resize": RESIZE_RULE, "scale": "1/255",
                          "mean": list(d.image_mean), "std": list(d.image_std),
                          "cameras": ["front", "left", "right", "rear"], "extrinsics": "veh2cam"},
        "config": cfg.to_dict(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Export a jparking planner with jax.export (serialised StableHLO).")
    ap.add_argument("--workdir", required=True, help="run directory (train.py or interop.convert)")
    ap.add_argument("--checkpoint", default="best", help="best, latest or a checkpoint step directory")
    ap.add_argument("--out", required=True, help="output file, e.g. planner.jaxexport")
    ap.add_argument("--batch", type=int, default=None, help="fixed batch size (default: symbolic)")
    ap.add_argument("--platforms", default=None,
                    help="comma-separated platforms to lower for, e.g. cpu,cuda (default: this machine's)")
    args = ap.parse_args(argv)
    logging.getLogger("absl").setLevel(logging.WARNING)
    if args.batch is not None and args.batch <= 0:
        ap.error(f"--batch {args.batch}: expected a positive number")
    try:
        from jparking.train.checkpoint import load_for_inference

        cfg, variables = load_for_inference(args.workdir, args.checkpoint)
        platforms = [p.strip() for p in args.platforms.split(",") if p.strip()] if args.platforms else None
        exported = export_planner(cfg, variables, args.batch, platforms)
    except (FileNotFoundError, UserError) as e:  # anything else is a bug: its traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    blob = exported.serialize()
    out.write_bytes(blob)
    meta = describe(cfg, exported, f"{args.workdir} ({args.checkpoint})")
    Path(f"{out}.json").write_text(json.dumps(meta, indent=1))
    print(f"wrote {out} ({len(blob) / 2**20:.1f} MiB, platforms {', '.join(exported.platforms)}, "
          f"batch {'symbolic' if args.batch is None else args.batch}) and {out}.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
