"""benchmarks/bench_train.py's alternation: every variant warms up once, then the runs alternate
with the order reversed every round, and each timed call is recorded."""

import jax
import jax.numpy as jnp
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
