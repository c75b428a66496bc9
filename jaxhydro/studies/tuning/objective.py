"""The batch cost of gains and its compiled programs: forward, value and gradient, the tail gradient.

`make_objective` builds an `Objective`: gains -> design on the nominal plant -> a rollout
of every sampled plant -> `Cost` per sample -> the batch reduction plus the priors on the
gains. `evaluation_draws` and `training_draws` are the plants a tuning scores and steps on.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from ... import design as design_lib
from ...pismc import PISMC
from .. import batch as batch_lib
from ..batch import SampleRollout
from ..worstcase import _Hashable, _Values, gradient_rollout
from .cost import Cost, _chattering_gradient
from .tunable import ScheduledGains


def _size(draws) -> int:
    """Samples in a batch of draws (name -> (K, ...))."""
    return len(next(iter(draws.values())))


class Objective(eqx.Module):
    """The batch cost of gains: design on the nominal plant, roll out every sample, reduce.

    Built by `make_objective`; called as `objective(gains, draws) -> (cost, aux)`.

    Attributes:
        rollout: the sample rollout (its controller replaced by each call's design).
        reference: the motion.
        nominal: the nominal plant the gains design on.
        uncertainty_values: draws -> parameter values.
        cost: the `Cost`.
        t_final: the simulated time, s (static).
        margin_ts: the times at which PISMC's sampled-loop margin is evaluated, s.
        mesh: a 1-D "batch" mesh the samples are split over (static).
    """

    rollout: SampleRollout
    reference: object
    nominal: object
    uncertainty_values: object
    cost: Cost
    t_final: float = eqx.field(static=True)
    margin_ts: jax.Array
    mesh: object = eqx.field(static=True, default=None)

    def per_sample(self, gains, draws) -> dict:
        """Each sample's cost and what it is made of.

        Arguments:
            gains: tunable gains (`PISMCGains`, `IJCGains`, `ScheduledGains`).
            draws: name -> (K, ...) draws of the uncertainty.

        Returns:
            name -> (K, ...): cost, terms (name -> (K,)), ok, chattering, status (`Status`
            codes), t_stop (s), margin (PISMC, else 0), worst_rms / worst_max (rad, the worst
            joint), tv (V, TV(U) summed over the joints), pressure (peak |P_L| / Ps).
        """
        ctrl = gains.design(self.nominal, self.reference)
        ro = eqx.tree_at(lambda r: r.controller, self.rollout, ctrl)

        def one(ro, d, index):
            values = self.uncertainty_values(d)
            plant = ro.plant_for(values)  # built once: the rollout and the margin share it
            result = ro.simulate(plant, index)  # the sensors' noise of the batch's index-th plant
            cost, terms, ok, chattering = self.cost.per_sample(result, plant, self.t_final)
            margin = jnp.zeros((), cost.dtype)
            if isinstance(ctrl.at(0.0), PISMC):  # on this sample's plant: a stiffer one has less margin
                margin = design_lib.sampled_loop_margin(plant, ctrl, self.reference, self.margin_ts, spec=ro.spec)
                terms["margin"] = self.cost.margin * jax.nn.relu(margin - self.cost.margin_cap) ** 2
                cost = cost + terms["margin"]
            if self.cost.chattering_gradient == "margin" and "margin" in terms:  # PISMC: IJC has no
                # switching, its loop is smooth where it chatters, and no margin term to steer it
                cost = _chattering_gradient(cost, terms["margin"], chattering & ok)
            s = result.summary
            return dict(cost=cost, terms=terms, ok=ok, chattering=chattering & ok, status=result.status,
                        t_stop=result.t_stop, margin=margin, worst_rms=jnp.max(s.rms_error),
                        worst_max=jnp.max(s.max_error), tv=jnp.sum(s.u_total_variation),
                        pressure=jnp.max(s.peak_load_pressure / plant.actuators.Ps))  # fmt: skip

        per_sample = jax.vmap(one, in_axes=(None, 0, 0))
        n = _size(draws)
        if self.mesh is not None and self.mesh.size > 1 and n % self.mesh.size == 0 and n >= 8 * self.mesh.size:
            # each device runs its share as its own program: XLA's automatic partitioning of this
            # program compiles slower and can hang on CPU devices with the margin's eigvalsh
            per_sample = jax.shard_map(per_sample, mesh=self.mesh, in_specs=(P(), P("batch"), P("batch")),
                                       out_specs=P("batch"), check_vma=False)  # fmt: skip
        return per_sample(ro, draws, jnp.arange(n))

    def __call__(self, gains, draws):
        """The batch cost of `gains` over `draws`.

        Returns:
            (cost, aux): aux holds the mean of each cost term over the finished plants,
            n_failed, the largest margin, n_chattering, and per sample `costs`, `status` and
            `t_stop` (s).
        """
        s = self.per_sample(gains, draws)
        n_ok = jnp.maximum(jnp.sum(s["ok"]), 1)  # the terms' means over the plants that finished
        terms = {k: jnp.sum(jnp.where(s["ok"], v, 0.0)) / n_ok for k, v in s["terms"].items()}
        priors = self._priors(gains)  # on the gains themselves, not a sample's cost
        terms.update(priors)
        total = self.cost.reduce_batch(s["cost"]) + sum(priors.values())
        aux = dict(terms=terms, n_failed=jnp.sum(~s["ok"]), margin=jnp.max(s["margin"]),
                   n_chattering=jnp.sum(s["chattering"]), costs=s["cost"], status=s["status"],
                   t_stop=s["t_stop"])  # fmt: skip
        return total, aux

    def _priors(self, gains) -> dict:
        """The cost's terms on the gains alone: bandwidth (poles faster than `Cost.pole_cap`)
        and, for a schedule, roughness."""
        poles = jnp.abs(gains.values()["poles"])
        out = dict(bandwidth=self.cost.bandwidth * jnp.sum(jax.nn.relu(poles / self.cost.pole_cap - 1.0) ** 2))
        if isinstance(gains, ScheduledGains):
            out["roughness"] = self.cost.roughness * gains.roughness()
        return out

    def weighted(self, gains, draws, weights):
        """sum_i weights_i cost_i over `draws` plus the priors on the gains: with the weights
        the batch reduction gives each sample (held fixed), the same gradient as the batch
        cost over the samples it weighs (`tail_value_and_grad`)."""
        return jnp.sum(weights * self.per_sample(gains, draws)["cost"]) + sum(self._priors(gains).values())


def make_objective(plant, gains, reference, uncertainty, t_final=3.0, dt=1e-3, cost: Cost | None = None,
                   devices=None, checkpoint: bool | None = None, batch: int | None = None, delay: int = 0,
                   estimator=None, seed: int = 0, pressure_limit: float = 1.0) -> Objective:  # fmt: skip
    """The batch cost `objective(gains, draws) -> (cost, aux)` that `tune` minimises.

    Arguments:
        plant: the nominal plant (the gains design on it; the samples vary around it).
        gains: gains of the kind to be scored (e.g. the start).
        reference: the motion.
        uncertainty: the `Uncertainty` the draws come from.
        t_final: simulated time per sample, s.
        dt: control period, s.
        cost: the `Cost` (default: `Cost()`).
        devices: the devices a batch is split over (default: the local devices), where it
            divides evenly with 8 or more samples per device.
        checkpoint: the reverse-mode scheme of the loop (`worstcase.gradient_rollout`; None:
            chosen by the memory it would keep for `batch` samples, `worstcase.use_segments`).
        batch: the most samples differentiated at once.
        delay: control periods between a measurement and its command (`jaxhydro.simulate`).
        estimator: what the controller sees of the plant's sensors (`jaxhydro.simulate`).
        seed: the sensors' noise seed: the batch's i-th plant draws the noise of index i.
        pressure_limit: a run stops where |P_L| > pressure_limit x Ps (`jaxhydro.simulate`);
            beyond 1 (inf: never), a run past the supply is not a failure with a flat cost but
            goes on, and the cost's pressure term steers the gains away from it.

    Returns:
        The `Objective`.
    """
    ro = gradient_rollout(plant, gains.design(plant, reference), reference, uncertainty, t_final, dt, checkpoint, batch,
                          delay=delay, estimator=estimator, seed=seed, pressure_limit=pressure_limit)  # fmt: skip
    return Objective(ro, reference, plant, _Values(_Hashable(uncertainty), plant), cost if cost is not None else Cost(),
                     float(t_final), jnp.linspace(0.0, t_final, 61),
                     Mesh(np.array(devices or jax.local_devices()), ("batch",)))  # fmt: skip


def _with_vertices(draws, uncertainty, plant, vertices, seed=0):
    if not vertices:
        return draws
    v = uncertainty.vertices(plant, max_vertices=vertices, seed=seed)
    return {n: np.concatenate([np.asarray(draws[n]), v[n]]) for n in draws}


def evaluation_draws(uncertainty, plant, seed, batch, vertices=0):
    """The fixed evaluation batch `tune` scores gains on.

    Arguments:
        uncertainty: the `Uncertainty`.
        plant: the nominal plant.
        seed: the tuning's seed.
        batch: random plants.
        vertices: then up to this many vertices of the support (`Uncertainty.vertices`).

    Returns:
        name -> (batch + vertices, ...) draws.
    """
    d = uncertainty.draws(jax.random.fold_in(jax.random.PRNGKey(seed), 1), np.arange(batch), plant)
    return _with_vertices(d, uncertainty, plant, vertices)


def training_draws(uncertainty, plant, seed, batch, step=None, vertices=0):
    """The plants of one tuning step.

    Arguments:
        uncertainty: the `Uncertainty`.
        plant: the nominal plant.
        seed: the tuning's seed.
        batch: random plants.
        step: None for the fixed training batch, else the step whose fresh batch to draw.
        vertices: then up to this many vertices of the support (where the box has more, a
            fresh batch takes its own random subset of them).

    Returns:
        name -> (batch + vertices, ...) draws.
    """
    key = jax.random.PRNGKey(seed)
    if step is None:
        d = uncertainty.draws(jax.random.fold_in(key, 2), np.arange(batch), plant)
    else:
        d = uncertainty.draws(jax.random.fold_in(key, 3), np.arange(step * batch, (step + 1) * batch), plant)
    return _with_vertices(d, uncertainty, plant, vertices, seed=0 if step is None else step + 1)


@eqx.filter_jit
def _per_sample(objective: Objective, gains, draws):
    return objective.per_sample(gains, draws)


def assess(objective: Objective, gains, draws: dict, chunk: int = 256) -> dict:
    """The exact cost of `gains` over `draws` (e.g. held-out plants) and the statistics of the runs.

    The `outcome_cost` is the same reduction without the margin term (PISMC): the cost of
    what the runs did. The margin predicts chattering, and on a condition the gains were not
    tuned for (a faster motion raises it) it can charge runs in which the detector finds none.

    Arguments:
        objective: the `Objective` (its cost's reduction: CVaR or mean).
        gains: the gains to score.
        draws: name -> (K, ...) draws.
        chunk: samples run at a time (one compiled shape, the last chunk padded).

    Returns:
        n_samples, cost, outcome_cost, mean_cost, n_failed, n_chattering, failures by
        status, and quantiles over the finished samples of the worst-joint max and RMS error
        (rad), TV(U) summed over the joints (V) and peak |P_L| / Ps.
    """
    from ..montecarlo import FAILURES, _stats

    k = _size(draws)
    s = batch_lib.in_chunks(lambda part: _per_sample(objective, gains, part), draws, min(chunk, k))
    ok = s["ok"]
    outcome = s["cost"] - s["terms"].get("margin", 0.0)
    return dict(
        n_samples=k, cost=float(objective.cost.reduce_batch(jnp.asarray(s["cost"]))),
        outcome_cost=float(objective.cost.reduce_batch(jnp.asarray(outcome))),
        mean_cost=float(np.mean(s["cost"])), n_failed=int((~ok).sum()), n_chattering=int(s["chattering"].sum()),
        failures={name: int((s["status"] == code).sum()) for code, name in FAILURES.items()},
        worst_joint_max_error_rad=_stats(s["worst_max"][ok]), worst_joint_rms_error_rad=_stats(s["worst_rms"][ok]),
        u_total_variation_volt=_stats(s["tv"][ok]), peak_load_pressure_over_ps=_stats(s["pressure"][ok]),
    )  # fmt: skip


@eqx.filter_jit
def value_and_grad(objective: Objective, gains, draws):
    """The batch cost and its gradient, compiled once per objective structure.

    Arguments:
        objective: the `Objective`.
        gains: the gains (the gradient is in their raw, log units).
        draws: name -> (K, ...) draws.

    Returns:
        ((cost, aux), gradient): `Objective.__call__`'s result and a pytree like `gains`.
    """
    return eqx.filter_value_and_grad(objective, has_aux=True)(gains, draws)


@eqx.filter_jit
def forward(objective: Objective, gains, draws):
    """The batch cost alone, compiled like `value_and_grad`.

    Returns:
        (cost, aux), as `Objective.__call__`.
    """
    return objective(gains, draws)


@eqx.filter_jit
def _weighted_grad(objective: Objective, gains, draws, weights):
    return eqx.filter_grad(lambda g: objective.weighted(g, draws, weights))(gains)


@eqx.filter_jit
def _batch_weights(cost: Cost, costs):
    return jax.grad(cost.reduce_batch)(costs)


def tail_value_and_grad(objective: Objective, gains, draws, tail: int, forwarded=None):
    """The batch cost, its gradient taken through only the `tail` costliest samples.

    A CVaR weighs only the worst of a batch (the exact one the worst ceil(alpha K) with 1 / k
    each, the smoothed one by a sigmoid of its distance to the threshold), so a forward pass
    over the whole batch gives each sample's weight dc/dc_i and the reverse pass runs over
    the `tail` heaviest only: the gradient is exact where the rest weigh nothing (the exact
    CVaR with tail >= ceil(alpha K)).

    Arguments:
        objective: the `Objective` (CVaR reduction).
        gains: the gains.
        draws: name -> (K, ...) draws.
        tail: the samples the reverse pass runs over.
        forwarded: `forward`'s result at these gains and draws, where it is known (e.g. a
            line search's accepted trial); None runs it.

    Returns:
        ((cost, aux), gradient, info): info["tail"], and info["dropped_weight"], the weight
        (of 1) of the samples left out.
    """
    value, aux = forwarded if forwarded is not None else forward(objective, gains, draws)
    costs = np.asarray(aux["costs"])
    w = np.asarray(_batch_weights(objective.cost, jnp.asarray(costs)))
    order = np.argsort(np.where(np.isnan(costs), np.inf, costs), kind="stable")
    top = np.sort(order[-tail:])
    sub = {n: np.asarray(v)[top] for n, v in draws.items()}
    grad = _weighted_grad(objective, gains, sub, jnp.asarray(w[top]))
    dropped = float(np.sum(w) - np.sum(w[top]))
    return (value, aux), grad, dict(tail=int(tail), dropped_weight=max(dropped, 0.0))
