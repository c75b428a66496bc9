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
    """Whether a value stays concrete inside `jax.jit`: neither a JAX array nor a tracer.

    Arguments:
        x: any value (a Python number, a list, a NumPy array, a JAX array, a tracer).

    Returns:
        True for a host value.
    """
    return not isinstance(x, (jax.Array, jax.core.Tracer))


def as_float(x):
    """A value as a float array of the default float dtype.

    A NumPy array where x is a host value, so that parameters built from constants stay
    concrete inside `jax.jit` (the fast kernel folds the arm's geometry and structural
    zeros); a JAX array where x is one (concrete or traced).

    Arguments:
        x: a number, a nested list, a NumPy or a JAX array, or a tracer.

    Returns:
        A NumPy or a JAX array.
    """
    if is_host_value(x):
        return np.asarray(x, dtype=jax.dtypes.canonicalize_dtype(float))
    return jnp.asarray(x, dtype=float)


def astype(tree, dtype):
    """Cast every floating-point array leaf of a pytree (JAX or NumPy) to another dtype.

    Arguments:
        tree: a pytree (a plant, a controller, ...).
        dtype: e.g. `jnp.float32`.

    Returns:
        The same pytree with its floating-point leaves cast.
    """

    def cast(x):
        if isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


def where(pred, a, b):
    """jnp.where for the hot loops: `lax.select` when shapes and dtypes already
    agree (no jitted wrapper to trace and batch per call), jnp.where otherwise.

    Arguments:
        pred: the condition.
        a: where it holds.
        b: elsewhere.

    Returns:
        The selection.
    """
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
    nested scans multiply that. The zero is sin(sum) * 0, not sum * 0, so that its
    tangent, cos(sum) dsum * 0, is batched even where only unbatched inputs carry tangents
    (gains shared by a batch of plants): else the tangents of the carry start unbatched and
    every scan's batching runs twice.

    Arguments:
        tree: the pytree (a scan's initial carry).
        inputs: the pytree whose traced leaves the carry should follow.

    Returns:
        `tree`, unchanged in value.
    """
    leaves = [x for x in jax.tree_util.tree_leaves(inputs)
              if isinstance(x, jax.core.Tracer) and jnp.issubdtype(x.dtype, jnp.inexact)]  # fmt: skip
    if not leaves:  # nothing traced: nothing can be batched
        return tree
    total = sum(jnp.sum(jnp.where(jnp.isfinite(x), x, 0.0)) for x in leaves)
    zero = jnp.sin(jnp.where(jnp.isfinite(total), total, 0.0)) * 0.0  # a sum may overflow
    return jax.tree_util.tree_map(lambda a: a + zero.astype(jnp.result_type(a)), tree)


def staging() -> bool:
    """Whether the caller is being traced into a program (under `jax.jit`), not run eagerly
    under `jax.vmap` or `jax.grad` alone (`_compat.under_jit`).

    Returns:
        True under a jit.
    """
    return under_jit()


@contextlib.contextmanager
def gc_paused():
    """Python's cyclic garbage collector off inside the block (as it was after): tracing a
    rollout allocates millions of objects, and the collector's passes over them are a
    large share of a trace. Tracing's garbage is freed by reference counting; cycles wait
    for the next pass."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def start_compiling(lowerings, workers: int | None = None) -> list:
    """Hand jitted programs to XLA on several threads, each as soon as it is lowered, and
    return at once.

    The programs are traced and lowered in the caller's thread (tracing holds the GIL; the
    garbage collector paused, `gc_paused`), so the next program is traced while the last
    compiles (XLA releases the GIL). Calls that follow with arguments of the same shapes
    find their programs compiled (JAX's caches).

    Arguments:
        lowerings: an iterable of `jax.stages.Lowered` (e.g. a generator of
            ``f.lower(*args)``).
        workers: compiling threads (default: one per core).

    Returns:
        One function per program that waits for it and returns it compiled (re-raising
        what its compilation raised).
    """
    pool = concurrent.futures.ThreadPoolExecutor(workers or os.cpu_count() or 1, thread_name_prefix="jaxhydro-compile")
    with gc_paused():
        futures = [pool.submit(lowered.compile) for lowered in lowerings]
    pool.shutdown(wait=False)  # its threads end with the compilations
    return [future.result for future in futures]


def compile_concurrently(lowerings, workers: int | None = None) -> None:
    """`start_compiling`, then wait until every program is compiled.

    Arguments:
        lowerings: an iterable of `jax.stages.Lowered`.
        workers: compiling threads (default: one per core).
    """
    for wait in start_compiling(lowerings, workers):
        wait()
