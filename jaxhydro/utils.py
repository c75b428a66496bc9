"""Small pytree helpers, and compiling several programs at once."""

import concurrent.futures
import contextlib
import gc
import os

import jax
import jax.numpy as jnp
import numpy as np

from ._compat import under_jit


def is_host_value(x) -> bool:
    """True for a value that is neither a JAX array nor a tracer (a Python number, a list,
    a NumPy array): one that stays concrete inside `jax.jit`."""
    return not isinstance(x, (jax.Array, jax.core.Tracer))


def as_float(x):
    """x as a float array (the default float dtype): a NumPy array where x is a host value,
    so that parameters built from constants stay concrete inside `jax.jit` (the fast
    kernel folds the arm's geometry and structural zeros); a JAX array where x is one
    (concrete or traced)."""
    if is_host_value(x):
        return np.asarray(x, dtype=jax.dtypes.canonicalize_dtype(float))
    return jnp.asarray(x, dtype=float)


def astype(tree, dtype):
    """Cast every floating-point array leaf of `tree` (JAX or NumPy) to `dtype` (e.g. jnp.float32)."""

    def cast(x):
        if isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


def where(pred, a, b):
    """jnp.where for the hot loops: `lax.select` when shapes and dtypes already
    agree (no jitted wrapper to trace and batch per call), jnp.where otherwise."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    pred = jnp.asarray(pred)
    if a.shape == b.shape == pred.shape and a.dtype == b.dtype:
        return jax.lax.select(pred, a, b)
    return jnp.where(pred, a, b)


def batched_like(tree, inputs):
    """`tree` plus a zero that depends on every traced floating leaf of `inputs`: the same
    values, but batched under `jax.vmap` wherever any input is, and with a (zero) tangent
    under differentiation wherever any input has one. A scan whose initial carry is
    batched (or has a tangent) from the start is transformed once; one whose carry only
    becomes so inside its body is transformed twice (jax's fixpoints over the carry), and
    nested scans multiply that: tracing a Monte Carlo chunk took 1.06-1.3 s (now 0.7-0.9),
    the tuning cost's gradient 5.7 s (now 4.0-4.6). The zero is sin(sum) * 0, not sum * 0,
    so that its tangent, cos(sum) dsum * 0, is batched even where only unbatched inputs
    carry tangents (gains shared by a batch of plants): else the tangents of the carry start
    unbatched and every scan's batching runs twice (the 1 s gradient benchmark's trace
    ~10 -> ~7 s, nineteenth session, with `rollout.fast.rk4_period`'s batched zeros)."""
    leaves = [x for x in jax.tree_util.tree_leaves(inputs)
              if isinstance(x, jax.core.Tracer) and jnp.issubdtype(x.dtype, jnp.inexact)]  # fmt: skip
    if not leaves:  # nothing traced: nothing can be batched
        return tree
    total = sum(jnp.sum(jnp.where(jnp.isfinite(x), x, 0.0)) for x in leaves)
    zero = jnp.sin(jnp.where(jnp.isfinite(total), total, 0.0)) * 0.0  # a sum may overflow
    return jax.tree_util.tree_map(lambda a: a + zero.astype(jnp.result_type(a)), tree)


def staging() -> bool:
    """Whether the caller is being traced into a program (under `jax.jit`), not run eagerly
    under `jax.vmap` or `jax.grad` alone (`_compat.under_jit`)."""
    return under_jit()


@contextlib.contextmanager
def gc_paused():
    """Python's cyclic garbage collector off inside the block (as it was after): tracing a
    rollout allocates millions of objects, and the collector's passes over them cost a
    sixth of a Monte Carlo chunk program's trace (0.72-0.76 s -> 0.59-0.64 s, AMD VM).
    Tracing's garbage is freed by reference counting; cycles wait for the next pass."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def start_compiling(lowerings, workers: int | None = None) -> list:
    """Hand jitted programs to XLA on `workers` threads (default: one per core), each as
    soon as it is lowered, and return at once: `lowerings` yields `jax.stages.Lowered`
    objects (e.g. a generator of ``f.lower(*args)``), traced and lowered in the caller's
    thread (tracing holds the GIL; the garbage collector paused, `gc_paused`), so the next
    program is traced while the last compiles (XLA releases the GIL). Returns one function
    per program that waits for it and returns it compiled (re-raising what its compilation
    raised). Calls that follow with arguments of the same shapes find their programs
    compiled (JAX's caches)."""
    pool = concurrent.futures.ThreadPoolExecutor(workers or os.cpu_count() or 1, thread_name_prefix="jaxhydro-compile")
    with gc_paused():
        futures = [pool.submit(lowered.compile) for lowered in lowerings]
    pool.shutdown(wait=False)  # its threads end with the compilations
    return [future.result for future in futures]


def compile_concurrently(lowerings, workers: int | None = None) -> None:
    """`start_compiling`, then wait until every program is compiled."""
    for wait in start_compiling(lowerings, workers):
        wait()
