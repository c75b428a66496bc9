"""Tunable gains: the controllers' gains as unconstrained pytrees (log units) that design the controller.

Poles are p = -exp(raw), so every tuned pole stays real and in the open left half-plane;
the PISMC gammas, delta and surface weights c3 are exp(raw), so they stay positive.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ...ijc import DEFAULT_POLES as IJC_POLES
from ...ijc import IJC
from ...pismc import DEFAULT_DELTA, DEFAULT_GAMMAS, PISMC
from ...pismc import DEFAULT_POLES as PISMC_POLES
from ...schedule import Scheduled
from ..gains import per_knot


class PISMCGains(eqx.Module):
    """PISMC's gains in log units (docs/model.md 5).

    Attributes:
        raw_poles: (N, 3) the sliding surfaces' poles -exp(raw_poles), rad/s.
        raw_gammas: (3,) the reaching-law gains exp(raw_gammas).
        raw_delta: () the boundary layer exp(raw_delta).
        raw_c3: (N,) the surface weights c3 = exp(raw_c3), or None where they follow the poles.
    """

    raw_poles: jax.Array
    raw_gammas: jax.Array
    raw_delta: jax.Array
    raw_c3: jax.Array | None = None

    @classmethod
    def from_values(cls, n_joints=3, poles=PISMC_POLES, gammas=DEFAULT_GAMMAS, delta=DEFAULT_DELTA, c3=None,
                    tune_c3=False, plant=None, reference=None) -> PISMCGains:  # fmt: skip
        """The tunable form of given gains.

        Arguments:
            n_joints: the arm's joints N.
            poles: (3,) or (N, 3) real negative poles, rad/s.
            gammas: (3,) reaching-law gains.
            delta: the boundary layer.
            c3: (N,) surface weights to tune, or None.
            tune_c3: tune c3 too, starting from the design's (needs `plant` and `reference`).
            plant: the nominal plant (for `tune_c3` without `c3`).
            reference: the motion (for `tune_c3` without `c3`).

        Returns:
            The gains in log units.
        """
        poles = np.broadcast_to(np.asarray(poles, dtype=float), (n_joints, 3))
        if np.any(poles >= 0) or np.iscomplexobj(poles):
            raise ValueError(f"poles must be real and negative (rad/s) to be tuned, got {poles.tolist()}")
        if tune_c3 and c3 is None:
            c3 = np.asarray(PISMC.design(plant, reference).c[:, 2::3].max(axis=1))
        raw_c3 = None if c3 is None else jnp.log(jnp.broadcast_to(jnp.asarray(c3, dtype=float), (n_joints,)))
        return cls(jnp.log(-jnp.asarray(poles)), jnp.log(jnp.asarray(gammas, dtype=float)),
                   jnp.log(jnp.asarray(delta, dtype=float)), raw_c3)  # fmt: skip

    def values(self) -> dict:
        """The gains themselves: poles (rad/s), gammas, delta and, where tuned, c3."""
        out = dict(poles=-jnp.exp(self.raw_poles), gammas=jnp.exp(self.raw_gammas), delta=jnp.exp(self.raw_delta))
        if self.raw_c3 is not None:
            out["c3"] = jnp.exp(self.raw_c3)
        return out

    def design(self, plant, reference) -> PISMC:
        """The controller these gains design for `plant` along `reference` (differentiable)."""
        return PISMC.design(plant, reference, **self.values())

    def to_json(self) -> dict:
        """The gains file's form (`jaxhydro.studies.gains`)."""
        v = {k: np.asarray(x).tolist() for k, x in self.values().items()}
        return {"controller": "pismc", **v}


class IJCGains(eqx.Module):
    """IJC's gains in log units (docs/model.md 6).

    Attributes:
        raw_poles: (N, 3) the closed loop's poles -exp(raw_poles), rad/s.
    """

    raw_poles: jax.Array

    @classmethod
    def from_values(cls, n_joints=3, poles=IJC_POLES, **_) -> IJCGains:
        """The tunable form of `poles` ((3,) or (N, 3), real negative, rad/s); other gains are ignored."""
        poles = np.broadcast_to(np.asarray(poles, dtype=float), (n_joints, 3))
        if np.any(poles >= 0):
            raise ValueError(f"poles must be real and negative (rad/s) to be tuned, got {poles.tolist()}")
        return cls(jnp.log(-jnp.asarray(poles)))

    def values(self) -> dict:
        """The poles (rad/s)."""
        return dict(poles=-jnp.exp(self.raw_poles))

    def design(self, plant, reference) -> IJC:
        """The controller these gains design for `plant` along `reference` (differentiable)."""
        return IJC.design(plant, reference, **self.values())

    def to_json(self) -> dict:
        """The gains file's form (`jaxhydro.studies.gains`)."""
        return {"controller": "ijc", "poles": np.asarray(self.values()["poles"]).tolist()}


GAINS = {"pismc": PISMCGains, "ijc": IJCGains}


class ScheduledGains(eqx.Module):
    """Gains scheduled over the motion (`jaxhydro.schedule.Scheduled`).

    Attributes:
        gains: `PISMCGains` or `IJCGains` with a leading knot axis (K) on every leaf: PISMC at
            K knots has 13 K parameters (16 K with c3).
        knots: the K knot times, s (static: not tuned).
    """

    gains: PISMCGains | IJCGains
    knots: tuple = eqx.field(static=True)

    @classmethod
    def constant(cls, gains, knots) -> ScheduledGains:
        """The same `gains` at every one of `knots` (s): a schedule that starts where fixed gains are."""
        k = len(knots)
        return cls(jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (k,) + a.shape), gains),
                   tuple(float(t) for t in knots))  # fmt: skip

    def values(self) -> dict:
        """Every knot's gains, each with a leading knot axis."""
        return self.gains.values()

    def design(self, plant, reference) -> Scheduled:
        """The scheduled controller: each knot's design, interpolated in time."""
        return Scheduled(jnp.asarray(self.knots), eqx.filter_vmap(lambda g: g.design(plant, reference))(self.gains))

    def to_json(self) -> dict:
        """The gains file's form, with "knots"."""
        return {**self.gains.to_json(), "knots": list(self.knots)}

    def roughness(self) -> jax.Array:
        """The sum of the squared steps of every raw gain (log units) from one knot to the next."""
        return sum(jnp.sum(jnp.diff(a, axis=0) ** 2) for a in jax.tree_util.tree_leaves(self.gains))


def initial_gains(name: str, plant, reference, gains: dict | None = None, tune_c3: bool = False,
                  schedule: int = 0, t_final: float = 3.0):  # fmt: skip
    """The tunable gains of controller `name` a tuning starts from.

    Arguments:
        name: "pismc" or "ijc".
        plant: the nominal plant.
        reference: the motion.
        gains: a gains dict to start from (default: the controller's defaults); a scheduled
            one (with "knots") is taken as it is.
        tune_c3: PISMC: tune the surface weights c3 too.
        schedule: 0 for fixed gains, or K >= 2 knots evenly spaced on [0, t_final], each
            starting at `gains`.
        t_final: the simulated time, s (the last knot of a schedule).

    Returns:
        `PISMCGains`, `IJCGains` or `ScheduledGains`.
    """
    if name not in GAINS:
        raise ValueError(f"unknown controller {name!r}; choose from {sorted(GAINS)}")
    if not isinstance(schedule, (int, np.integer)) or schedule < 0 or schedule == 1:
        raise ValueError(f"schedule must be 0 (fixed gains) or a number of knots >= 2, got {schedule!r}")
    kw = {k: v for k, v in (gains or {}).items() if k != "controller"}
    knots, per = per_knot(kw)
    if knots is not None:  # one gains set per knot
        if schedule:
            raise ValueError("the start gains are already scheduled (they have 'knots'): leave schedule at 0")
        sets = [GAINS[name].from_values(plant.n_joints, tune_c3=tune_c3, plant=plant, reference=reference, **g)
                for g in per]  # fmt: skip
        return ScheduledGains(jax.tree_util.tree_map(lambda *a: jnp.stack(a), *sets), tuple(knots))
    g = GAINS[name].from_values(plant.n_joints, tune_c3=tune_c3, plant=plant, reference=reference, **kw)
    return ScheduledGains.constant(g, np.linspace(0.0, t_final, schedule)) if schedule else g
