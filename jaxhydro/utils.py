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
