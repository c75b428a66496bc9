"""Gain scheduling over the motion: a controller designed at K knot times, interpolated in time.

    C(t) = (1 - w) C_k + w C_{k+1},    w = (t - t_k) / (t_{k+1} - t_k),  t_k <= t <= t_{k+1}

for every designed array of the controller (PISMC's K, C (A_bar + B_bar K), gammas,
boundary layer, ...; IJC's K), held at the end values outside [t_0, t_{K-1}]. With
the surface weights c3 the same at every knot, PISMC's K and integral gain are
linear in the characteristic-polynomial coefficients of its poles
(`controller.place_poles`), so the interpolated design is the design for the
interpolated coefficients. Designed like any controller (a batch of designs with a
leading knot axis, e.g. `jax.vmap` of `PISMC.design`), stepped like any
controller: the rollout asks `at(t)` for the gains in force.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _checks
from .controller import AbstractController


def _inexact(a) -> bool:
    return eqx.is_array(a) and jnp.issubdtype(a.dtype, jnp.inexact)


def check_knots(knots, where: str = "knots") -> None:
    """Check a schedule's knot times.

    Arguments:
        knots: concrete times, s.
        where: what the error message names.

    Raises:
        ValueError: unless there are at least 2 finite, strictly increasing times.
    """
    k = np.asarray(knots, dtype=float)
    if k.ndim != 1 or len(k) < 2 or not np.all(np.isfinite(k)) or not np.all(np.diff(k) > 0):
        raise ValueError(f"{where} must be at least 2 finite, strictly increasing times (s), got {k.tolist()}")


class Scheduled(AbstractController):
    """A controller designed at K knot times, its designed arrays interpolated linearly in time.

    `Scheduled.stack` builds one from a list of controllers.

    Arguments:
        knots: (K,) times, s, strictly increasing, K >= 2.
        designs: a controller whose array leaves carry a leading knot axis (K): the design
            in force at each knot (e.g. `jax.vmap` of `PISMC.design`).

    Raises:
        TypeError: `designs` is not a controller (or is itself a schedule).
        ValueError: bad knots, or an array of `designs` without the knot axis.
    """

    knots: Float[Array, " k"]
    designs: AbstractController
    n_g: Float[Array, " n"]

    def __init__(self, knots, designs: AbstractController):
        if _checks.is_concrete(knots):
            check_knots(knots)
        knots = jnp.asarray(knots, dtype=float)
        if not isinstance(designs, AbstractController) or isinstance(designs, Scheduled):
            raise TypeError(f"designs must be a (batched) controller, got {type(designs).__name__}")
        for leaf in jax.tree_util.tree_leaves(eqx.filter(designs, _inexact)):
            if leaf.shape[:1] != knots.shape:
                raise ValueError(f"every array of designs must have a leading knot axis of {knots.shape[0]}, "
                                 f"got one of shape {leaf.shape}")  # fmt: skip
        self.knots, self.designs, self.n_g = knots, designs, designs.n_g[0]

    @classmethod
    def stack(cls, knots, controllers) -> Scheduled:
        """The schedule of a list of controllers of one kind, one per knot.

        Arguments:
            knots: (K,) times, s.
            controllers: K controllers of the same kind and structure.

        Returns:
            The `Scheduled` controller.
        """
        if len(controllers) != len(knots):
            raise ValueError(f"one controller per knot: {len(knots)} knots, {len(controllers)} controllers")
        static = eqx.filter(controllers[0], _inexact, inverse=True)
        stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[eqx.filter(c, _inexact) for c in controllers])
        return cls(knots, eqx.combine(stacked, static))

    def weights(self, t) -> Float[Array, " k"]:
        """The knots' interpolation weights at a time (two neighbours, summing to 1).

        Arguments:
            t: time, s.

        Returns:
            (K,) weights.
        """
        kn = self.knots
        i = jnp.clip(jnp.searchsorted(kn, t, side="right") - 1, 0, kn.shape[0] - 2)
        w = jnp.clip((t - kn[i]) / (kn[i + 1] - kn[i]), 0.0, 1.0)
        idx = jnp.arange(kn.shape[0])
        return jnp.where(idx == i, 1.0 - w, 0.0) + jnp.where(idx == i + 1, w, 0.0)

    def at(self, t) -> AbstractController:
        """The design in force at a time: each array the weighted sum of its knots' values
        (elementwise products, no gather: reverse mode needs no scatter per step).

        Arguments:
            t: time, s.

        Returns:
            A controller of the designs' kind, with fixed gains.
        """
        w = self.weights(jnp.asarray(t, self.knots.dtype))
        mix = lambda a: jnp.tensordot(w.astype(a.dtype), a, axes=1) if _inexact(a) else a
        return jax.tree_util.tree_map(mix, self.designs)

    def law(self, x, xd, jd, xi):
        """Not defined: the law depends on time, so ask `at(t)` for the design in force.

        Raises:
            TypeError: always.
        """
        raise TypeError("a Scheduled controller's law depends on time: use controller.at(t).law(...)")
