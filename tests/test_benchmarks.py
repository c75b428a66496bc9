"""The benchmarks' own instruments (the suite itself lives in benchmarks/, run apart)."""

import jax
import jax.numpy as jnp

from benchmarks import hlo


def _program(length, stages=3):
    """A time loop of `length` periods with a `stages`-trip inner loop, as the rollout has."""

    def f(x):
        def stage(i, y):
            return jnp.sin(y) * 1.5 + jnp.sqrt(jnp.abs(y) + i)

        def period(c, _):
            return jax.lax.fori_loop(0, stages, stage, c) * jnp.cos(c), None

        return jax.lax.scan(period, x, None, length=length)[0]

    return jax.jit(f).lower(jnp.linspace(0.0, 1.0, 64)).compile().as_text()


def test_thunk_census_counts_one_period_whatever_the_horizon():
    """Thunks per period are those of the time loop's body (its nested loops weighted by
    their trips), so they do not depend on how many periods the program runs; the loop
    of another trip count is not taken for the time loop."""
    short, long = hlo.per_period(_program(50), 50), hlo.per_period(_program(120), 120)
    assert short["total"] > 0 and len(short["loops"]) == 1
    assert short["total"] == long["total"] and short["by_op"] == long["by_op"]
    assert sum(short["by_op"].values()) == short["total"] == next(iter(short["loops"].values()))
    assert hlo.per_period(_program(50), 120)["total"] == 0


def test_thunk_census_weights_the_inner_loop_by_its_trips():
    """Three more trips of the inner loop add three times its body's kernels, wherever XLA
    puts that loop (a small loop is wrapped in a `call`, its body's kernels run each trip)."""
    three, six, nine = (hlo.per_period(_program(50, n), 50)["total"] for n in (3, 6, 9))
    assert six > three and nine - six == six - three


def test_arithmetic_per_period_weights_the_inner_loop_by_its_trips():
    """The arithmetic per period (`per_period`'s, inside the kernels) grows by the same
    amount for each three more trips of the inner loop, at least the stage's three written
    operations (a multiply, two adds) per trip, and not with the horizon."""
    three, six, nine = (hlo.per_period(_program(50, n), 50)["arithmetic"] for n in (3, 6, 9))
    assert nine - six == six - three >= 3 * 3
    assert hlo.per_period(_program(120, 3), 120)["arithmetic"] == three
    assert hlo.per_period(_program(50, 3), 50)["arithmetic_by_op"]["multiply"] >= 3 + 1  # stages, period


def test_arithmetic_census_counts_what_the_program_writes():
    """`hlo.arithmetic` counts the multiplies, adds and subtracts of a module's text, its
    reducers' included: exactly those of the lowered program; XLA's optimised program
    keeps each of them at least once (its fusion may copy a shared chain, never drop it)."""

    def f(x):
        y = x * x + 1.0
        return jnp.sum(y), y * 3.0 - x

    lowered = jax.jit(f).lower(jnp.linspace(0.0, 1.0, 64))
    before = hlo.arithmetic(lowered.as_text(dialect="hlo"))
    assert before == {"multiply": 2, "add": 2, "subtract": 1}  # x x, y 3; + 1, the sum's reducer; - x
    after = hlo.arithmetic(lowered.compile().as_text())
    assert all(after[op] >= n for op, n in before.items())
