"""Small pytree helpers."""

import jax
import jax.numpy as jnp


def astype(tree, dtype):
    """Cast every floating-point array leaf of `tree` to `dtype` (e.g. jnp.float32)."""

    def cast(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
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
