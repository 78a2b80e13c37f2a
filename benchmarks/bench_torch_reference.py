"""The PyTorch reference network timed on this machine: the baseline our speed goals are set against.

    python -m benchmarks.bench_torch_reference [--threads 2] [--batch 1] [--steps 3] [--repeats 3] [--out F]

The network is the PyTorch oracle of the parity tests (tests/interop/torch_reference.py: torch
primitives and efficientnet_pytorch with the reference's module names and shapes, B4 shipped
config, random weights), so the figures are the reference's architecture run by torch on the same
CPU as our own benchmarks, not numbers carried over from another machine. Timed, each a median
after one warm-up call:
- a training step at `--batch` (forward in train mode, token cross-entropy ignoring PAD,
  backward, Adam), images 4 × 256 × 256;
- planning at batch 1 the reference's way: the encoder, then 60 greedy decoder steps that each
  re-run the whole PAD-padded sequence (no KV cache).
The voxel sum is `index_add` (the cumsum trick is slower on CPU, see bench_model.py).
Needs the `torch` extra (torch, efficientnet_pytorch).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    ap.add_argument("--batch", type=int, default=1, help="training batch size (default 1)")
    ap.add_argument("--steps", type=int, default=3, help="timed training steps (default 3)")
    ap.add_argument("--repeats", type=int, default=3, help="timed plans (default 3)")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    for name in ("threads", "batch", "steps", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")

    import torch
    import torch.nn.functional as F
    from tests.interop.interop_common import oracle  # the oracle lives with the parity tests
    from tests.interop.parity import reference_rig

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = oracle("b4", (256, 256))
    cfg = model.cfg
    k, e = reference_rig((256, 256))
    rng = np.random.default_rng(0)
    b = args.batch
    images = torch.from_numpy(rng.standard_normal((b, 4, 3, 256, 256)).astype(np.float32))
    intr, extr = torch.from_numpy(np.repeat(k[None], b, 0)), torch.from_numpy(np.repeat(e[None], b, 0))
    target = torch.from_numpy(rng.uniform(-3, 3, (b, 3)).astype(np.float32))
    vocab = cfg.token_nums + cfg.append_token
    seq_len = cfg.item_number * cfg.autoregressive_points + 2
    tokens = torch.from_numpy(rng.integers(0, cfg.token_nums, (b, seq_len)).astype(np.int64))

    def forward(imgs, kk, ee, tgt_xy, toks):
        bev = model.lss_bev_model(imgs, kk, ee)[0]
        cam = model.image_res_encoder(bev)
        tgt = model.target_res_encoder(model.target_bev(tgt_xy))
        fused = model.bev_query(tgt, cam)
        return fused, model.trajectory_decoder(fused.flatten(2), toks)

    opt = torch.optim.Adam(model.parameters(), lr=1e-4, weight_decay=1e-5)

    def train_step():
        model.train()
        opt.zero_grad(set_to_none=True)
        _, logits = forward(images, intr, extr, target, tokens)
        loss = F.cross_entropy(logits.reshape(-1, vocab), tokens[:, 1:].reshape(-1), ignore_index=vocab - 1)
        loss.backward()
        opt.step()

    step_s = median_time(train_step, args.steps)

    model.eval()
    one = (images[:1], intr[:1], extr[:1], target[:1])

    @torch.no_grad()
    def encode():
        bev = model.lss_bev_model(*one[:3])[0]
        return model.bev_query(model.target_res_encoder(model.target_bev(one[3])), model.image_res_encoder(bev))

    with torch.no_grad():
        memory = encode().flatten(2)
    steps = cfg.item_number * cfg.autoregressive_points
    encode_s = median_time(encode, args.repeats)
    decode_s = median_time(lambda: model.trajectory_decoder.predict(memory, steps), args.repeats)
    plan_s = median_time(lambda: model.trajectory_decoder.predict(encode().flatten(2), steps), args.repeats)
    res = {
        "network": "PyTorch oracle of the reference (tests/interop/torch_reference.py), B4 shipped config",
        "torch": torch.__version__, "threads": args.threads, "batch": b,
        "train_step_s": round(step_s, 4), "train_samples_per_s": round(b / step_s, 3),
        "encode_ms": round(1e3 * encode_s, 1), "decode_60_uncached_ms": round(1e3 * decode_s, 1),
        "plan_ms": round(1e3 * plan_s, 1),
    }
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return res


if __name__ == "__main__":
    main()
