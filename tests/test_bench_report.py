"""benchmarks/run.py's markdown: headline figures with the reference/goal on B4 cases only,
the commands, every number, and errors shown."""

from benchmarks import run as bench_run


def _report():
    plan = {"encoder": {"median_ms": 640.0}, "plan": {"median_ms": 812.5}}
    return {"date": "2026-12-13", "quick": False,
            "machine": {"cpu": "Some CPU", "cores": 2, "backend": "cpu", "device": "cpu", "jax": "0.10.2"},
            "benchmarks": {
                "model_b4": {"command": "bench_model --config configs/parkinge2e.yaml", "wall_s": 100.0,
                             "result": {"plan": plan, "decode_60": {"cached": {"median_ms": 150.0}}}},
                "model_tiny": {"command": "bench_model --config configs/tiny.yaml", "wall_s": 10.0,
                               "result": {"plan": plan}},
                "renderer": {"command": "bench_renderer", "wall_s": 5.0,
                             "result": {"runs": [{"processes": 1, "frames_per_s": 90.0},
                                                 {"processes": 2, "frames_per_s": 120.0}]}},
                "train_b4": {"command": "bench_train", "error": "Traceback\nMemoryError: out of memory"},
                "torch_reference": {"command": "bench_torch_reference", "wall_s": 40.0,
                                    "result": {"batch": 1, "train_step_s": 3.31, "plan_ms": 2552.8}},
            }}


def test_headlines_references_commands_and_errors():
    md = bench_run.markdown(_report())
    lines = md.splitlines()
    assert lines[0].startswith("Benchmarks 2026-12-13 on Some CPU (2 cores), backend cpu (cpu), jax 0.10.2")
    assert ("| model_b4 | plan (encoder, decode, smoothing), batch 1 | 812.5 | ms | "
            "B4 goal 250, reference ≈ 1000 (AVX-512) |") in lines
    assert "| model_b4 | decode 60 tokens, KV cache, batch 1 | 150 | ms | B4 goal 30 |" in lines
    # the B4 reference does not label a tiny model's figure
    assert "| model_tiny | plan (encoder, decode, smoothing), batch 1 | 812.5 | ms |  |" in lines
    assert "| renderer | renderer, 4 cameras, 2 process(es) | 120 | frames/s | goal 50 |" in lines
    assert "| train_b4 | error | MemoryError: out of memory | | |" in lines
    assert "- model_b4: `python -m benchmarks.bench_model --config configs/parkinge2e.yaml` (100 s)" in lines
    assert "| renderer | runs[1].frames_per_s | 120 |" in lines
    # the same-machine PyTorch baseline is labelled as such
    assert "| torch_reference | PyTorch reference, training step time, batch 1 | 3.31 | s | this machine |" in lines
    assert "| torch_reference | PyTorch reference, plan, batch 1 | 2553 | ms | this machine |" in lines
