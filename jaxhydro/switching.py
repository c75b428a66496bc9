"""Switching functions s(sigma) of the PISMC law (37), docs/model.md 5.

Each is a small pytree with `__call__(sigma)`; a new one is one new class.
`width` is the boundary-layer width delta (units of sigma), 0 for the
discontinuous unit vector. All norms have finite gradients at sigma = 0.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp

from . import _checks


def safe_norm(x, axis=-1):
    """The 2-norm with a finite (zero) gradient at x = 0.

    Arguments:
        x: array.
        axis: the axis reduced.

    Returns:
        ||x||_2 along `axis`.
    """
    s = jnp.sum(x * x, axis=axis)
    nz = s > 0
    return jnp.where(nz, jnp.sqrt(jnp.where(nz, s, 1.0)), 0.0)


class AbstractSwitching(eqx.Module):
    """The base class of a switching function s(sigma) of PISMC's law (37).

    A subclass implements `__call__`; one with a boundary layer also `width`.
    """

    @abc.abstractmethod
    def __call__(self, sigma):
        """s(sigma).

        Arguments:
            sigma: (N,) the sliding variable.

        Returns:
            (N,) s(sigma).
        """

    @property
    def width(self):
        """The boundary-layer width delta, in units of sigma (0: none)."""
        return jnp.zeros(())


class UnitVector(AbstractSwitching):
    """The paper's SGN: sigma / ||sigma|| (0 at sigma = 0), see (52)."""

    def __call__(self, sigma):
        n = safe_norm(sigma)
        return sigma / jnp.where(n > 0, n, 1.0)


class BoundaryLayer(AbstractSwitching):
    """sigma / (||sigma|| + delta): smooth, a linear gain 1/delta inside the layer (the default).

    Attributes:
        delta: the boundary-layer width, in units of sigma (> 0).
    """

    delta: jnp.ndarray = eqx.field(converter=lambda d: jnp.asarray(d, dtype=float))

    def __check_init__(self):
        _checks.check_positive("delta", self.delta)

    def __call__(self, sigma):
        return sigma / (safe_norm(sigma) + self.delta)

    @property
    def width(self):
        return self.delta


class Tanh(AbstractSwitching):
    """tanh(sigma / delta), component-wise.

    Attributes:
        delta: the width, in units of sigma (> 0).
    """

    delta: jnp.ndarray = eqx.field(converter=lambda d: jnp.asarray(d, dtype=float))

    def __check_init__(self):
        _checks.check_positive("delta", self.delta)

    def __call__(self, sigma):
        return jnp.tanh(sigma / self.delta)

    @property
    def width(self):
        return self.delta


def make_switching(kind, delta) -> AbstractSwitching:
    """A switching function from a name or an instance.

    Arguments:
        kind: 'boundary', 'unit', 'tanh' or an `AbstractSwitching` (returned as is).
        delta: the width for 'boundary' and 'tanh'.

    Returns:
        An `AbstractSwitching`.

    Raises:
        ValueError: an unknown name.
    """
    if isinstance(kind, AbstractSwitching):
        return kind
    table = {"boundary": lambda: BoundaryLayer(delta), "unit": UnitVector, "tanh": lambda: Tanh(delta)}
    if kind not in table:
        raise ValueError(f"switching must be one of {sorted(table)} or an AbstractSwitching, got {kind!r}")
    return table[kind]()
