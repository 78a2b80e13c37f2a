"""benchmarks/bench_train.py: the alternation (every variant warms up once, then the runs
alternate with the order reversed every round, and each timed call is recorded), the compiled
step and its summary, and the labels of the auxiliary losses in its synthetic batch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import bench_train


def test_alternate_reverses_the_order_every_round():
    calls = []
    x = jnp.ones((64, 64))
    small, large = jax.jit(lambda a: a @ a), jax.jit(lambda a: (a @ a) @ (a @ a))

    def run(name, fn):
        def go():
            calls.append(name)
            jax.block_until_ready(fn(x))
        return go

    times = bench_train.alternate([run("a", small), run("b", large)], rounds=3)
    assert calls == ["a", "b", "a", "b", "b", "a", "a", "b"]  # warm-ups, then A B, B A, A B
    assert [len(t) for t in times] == [3, 3]
    assert all(t > 0 for ts in times for t in ts)


def test_steps_must_be_positive(capsys):
    with pytest.raises(SystemExit) as e:
        bench_train.main(["--steps", "0"])
    assert e.value.code == 2
    assert "--steps 0: expected at least 1" in capsys.readouterr().err


def test_a_compiled_step_runs_and_its_summary_reads_the_programs_memory():
    """The step `build` returns is `compile_step`'s: it runs with the state donated, and the
    summary takes the scratch size from its compiled program."""

    def train_step(state, batch, schedule):
        new = state - schedule["rate"] * batch
        return new, {"loss": jnp.sum(new * new)}

    state, batch = jnp.ones((32, 32)), jnp.full((32, 32), 2.0)
    step, seconds = bench_train.compile_step(train_step, state, batch, {"rate": jnp.float32(0.5)})
    run = bench_train._Stepper(step, state, batch)
    (times,) = bench_train.alternate([run], rounds=3)
    assert float(run.state[0, 0]) == pytest.approx(1.0 - 4 * 0.5 * 2.0)  # warm-up and three rounds
    res = bench_train._summary("c.yaml", 4, seconds, times, run.metrics, step)
    assert res["loss"] == pytest.approx(32 * 32 * 9.0) and res["batch"] == 4
    assert res["samples_per_s"] > 0 and res["step_s"] == round(sorted(times)[1], 4)
    assert res["xla_temp_gb"] >= 0.0 and res["peak_rss_gb"] > 0.0


def test_the_synthetic_batch_carries_the_labels_of_the_auxiliary_losses():
    """With the depth and BEV losses on, the benchmark's batch has their labels in the shapes
    the loss reads (the network's outputs without their class axis), so the train step traces."""
    from jparking.config import load_config
    from jparking.models import ParkingModel
    from jparking.train import losses
    from jparking.train.optim import make_optimizer
    from jparking.train.state import initial_state

    cfg = load_config("configs/tiny.yaml", ["train.batch_size=2", "model.use_depth_distribution=true",
                                            "train.depth_weight=0.5", "model.bev_seg_head=true",
                                            "train.bev_seg_weight=1.0"])
    model = ParkingModel(cfg)
    state = jax.eval_shape(lambda: initial_state(cfg, make_optimizer(cfg.train, 10)))  # shapes: nothing compiled
    batch = bench_train.synthetic_batch(cfg, 2, np.random.default_rng(0))
    batch.update(bench_train.supervision_targets(cfg, model, state, batch, np.random.default_rng(1)))
    lo, hi, _ = cfg.model.d_bound
    assert batch["depth_gt"].shape[:2] == (2, 4) and lo <= batch["depth_gt"].min() <= batch["depth_gt"].max() <= hi
    assert batch["bev_gt"].shape == (2, 50, 50) and set(np.unique(batch["bev_gt"])) <= {0, 1, 2}

    def loss(v, b):
        return losses.loss_terms(cfg, model.apply(v, b, train=False), b)

    terms = jax.eval_shape(loss, {"params": state.params, "batch_stats": state.batch_stats}, batch)
    assert terms["depth_loss"].shape == () and terms["bev_seg_loss"].shape == ()
    plain = load_config("configs/tiny.yaml", ["train.batch_size=2"])
    assert bench_train.supervision_targets(plain, ParkingModel(plain), None, batch, np.random.default_rng(1)) == {}
