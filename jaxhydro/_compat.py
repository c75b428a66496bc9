"""The few places where jaxhydro reaches past JAX's and equinox's public API, in one module.

Each function names what it relies on and what it does where that is gone, and
`tests/test_xla.py` checks each against the installed releases, so an upgrade that
removes one fails there, not deep inside a rollout.
"""

from __future__ import annotations

import jax


def under_jit() -> bool:
    """Whether the caller is being traced into a program (under `jax.jit`, possibly inside
    other transformations), as opposed to run eagerly under `jax.vmap` or `jax.grad` alone.

    JAX has no public test for this; it uses `jax._src.core.unsafe_am_i_under_a_jit` and
    answers True where that is missing (the choice that is always correct, at worst slower).

    Returns:
        True under `jax.jit` (or where JAX cannot tell), False otherwise.
    """
    core = getattr(getattr(jax, "_src", None), "core", None)
    probe = getattr(core, "unsafe_am_i_under_a_jit", None)
    return True if probe is None else bool(probe())


def unwrap_jit(fn):
    """The Python function under an `equinox.filter_jit` (its `__wrapped__`), to trace it
    inline into a caller's program instead of as a nested jitted call.

    Arguments:
        fn: a function decorated with `equinox.filter_jit`.

    Returns:
        The undecorated function, or `fn` itself where equinox no longer exposes it.
    """
    return getattr(fn, "__wrapped__", fn)


def backends_initialized() -> bool:
    """Whether JAX has started its backends (after which XLA_FLAGS and the CPU device count
    no longer take effect).

    Uses `jax._src.xla_bridge.backends_are_initialized`; where that is missing, False
    (jaxhydro then tries its settings, and warns where JAX refuses them).

    Returns:
        True once the first computation has started a backend.
    """
    bridge = getattr(getattr(jax, "_src", None), "xla_bridge", None)
    probe = getattr(bridge, "backends_are_initialized", None)
    return False if probe is None else bool(probe())


def dce_jaxpr(jaxpr):
    """The jaxpr with the equations none of its outputs needs removed (what XLA would keep),
    for tests that inspect a program's structure.

    Uses `jax._src.interpreters.partial_eval.dce_jaxpr`.

    Arguments:
        jaxpr: a `jax.extend.core.Jaxpr` (`jax.make_jaxpr(f)(...).jaxpr`).

    Returns:
        The pruned jaxpr, or None where JAX no longer offers the pass.
    """
    try:
        from jax._src.interpreters import partial_eval
    except ImportError:
        return None
    dce = getattr(partial_eval, "dce_jaxpr", None)
    return None if dce is None else dce(jaxpr, [True] * len(jaxpr.outvars))[0]
