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
