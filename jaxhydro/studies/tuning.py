"""Gradient-based gain tuning: optax through the closed loop, over a batch of sampled plants.

* Tunable gains (`PISMCGains`, `IJCGains`): pole locations p = -exp(raw) (open
  left half-plane by construction, real poles), gammas = exp(raw),
  delta = exp(raw), optionally the surface weights c3 = exp(raw). `design`
  builds the controller from them (differentiably); `to_json` writes the
  gains file (`jaxhydro.studies.gains`).
* The robust cost (`Cost`): per sample, the squared tracking error (sum of the
  joints' mean square error, in units of `error_scale`^2), a control-effort term,
  penalties for valve saturation, |P_L| near Ps and total variation of U above a
  cap, and (PISMC) the sampled-loop margin of docs/model.md 8 above `margin_cap`
  (computed on the reference, `design.sampled_loop_margin`: the loop chatters
  past about 2.2). A failed sample costs `failure_cost`. The batch is reduced
  by the mean or by CVaR (the mean of the worst `alpha` fraction; `smoothing`
  rounds its kinks, which stall a line search). `chattering_gradient="margin"`: a
  chattering sample's gradient is its margin term's alone (its rollout's is chaotic).
* `tail_value_and_grad`: the CVaR's gradient through its costliest samples only (the
  weights from a forward pass over the batch): what `tune(tail=M)` steps on.
* `tune`: adam (any optax optimizer) on that cost, gradient clipping, fresh
  plant samples every step or a fixed batch. A step whose cost or gradient is
  not finite, whose gradient norm explodes against its recent history, or whose
  cost jumps past `jump_factor` x the recent median (the chattering cliffs) is
  rejected: the parameters stay, the step size is halved. Every `eval_every`
  steps the parameters are scored on a fixed evaluation batch; the best scored
  (the start included) are returned, so the tuner never returns parameters
  worse than its start on that batch. A directional finite difference every
  `check_every` steps tells whether the gradient still describes the cost
  (it does not past the chattering boundary: the loop is chaotic there).
  Checkpoints every `checkpoint_every` steps; `resume=True` continues. Or
  method "lbfgs": optax's L-BFGS direction on a fixed batch with a backtracking
  line search on forward costs (no step raises the batch cost). Batches can
  hold the vertices of the uncertainty box (`vertices`), where rare failures live.
* `assess` / `evaluate` / `verdict`: gains scored by the exact cost on held-out
  plants and under `unseen_conditions` (faster, heavier, weaker), against the start.
* `baselines`: CMA-ES and Nelder-Mead on the same cost and budget, counted in
  forward-rollout equivalents (`forward_equivalents`).
* Gain scheduling (`ScheduledGains`, `schedule=K`): one gains set per knot time,
  the controller interpolating their designs (`jaxhydro.schedule.Scheduled`): 13 K
  parameters for PISMC, where a derivative-free method's cost grows with the dimension.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import pickle
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from .. import design as design_lib
from ..ijc import DEFAULT_POLES as IJC_POLES
from ..ijc import IJC
from ..pismc import DEFAULT_DELTA, DEFAULT_GAMMAS, PISMC
from ..pismc import DEFAULT_POLES as PISMC_POLES
from ..rollout import Status
from ..schedule import Scheduled
from ..utils import compile_concurrently
from . import batch as batch_lib
from .batch import SampleRollout
from .gains import per_knot
from .worstcase import DEFAULT_GRADIENT_BATCH, _Hashable, _Values, gradient_rollout


# --- tunable gains -------------------------------------------------------------------
class PISMCGains(eqx.Module):
    """raw_poles (N, 3): poles -exp(raw) rad/s; raw_gammas (3,); raw_delta (); raw_c3 (N,) or None."""

    raw_poles: jax.Array
    raw_gammas: jax.Array
    raw_delta: jax.Array
    raw_c3: jax.Array | None = None

    @classmethod
    def from_values(cls, n_joints=3, poles=PISMC_POLES, gammas=DEFAULT_GAMMAS, delta=DEFAULT_DELTA, c3=None,
                    tune_c3=False, plant=None, reference=None) -> PISMCGains:  # fmt: skip
        poles = np.broadcast_to(np.asarray(poles, dtype=float), (n_joints, 3))
        if np.any(poles >= 0) or np.iscomplexobj(poles):
            raise ValueError(f"poles must be real and negative (rad/s) to be tuned, got {poles.tolist()}")
        if tune_c3 and c3 is None:
            c3 = np.asarray(PISMC.design(plant, reference).c[:, 2::3].max(axis=1))
        raw_c3 = None if c3 is None else jnp.log(jnp.broadcast_to(jnp.asarray(c3, dtype=float), (n_joints,)))
        return cls(jnp.log(-jnp.asarray(poles)), jnp.log(jnp.asarray(gammas, dtype=float)),
                   jnp.log(jnp.asarray(delta, dtype=float)), raw_c3)  # fmt: skip

    def values(self) -> dict:
        out = dict(poles=-jnp.exp(self.raw_poles), gammas=jnp.exp(self.raw_gammas), delta=jnp.exp(self.raw_delta))
        if self.raw_c3 is not None:
            out["c3"] = jnp.exp(self.raw_c3)
        return out

    def design(self, plant, reference) -> PISMC:
        return PISMC.design(plant, reference, **self.values())

    def to_json(self) -> dict:
        v = {k: np.asarray(x).tolist() for k, x in self.values().items()}
        return {"controller": "pismc", **v}


class IJCGains(eqx.Module):
    """raw_poles (N, 3): poles -exp(raw) rad/s."""

    raw_poles: jax.Array

    @classmethod
    def from_values(cls, n_joints=3, poles=IJC_POLES, **_) -> IJCGains:
        poles = np.broadcast_to(np.asarray(poles, dtype=float), (n_joints, 3))
        if np.any(poles >= 0):
            raise ValueError(f"poles must be real and negative (rad/s) to be tuned, got {poles.tolist()}")
        return cls(jnp.log(-jnp.asarray(poles)))

    def values(self) -> dict:
        return dict(poles=-jnp.exp(self.raw_poles))

    def design(self, plant, reference) -> IJC:
        return IJC.design(plant, reference, **self.values())

    def to_json(self) -> dict:
        return {"controller": "ijc", "poles": np.asarray(self.values()["poles"]).tolist()}


GAINS = {"pismc": PISMCGains, "ijc": IJCGains}


class ScheduledGains(eqx.Module):
    """Gains scheduled over the motion (`jaxhydro.schedule.Scheduled`): `gains` (PISMCGains
    or IJCGains) with a leading knot axis (K) on every leaf, designed at each knot time
    `knots` (s, static: not tuned). PISMC at K knots: 13 K parameters (16 K with c3)."""

    gains: PISMCGains | IJCGains
    knots: tuple = eqx.field(static=True)

    @classmethod
    def constant(cls, gains, knots) -> ScheduledGains:
        """The same gains at every knot (a schedule that starts where fixed gains are)."""
        k = len(knots)
        return cls(jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (k,) + a.shape), gains),
                   tuple(float(t) for t in knots))  # fmt: skip

    def values(self) -> dict:
        return self.gains.values()

    def design(self, plant, reference) -> Scheduled:
        return Scheduled(jnp.asarray(self.knots), eqx.filter_vmap(lambda g: g.design(plant, reference))(self.gains))

    def to_json(self) -> dict:
        return {**self.gains.to_json(), "knots": list(self.knots)}

    def roughness(self) -> jax.Array:
        """Sum of the squared steps of every raw gain (log units) from one knot to the next."""
        return sum(jnp.sum(jnp.diff(a, axis=0) ** 2) for a in jax.tree_util.tree_leaves(self.gains))


def initial_gains(name: str, plant, reference, gains: dict | None = None, tune_c3: bool = False,
                  schedule: int = 0, t_final: float = 3.0):  # fmt: skip
    """Tunable gains of controller `name`, starting from a gains dict (default: the defaults).
    schedule K >= 2: the gains scheduled over K knots evenly spaced on [0, t_final], each
    starting at the dict's gains; a scheduled dict (with "knots") is taken as it is."""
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


# --- the robust cost ----------------------------------------------------------------
def _f(x):
    return jnp.asarray(x, dtype=float)


def _size(draws) -> int:
    """Samples in a batch of draws (name -> (K, ...))."""
    return len(next(iter(draws.values())))


class Cost(eqx.Module):
    """Weights and caps of the per-sample cost (dimensionless terms, summed). The weights
    are traced leaves: changing them does not recompile."""

    error_scale: jax.Array = eqx.field(default=1e-4, converter=_f)  # rad: tracking = sum_j rms_j^2 / scale^2
    effort: jax.Array = eqx.field(default=1e-3, converter=_f)  # x sum_j (rms U_j / U_max)^2
    saturation: jax.Array = eqx.field(default=10.0, converter=_f)  # x sum_j fraction of samples at the limit
    pressure: jax.Array = eqx.field(default=100.0, converter=_f)  # x sum_j relu(peak |P_L| / Ps - cap)^2
    pressure_cap: jax.Array = eqx.field(default=0.8, converter=_f)
    tv: jax.Array = eqx.field(default=1.0, converter=_f)  # x mean_j relu(TV(U_j) / (T tv_cap) - 1)^2
    tv_cap: jax.Array = eqx.field(default=20.0, converter=_f)  # V/s per joint (smooth runs: 2-3)
    margin: jax.Array = eqx.field(default=1e3, converter=_f)  # x relu(m - cap)^2, docs/model.md 8 (PISMC)
    margin_cap: jax.Array = eqx.field(default=1.6, converter=_f)  # chatter starts near 2.2; a faster motion
    # raises m, and gains tuned to a cap of 2.0 chattered on 9 of 512 plants at 90 % of the motion's time
    failure_cost: jax.Array = eqx.field(default=1e4, converter=_f)  # a failed sample (no gradient)
    roughness: jax.Array = eqx.field(default=0.0, converter=_f)  # x sum of squared raw-gain steps between
    # neighbouring knots of a gain schedule (`ScheduledGains.roughness`; fixed gains: 0), added to the batch cost
    bandwidth: jax.Array = eqx.field(default=100.0, converter=_f)  # x sum over the poles of
    # relu(|p| / pole_cap - 1)^2, added to the batch cost (a prior on the design, no sample in it)
    pole_cap: jax.Array = eqx.field(default=800.0, converter=_f)  # rad/s (inf: no cap). The box does not
    # see it: gains tuned without it put joint 2's fastest pole at -1,154 rad/s (|p| Ts = 1.15) and failed
    # 3 of 512 plants beyond the box's payload; the same gains with that pole at -800 failed none
    reduce: str = eqx.field(default="cvar", static=True)  # "mean" or "cvar"
    alpha: float = eqx.field(default=0.1, static=True)  # CVaR level: the mean of the worst alpha fraction
    smoothing: float = eqx.field(default=0.0, static=True)  # CVaR's kinks smoothed over this fraction of it
    # "margin" (PISMC): a chattering sample's gradient is its margin term's alone (`_chattering_gradient`);
    # "exact": its own. IJC (no margin term, no switching) always takes its own
    chattering_gradient: str = eqx.field(default="margin", static=True)

    def __check_init__(self):
        if self.reduce not in ("mean", "cvar"):
            raise ValueError(f"reduce must be 'mean' or 'cvar', got {self.reduce!r}")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.chattering_gradient not in ("exact", "margin"):
            raise ValueError(f"chattering_gradient must be 'exact' or 'margin', got {self.chattering_gradient!r}")

    def to_json(self) -> dict:
        """Every weight, cap and setting (what a report records of the cost it tuned)."""
        return {f.name: (float(v) if isinstance(v, jax.Array) else v)
                for f in dataclasses.fields(self) for v in [getattr(self, f.name)]}  # fmt: skip

    def per_sample(self, result, plant, t_final):
        s = result.summary
        n = s.rms_error.shape[-1]
        u_max = jnp.where(jnp.isfinite(plant.u_max), plant.u_max, 10.0)
        terms = dict(
            tracking=jnp.sum(s.rms_error**2) / self.error_scale**2,
            effort=self.effort * jnp.sum((s.rms_u / u_max) ** 2),
            saturation=self.saturation * jnp.sum(s.saturated_fraction),
            pressure=self.pressure * jnp.sum(jax.nn.relu(s.peak_load_pressure / plant.actuators.Ps - self.pressure_cap) ** 2),
            tv=self.tv * jnp.sum(jax.nn.relu(s.u_total_variation / (t_final * self.tv_cap) - 1.0) ** 2) / n,
        )  # fmt: skip
        ok = result.status == Status.FINISHED
        total = sum(terms.values())
        return jnp.where(ok, total, self.failure_cost), terms, ok, result.chattering

    def reduce_batch(self, costs):
        if self.reduce == "mean":
            return jnp.mean(costs)
        k = max(1, int(np.ceil(self.alpha * costs.shape[0])))
        exact = jnp.mean(jnp.sort(costs)[-k:])
        if not self.smoothing:
            return exact
        # tau follows the batch's own CVaR but is held fixed in the gradient (differentiated, its
        # kinks through the exact CVaR stalled the L-BFGS line search after 25 steps)
        return _smooth_cvar(costs, k, self.smoothing * jax.lax.stop_gradient(jnp.abs(exact)) + 1e-12)


def _smooth_cvar(costs, k, tau):
    """min_t t + sum_i tau softplus((c_i - t) / tau) / k (Rockafellar-Uryasev with the hinge
    smoothed over tau: the mean of the worst k as tau -> 0, smooth in the costs). t* solves
    sum_i sigmoid((c_i - t) / tau) = k (bisection, not differentiated: at t* the value's
    derivative in t is zero, so its gradient is sum_i sigmoid((c_i - t*) / tau) / k dc_i)."""
    c = jax.lax.stop_gradient(costs)

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        above = jnp.sum(jax.nn.sigmoid((c - mid) / tau)) > k  # t too low
        return jnp.where(above, mid, lo), jnp.where(above, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 100, bisect, (jnp.min(c) - 50 * tau, jnp.max(c) + 50 * tau))
    t = 0.5 * (lo + hi)
    return t + jnp.sum(tau * jax.nn.softplus((costs - t) / tau)) / k


def _chattering_gradient(cost, margin_term, chattering):
    """`cost`'s value, with the gradient of `margin_term` alone where the sample chatters.
    Past the chattering boundary the sampled loop is chaotic and the exact gradient of its
    rollout is noise, huge and of either sign, set by rounding: at the default gains, on 96
    training plants of which 6 chatter, the exact gradient (norm 7.4e5 in log-gain units)
    computed sharded over 2 devices and on one device came out opposite (cosine -0.99998),
    and a central difference of the cost along the first gave -8.2e3; with the chattering
    plants' margin terms instead the two agree to 1e-4. The margin term, a function of the
    design and the plant (docs/model.md 8), is smooth there and points out of the region."""
    return jnp.where(chattering, jax.lax.stop_gradient(cost - margin_term) + margin_term, cost)


class Objective(eqx.Module):
    """The batch cost of gains: design on the nominal plant, roll out every sample."""

    rollout: SampleRollout
    reference: object
    nominal: object
    uncertainty_values: object  # draws -> parameter values (a static-hashable wrapper)
    cost: Cost
    t_final: float = eqx.field(static=True)
    margin_ts: jax.Array
    mesh: object = eqx.field(static=True, default=None)  # a 1-D "batch" mesh: samples split over its devices

    def per_sample(self, gains, draws) -> dict:
        """Each sample's cost and what it is made of: cost, terms (name -> (K,)), ok,
        chattering, status, margin (PISMC, else 0), worst_rms / worst_max (rad, the
        worst joint), tv (V, TV(U) summed over the joints), pressure (peak |P_L| / Ps)."""
        ctrl = gains.design(self.nominal, self.reference)
        ro = eqx.tree_at(lambda r: r.controller, self.rollout, ctrl)

        def one(ro, d):
            values = self.uncertainty_values(d)
            plant = ro.plant_for(values)  # built once: the rollout and the margin share it
            result = ro.simulate(plant)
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
                        margin=margin, worst_rms=jnp.max(s.rms_error), worst_max=jnp.max(s.max_error),
                        tv=jnp.sum(s.u_total_variation),
                        pressure=jnp.max(s.peak_load_pressure / plant.actuators.Ps))  # fmt: skip

        per_sample = jax.vmap(one, in_axes=(None, 0))
        n = _size(draws)
        if self.mesh is not None and self.mesh.size > 1 and n % self.mesh.size == 0 and n >= 8 * self.mesh.size:
            # each device runs its share as its own program (XLA's automatic partitioning of this
            # program hung on 2 CPU devices with eigvalsh in the margin, and doubled its compile)
            per_sample = jax.shard_map(per_sample, mesh=self.mesh, in_specs=(P(), P("batch")), out_specs=P("batch"),
                                       check_vma=False)
        return per_sample(ro, draws)

    def __call__(self, gains, draws):
        """(batch cost, aux): aux holds the mean of each cost term, n_failed, the largest
        margin, n_chattering and `costs`, every sample's own cost."""
        s = self.per_sample(gains, draws)
        terms = {k: jnp.mean(v) for k, v in s["terms"].items()}
        priors = self._priors(gains)  # on the gains themselves, not a sample's cost
        terms.update(priors)
        total = self.cost.reduce_batch(s["cost"]) + sum(priors.values())
        aux = dict(terms=terms, n_failed=jnp.sum(~s["ok"]), margin=jnp.max(s["margin"]),
                   n_chattering=jnp.sum(s["chattering"]), costs=s["cost"])  # fmt: skip
        return total, aux

    def _priors(self, gains) -> dict:
        """The cost's terms on the gains alone: bandwidth (poles faster than `Cost.pole_cap`)
        and, for a schedule, roughness."""
        poles = jnp.abs(gains.values()["poles"])
        out = dict(bandwidth=self.cost.bandwidth * jnp.sum(jax.nn.relu(poles / self.cost.pole_cap - 1.0) ** 2))
        if isinstance(gains, ScheduledGains):
            out["roughness"] = self.cost.roughness * gains.roughness()
        return out

    def _prior(self, gains):
        return sum(self._priors(gains).values())

    def weighted(self, gains, draws, weights):
        """sum_i weights_i cost_i over `draws` plus the priors on the gains: with the weights
        the batch reduction gives each sample (held fixed), the same gradient as the batch
        cost over the samples it weighs (`tail_value_and_grad`)."""
        return jnp.sum(weights * self.per_sample(gains, draws)["cost"]) + self._prior(gains)


def make_objective(plant, gains, reference, uncertainty, t_final=3.0, dt=1e-3, cost: Cost | None = None,
                   devices=None, checkpoint: bool | None = None, batch: int | None = None) -> Objective:  # fmt: skip
    """The batch cost `objective(gains, draws) -> (cost, aux)` of `tune`, for gains of the
    kind of `gains` (the start), plants from `uncertainty` around the nominal `plant`; a
    batch that divides evenly, 8 or more samples per device, is split over `devices`
    (default: the local devices). `checkpoint`: the reverse-mode scheme of the loop
    (`worstcase.gradient_rollout`; None: chosen by the memory it would keep for `batch`
    samples, the most differentiated at once, `worstcase.use_segments`)."""
    ro = gradient_rollout(plant, gains.design(plant, reference), reference, uncertainty, t_final, dt, checkpoint, batch)
    return Objective(ro, reference, plant, _Values(_Hashable(uncertainty), plant), cost if cost is not None else Cost(),
                     float(t_final), jnp.linspace(0.0, t_final, 61),
                     Mesh(np.array(devices or jax.local_devices()), ("batch",)))  # fmt: skip


def _with_vertices(draws, uncertainty, plant, vertices, seed=0):
    if not vertices:
        return draws
    v = uncertainty.vertices(plant, max_vertices=vertices, seed=seed)
    return {n: np.concatenate([np.asarray(draws[n]), v[n]]) for n in draws}


def evaluation_draws(uncertainty, plant, seed, batch, vertices=0):
    """The fixed evaluation batch `tune` scores gains on (seed as given to `tune`): `batch`
    random plants, then up to `vertices` vertices of the support (`Uncertainty.vertices`)."""
    d = uncertainty.draws(jax.random.fold_in(jax.random.PRNGKey(seed), 1), np.arange(batch), plant)
    return _with_vertices(d, uncertainty, plant, vertices)


def training_draws(uncertainty, plant, seed, batch, step=None, vertices=0):
    """The plants of one tuning step: the fixed training batch (step None) or step's fresh
    one, `batch` random plants each, then up to `vertices` vertices of the support (where
    the box has more, a fresh batch takes its own random subset of them)."""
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
    """The cost of `gains` over `draws` (name -> (K, ...), e.g. held-out plants), reduced
    like the tuning cost (CVaR or mean), with the statistics of the finished samples:
    worst-joint max and RMS error (rad), TV(U) summed over the joints (V), peak
    |P_L| / Ps; failures by status; chattering count; and `outcome_cost`, the same
    reduction without the margin term (PISMC), the cost of what the runs did: the margin
    is a predictor of chattering, and on a condition the gains were not tuned for (a
    faster motion raises m) it can charge runs in which the detector finds none. Run
    `chunk` samples at a time (one compiled shape, the last chunk padded)."""
    from .montecarlo import FAILURES, _stats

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
    """((cost, aux), gradient) of `objective` at gains: one compiled program per objective
    structure (objectives built with the same settings share it)."""
    return eqx.filter_value_and_grad(objective, has_aux=True)(gains, draws)


@eqx.filter_jit
def forward(objective: Objective, gains, draws):
    """(cost, aux) of `objective` at gains, compiled like `value_and_grad`."""
    return objective(gains, draws)


@eqx.filter_jit
def _weighted_grad(objective: Objective, gains, draws, weights):
    return eqx.filter_grad(lambda g: objective.weighted(g, draws, weights))(gains)


@eqx.filter_jit
def _batch_weights(cost: Cost, costs):
    return jax.grad(cost.reduce_batch)(costs)


def tail_value_and_grad(objective: Objective, gains, draws, tail: int, forwarded=None):
    """((cost, aux), gradient, info) of the batch cost like `value_and_grad`, the gradient
    taken through only the `tail` costliest samples. A CVaR weighs only the worst of a
    batch (the exact one the worst ceil(alpha K) with 1 / k each, the smoothed one by a
    sigmoid of its distance to the threshold), so the forward costs of the whole batch
    (`forward`, or `forwarded`: its result at these gains and draws, e.g. the accepted
    trial of a line search) give each sample's weight, dc/dc_i, and the reverse pass runs
    over the `tail` heaviest only: the gradient is exact when the rest weigh nothing (the
    exact CVaR with tail >= ceil(alpha K)); info["dropped_weight"] is the weight left out
    (of 1)."""
    value, aux = forwarded if forwarded is not None else forward(objective, gains, draws)
    costs = np.asarray(aux["costs"])
    w = np.asarray(_batch_weights(objective.cost, jnp.asarray(costs)))
    order = np.argsort(np.where(np.isnan(costs), np.inf, costs), kind="stable")
    top = np.sort(order[-tail:])
    sub = {n: np.asarray(v)[top] for n, v in draws.items()}
    grad = _weighted_grad(objective, gains, sub, jnp.asarray(w[top]))
    dropped = float(np.sum(w) - np.sum(w[top]))
    return (value, aux), grad, dict(tail=int(tail), dropped_weight=max(dropped, 0.0))


def _finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))


def _norm(tree) -> float:
    return float(np.sqrt(sum(float(np.sum(np.asarray(x) ** 2)) for x in jax.tree_util.tree_leaves(tree))))


@dataclasses.dataclass
class TuneResult:
    gains: object  # the best evaluated gains (PISMCGains / IJCGains)
    start: object
    history: list  # per step: cost, grad_norm, accepted, reason, eval cost where scored
    best_eval: float
    start_eval: float
    warnings: list
    wall_s: float
    start_rollouts: int = 0  # forward sample rollouts spent scoring the start

    def rollouts(self) -> dict:
        """Sample rollouts spent in all: {"gradient": ..., "forward": ...}."""
        out = dict(gradient=0, forward=self.start_rollouts)
        for h in self.history:
            for k in out:
                out[k] += h.get("rollouts", {}).get(k, 0)
        return out


def _axpy(a, x, y):
    """a x + y over pytrees of gains."""
    return jax.tree_util.tree_map(lambda u, v: a * u + v, x, y)


def _dot(x, y) -> float:
    return float(sum(float(np.sum(np.asarray(u) * np.asarray(v)))
                     for u, v in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y))))  # fmt: skip


_LBFGS = optax.chain(optax.scale_by_lbfgs(memory_size=10), optax.scale(-1.0))  # the direction -H g
_lbfgs_update = jax.jit(_LBFGS.update)
METHODS = ("adam", "lbfgs")


def tune(plant, controller: str, reference, uncertainty, *, method="adam", optimizer=None, steps=200,
         batch=DEFAULT_GRADIENT_BATCH, fresh_samples=True, seed=0, t_final=3.0, dt=1e-3, init: dict | None = None,
         tune_c3=False, schedule=0,
         cost: Cost | None = None, vertices=0, eval_vertices=None, clip=1.0, max_step=0.5, max_backtracks=8, eval_every=10,
         eval_batch=None, check_every=25, jump_factor=5.0, max_rejections=10, checkpoint_every=10, out=None,
         tail=0, resume=False, progress=True, log=print) -> TuneResult:  # fmt: skip
    """Tune `controller` ('pismc' or 'ijc') on `plant` (the nominal) against `uncertainty`.

    method "adam": `optimizer` (an optax transformation, default adam(0.02)) after
    clipping the gradient's global norm to `clip`, on `batch` plants per step (fresh
    samples each step unless fresh_samples=False). method "lbfgs": optax's L-BFGS
    direction on the fixed batch, its length capped at `max_step` (log-gain units)
    and halved until the batch cost decreases (Armijo; at most `max_backtracks`
    forward evaluations): no step raises the cost, a chattering cliff included; where
    no decrease is found the memory is reset and a new fixed batch drawn (a stall is
    often a kink of the batch's CVaR), and three stalls in a row end the run.
    vertices: every batch also holds up to this many vertices of the support
    (`Uncertainty.vertices`; a fresh batch its own subset where the box has more): the
    rare corners where a plant fails are seen. The evaluation batch holds
    `eval_vertices` (default: 64 where vertices > 0, else none). init: a gains dict to start from (default: the
    controller's defaults). tail > 0 (CVaR only): each step's gradient through the `tail`
    costliest samples of its batch only, the weights from a forward pass over the whole
    batch (`tail_value_and_grad`; L-BFGS reuses its line search's accepted trial for it);
    exact where the rest weigh nothing. schedule K >= 2: tune gains scheduled over the motion, one
    set per knot at K times evenly spaced on [0, t_final] (`ScheduledGains`, 13 K
    parameters for PISMC), all starting at init's. Each history record counts the sample rollouts spent
    (`rollouts`: "gradient" through value-and-gradient, "forward" cost only).
    Returns a `TuneResult`; with `out`, writes out/checkpoint.pkl and
    out/history.json every `checkpoint_every` steps.
    """
    eval_vertices = (64 if vertices else 0) if eval_vertices is None else eval_vertices
    for name, v, lo in (("steps", steps, 1), ("batch", batch, 1), ("eval_every", eval_every, 1),
                        ("checkpoint_every", checkpoint_every, 1), ("vertices", vertices, 0),
                        ("eval_vertices", eval_vertices, 0), ("tail", tail, 0),
                        ("max_backtracks", max_backtracks, 1)):  # fmt: skip
        if not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "lbfgs" and optimizer is not None:
        raise ValueError("method 'lbfgs' takes no optimizer (its step is set by the line search: max_step)")
    if not max_step > 0:
        raise ValueError(f"max_step must be > 0 (log-gain units), got {max_step}")
    if tail and (cost or Cost()).reduce != "cvar":
        raise ValueError("tail needs the CVaR reduction (cost.reduce='cvar'): the mean weighs every sample")
    fresh_samples = fresh_samples and method == "adam"
    optimizer = optax.chain(optax.clip_by_global_norm(clip), optimizer or optax.adam(0.02)) if method == "adam" else _LBFGS
    gains0 = initial_gains(controller, plant, reference, init, tune_c3, schedule, t_final)
    objective = make_objective(plant, gains0, reference, uncertainty, t_final, dt, cost, batch=batch + vertices)
    eval_draws = evaluation_draws(uncertainty, plant, seed, eval_batch or batch, eval_vertices)
    fixed = training_draws(uncertainty, plant, seed, batch, vertices=vertices)
    tail = tail if 0 < tail < _size(fixed) else 0  # a tail of the whole batch is the plain gradient

    def batch_draws(k):
        if fresh_samples:
            return training_draws(uncertainty, plant, seed, batch, k, vertices)
        n = sum(bool(h.get("batch_refreshed")) for h in history)  # L-BFGS: a new fixed batch after each stall
        return fixed if n == 0 else training_draws(uncertainty, plant, seed, batch, n - 1, vertices)

    def score(g):
        return float(forward(objective, g, eval_draws)[0])

    def checkpoint(n_done):
        if ckpt is not None:
            _save(ckpt, (gains, opt_state, history, best, best_eval, start_eval, lr_scale, n_done, warnings))

    ckpt = pathlib.Path(out) / "checkpoint.pkl" if out is not None else None
    start = time.perf_counter()
    resuming = resume and ckpt is not None and ckpt.exists()
    if resuming:
        with open(ckpt, "rb") as f:
            st = pickle.load(f)
        gains, opt_state, history, best, best_eval, start_eval, lr_scale, k0, warnings = st
        log(f"  resumed at step {k0} from {ckpt}")
    else:
        gains, opt_state = gains0, optimizer.init(gains0)
    # the cost's programs compiled at once (one per core), before their first calls
    if tail:
        sub = {n: np.asarray(v)[:tail] for n, v in fixed.items()}
        shapes = lambda d: {n: np.shape(v) for n, v in d.items()}
        batches = [fixed] + ([eval_draws] if shapes(eval_draws) != shapes(fixed) else [])  # one program per shape
        compile_concurrently([_weighted_grad.lower(objective, gains, sub, jnp.ones(tail))]
                             + [forward.lower(objective, gains, d) for d in batches])
    else:
        compile_concurrently(f.lower(objective, gains, d) for f, d in ((value_and_grad, fixed), (forward, eval_draws)))
    if not resuming:
        start_eval = score(gains0)
        best, best_eval, history, lr_scale, k0, warnings = gains0, start_eval, [], 1.0, 0, []
    from tqdm.auto import tqdm

    bar = tqdm(range(k0, steps), desc=f"tune {controller} ({method})", disable=not progress, initial=k0, total=steps)
    rejections = 0
    last_good = (gains, opt_state)
    carried = None  # (gains, draws, forward result): the line search's accepted trial
    for k in bar:
        stop = False
        draws = batch_draws(k)
        if tail:
            reuse = carried if carried is not None and carried[0] is gains and carried[1] is draws else None
            (value, aux), grad, tail_info = tail_value_and_grad(objective, gains, draws, tail,
                                                                reuse[2] if reuse else None)  # fmt: skip
            spent = dict(gradient=tail, forward=0 if reuse else _size(draws))
        else:
            (value, aux), grad = value_and_grad(objective, gains, draws)
            spent, tail_info = dict(gradient=_size(draws), forward=0), {}
        value, gnorm = float(value), _norm(grad)
        accepted = [h for h in history if h["accepted"]]
        recent = [h["cost"] for h in accepted[-10:]]
        norms = [h["grad_norm"] for h in accepted[-10:]]
        reason = None
        if not (np.isfinite(value) and _finite(grad)):
            reason = "non-finite cost or gradient"
        elif method == "adam" and recent and value > jump_factor * np.median(recent):
            reason = f"cost jumped {value / np.median(recent):.1f}x (a chattering cliff?)"
        elif method == "adam" and len(norms) >= 3 and gnorm > 1e3 * np.median(norms):
            reason = f"gradient norm {gnorm:.3g} exploded ({gnorm / np.median(norms):.0f}x its recent median)"
        rec = dict(step=k, cost=value, grad_norm=gnorm, accepted=reason is None, reason=reason,
                   margin=float(aux["margin"]), n_failed=int(aux["n_failed"]), n_chattering=int(aux["n_chattering"]),
                   terms={t: float(v) for t, v in aux["terms"].items()}, gains=gains.to_json(), rollouts=spent,
                   **tail_info)  # fmt: skip
        if reason is None and method == "lbfgs":
            new, opt_state, info = _line_search(objective, gains, grad, value, draws, opt_state, max_step,
                                                max_backtracks)  # fmt: skip
            carried = (new, draws, info.pop("forwarded")) if new is not None else None
            spent["forward"] += info.pop("forward_rollouts")
            rec.update(info)
            if new is None:
                rejections += 1
                rec["accepted"] = False
                rec["reason"] = reason = info["line_search"]
                rec["batch_refreshed"] = True  # a stall is often a kink of this batch's CVaR: new plants move it
                warnings.append(f"step {k}: {reason}; L-BFGS memory reset, a new training batch")
                if rejections >= 3:
                    warnings.append(f"stopped at step {k}: no decrease on three batches in a row (converged, or at "
                                    "a chattering cliff where the gradient no longer describes the cost)")  # fmt: skip
                    stop = True
            else:
                rejections, gains = 0, new
        elif reason is None:
            rejections = 0
            last_good = (gains, opt_state)
            updates, opt_state = optimizer.update(grad, opt_state, gains)
            updates = jax.tree_util.tree_map(lambda u: lr_scale * u, updates)
            new = optax.apply_updates(gains, updates)
            if k % check_every == 0 and gnorm > 0:
                rec["directional_check"] = _directional_check(objective, gains, grad, draws, value)
                spent["forward"] += 2 * _size(draws)
                if not rec["directional_check"]["agrees"]:
                    warnings.append(f"step {k}: the gradient disagrees with a finite difference along it "
                                    f"({rec['directional_check']}); the loop may be past the chattering boundary")  # fmt: skip
            gains = new
        else:  # back to the last accepted point, with half the step
            rejections += 1
            lr_scale *= 0.5
            gains, opt_state = last_good
            warnings.append(f"step {k}: rejected ({reason}); back to the last accepted gains, step size x{lr_scale:g}")
            if rejections >= max_rejections:
                warnings.append(f"stopped after {rejections} rejected steps in a row")
                stop = True
        if stop:  # scored after the loop
            history.append(rec)
            checkpoint(k + 1)
            break
        if (k + 1) % eval_every == 0 or k + 1 == steps:
            e = score(gains)
            spent["forward"] += _size(eval_draws)
            rec["eval_cost"] = e
            if np.isfinite(e) and e < best_eval:
                best, best_eval = gains, e
        history.append(rec)
        bar.set_postfix(cost=f"{value:.4g}", best=f"{best_eval:.4g}")
        if (k + 1) % checkpoint_every == 0 or k + 1 == steps:
            checkpoint(k + 1)
    bar.close()
    if history and "eval_cost" not in history[-1]:  # stopped early: score the last
        e = score(gains)
        history[-1]["eval_cost"] = e
        history[-1]["rollouts"]["forward"] += _size(eval_draws)
        if np.isfinite(e) and e < best_eval:
            best, best_eval = gains, e
    for w in warnings[-5:]:
        log("  " + w)
    return TuneResult(best, gains0, history, best_eval, start_eval, warnings, time.perf_counter() - start,
                      _size(eval_draws))  # fmt: skip


def _line_search(objective, gains, grad, value, draws, state, max_step, max_backtracks):
    """One L-BFGS step: the direction from optax's L-BFGS memory (steepest descent where
    it is not a descent direction), its length capped at max_step and halved until the
    cost falls by the Armijo condition. Returns (new gains or None, state, info)."""
    direction, new_state = _lbfgs_update(grad, state, gains)
    slope = _dot(grad, direction)
    if not (np.isfinite(slope) and slope < 0):  # curvature lost (non-convex): restart the memory
        direction, slope = jax.tree_util.tree_map(lambda g: -g, grad), -_norm(grad) ** 2
        new_state = _LBFGS.init(gains)
    length = _norm(direction)
    alpha = min(1.0, max_step / length) if length > 0 else 0.0
    n = 0
    for _ in range(max_backtracks):
        trial = _axpy(alpha, direction, gains)
        fwd = forward(objective, trial, draws)
        f = float(fwd[0])
        n += 1
        if np.isfinite(f) and f <= value + 1e-4 * alpha * slope:
            return trial, new_state, dict(step_length=alpha * length, trial_cost=f, trials=n,
                                          forward_rollouts=n * _size(draws), forwarded=fwd)  # fmt: skip
        alpha *= 0.5
    return None, _LBFGS.init(gains), dict(line_search=f"no decrease along the L-BFGS direction in {n} halvings",
                                          trials=n, forward_rollouts=n * _size(draws))  # fmt: skip


def _directional_check(objective, gains, grad, draws, value, rel_step=1e-3):
    """Compare the gradient along its own direction with a central difference of the cost."""
    gnorm = _norm(grad)
    direction = jax.tree_util.tree_map(lambda g: g / gnorm, grad)
    h = rel_step
    fp = float(forward(objective, _axpy(h, direction, gains), draws)[0])
    fm = float(forward(objective, _axpy(-h, direction, gains), draws)[0])
    fd = (fp - fm) / (2 * h)
    return dict(gradient=gnorm, finite_difference=fd, agrees=bool(np.isfinite(fd) and abs(fd - gnorm) <= 0.5 * abs(gnorm)))


def _save(path, state):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(jax.device_get(state), f)
    os.replace(tmp, path)
    hist = path.with_name("history.json")
    hist.write_text(json.dumps(state[2], indent=0, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


# --- the CLI's whole job: tune, evaluate on held-out plants, write the report ----------
def unseen_conditions(reference, uncertainty) -> dict:
    """Conditions the tuner never sees: name -> (description, reference, uncertainty).
    faster: the same motion in 90 % of the time (accelerations x1.23: the default gains
    already chatter on a quarter of the plants there, and nearly all at 80 %); heavier: payload
    10-15 kg (the tuned box ends at 10); weaker: supply pressure and bulk modulus at
    75-90 % of nominal (the box: 90-110 %)."""
    from ..reference import CycloidalReference
    from .uncertainty import Uncertainty, Uniform

    d = uncertainty.dists
    return {
        "faster": ("the motion in 90 % of its time", CycloidalReference(reference.q_start, reference.q_goal,
                                                                          0.9 * reference.duration), uncertainty),
        "heavier": ("payload uniform 10-15 kg", reference, Uncertainty({**d, "payload": Uniform(10.0, 15.0)})),
        "weaker": ("Ps and beta_e uniform 0.75-0.9 x nominal", reference,
                   Uncertainty({**d, "Ps": Uniform(0.75, 0.9, relative=True),
                                "beta_e": Uniform(0.75, 0.9, relative=True)})),
    }  # fmt: skip


def evaluate(plant, reference, uncertainty, candidates: dict, n_samples=512, seed=10_000, t_final=3.0, dt=1e-3,
             cost=None, conditions=None) -> dict:  # fmt: skip
    """`assess` every candidate (name -> gains) on `n_samples` independent plants (the
    held-out set, `seed`) and under each unseen condition (`unseen_conditions` by
    default). Returns {"held_out": {name: assessment}, "unseen": {condition:
    {"description", name: assessment}}}."""
    conditions = unseen_conditions(reference, uncertainty) if conditions is None else conditions
    cost = dataclasses.replace(cost if cost is not None else Cost(), smoothing=0.0)  # scored by the exact CVaR
    g0 = next(iter(candidates.values()))
    out = {}
    for cond, (desc, ref, unc) in [("held_out", ("the tuning box", reference, uncertainty))] + list(conditions.items()):
        objective = make_objective(plant, g0, ref, unc, t_final, dt, cost)
        draws = unc.draws(jax.random.PRNGKey(seed), np.arange(n_samples), plant)
        out[cond] = dict(description=desc, **{name: assess(objective, g, draws) for name, g in candidates.items()})
    return dict(held_out=out.pop("held_out"), unseen=out)


def verdict(evaluation: dict, start="start") -> dict:
    """Each candidate against the start: held-out cost drop (and outcome cost's, see
    `assess`), held-out q99 worst-joint RMS ratio, and per unseen condition the cost and
    outcome cost ratios, the q99 RMS ratio, the TV(U) median
    ratio (chattering: > 2), chattering and failed counts."""
    def ratios(block, name):
        a, b = block[start], block[name]
        q = lambda x: x["worst_joint_rms_error_rad"]["q99"]
        tv = lambda x: x["u_total_variation_volt"]["q50"]
        return dict(cost_ratio=b["cost"] / a["cost"], outcome_cost_ratio=b["outcome_cost"] / a["outcome_cost"],
                    rms_q99_ratio=(q(b) / q(a)) if q(a) and q(b) else None,
                    tv_median_ratio=(tv(b) / tv(a)) if tv(a) and tv(b) else None, n_chattering=b["n_chattering"],
                    n_failed=b["n_failed"])  # fmt: skip

    names = [n for n in evaluation["held_out"] if n not in (start, "description")]
    return {name: dict(held_out=ratios(evaluation["held_out"], name),
                       unseen={c: ratios(blk, name) for c, blk in evaluation["unseen"].items()}) for name in names}


def run(plant, controller, reference, uncertainty, out, *, steps=200, batch=DEFAULT_GRADIENT_BATCH, holdout=512, seed=0,
        learning_rate=0.02, t_final=3.0, dt=1e-3, init=None, resume=False, progress=True, log=print,
        baseline_methods=(), method="adam", **kw) -> dict:  # fmt: skip
    """`tune`, then the start, the tuned gains (and the baselines' at the same budget)
    on `holdout` independent plants and under `unseen_conditions`; writes
    out/gains.json, out/report.json, out/history.json and figures."""
    from .. import plotting
    from . import montecarlo

    # a bad gains file or schedule is refused before anything is written
    initial_gains(controller, plant, reference, init, schedule=kw.get("schedule", 0), t_final=t_final)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    optimizer = optax.adam(learning_rate) if method == "adam" else None
    res = tune(plant, controller, reference, uncertainty, method=method, optimizer=optimizer, steps=steps,
               batch=batch, seed=seed, t_final=t_final, dt=dt, init=init, out=out, resume=resume,
               progress=progress, log=log, **kw)  # fmt: skip
    gains = res.gains.to_json()
    (out / "gains.json").write_text(json.dumps(gains, indent=1))
    candidates = {"start": res.start, "tuned": res.gains}
    report = dict(
        controller=controller, method=method, steps=steps, batch=batch, vertices=kw.get("vertices", 0), seed=seed,
        schedule=kw.get("schedule", 0), n_parameters=int(sum(np.size(a) for a in jax.tree_util.tree_leaves(res.start))),
        learning_rate=learning_rate, tail=kw.get("tail", 0), t_final=t_final, uncertainty=uncertainty.to_json(),
        cost=(kw.get("cost") or Cost()).to_json(),
        start_gains=res.start.to_json(), tuned_gains=gains, eval_cost=dict(start=res.start_eval, tuned=res.best_eval),
        wall_s=res.wall_s, rollouts=res.rollouts(), warnings=res.warnings,
        rejected_steps=sum(not h["accepted"] for h in res.history),
    )  # fmt: skip
    if baseline_methods:
        report["baselines"] = _compare(plant, controller, reference, uncertainty, res, batch, seed, t_final, dt,
                                       kw.get("cost"), kw.get("vertices", 0), baseline_methods, out, log)  # fmt: skip
        for m, r in report["baselines"].items():
            if isinstance(r, dict) and "gains" in r:
                candidates[m] = initial_gains(controller, plant, reference, r["gains"])
    conditions = unseen_conditions(reference, uncertainty)
    log(f"  held-out evaluation: {holdout} plants and {len(conditions)} unseen conditions, {', '.join(candidates)}")
    ev = evaluate(plant, reference, uncertainty, candidates, holdout, seed + 10_000, t_final, dt, kw.get("cost"),
                  conditions)  # fmt: skip
    report.update(held_out=dict(n_samples=holdout, seed=seed + 10_000, **ev["held_out"]), unseen=ev["unseen"],
                  verdict=verdict(ev))  # fmt: skip
    (out / "report.json").write_text(json.dumps(report, indent=1))
    acc = [h for h in res.history if h["accepted"]]
    scored = [h for h in res.history if "eval_cost" in h]
    plotting.curves({"batch cost (accepted steps)": ([h["step"] for h in acc], [h["cost"] for h in acc]),
                     "evaluation-batch cost": ([h["step"] for h in scored], [h["eval_cost"] for h in scored])},
                    out / "fig_cost.png", xlabel="step", ylabel="cost", title=f"tuning {controller} ({method})")  # fmt: skip
    ctrls = {"start": res.start.design(plant, reference), "tuned": res.gains.design(plant, reference)}
    mc = montecarlo.monte_carlo(plant, ctrls, reference, uncertainty, holdout, seed=seed + 10_000,
                                chunk=min(holdout, 1024), t_final=t_final, dt=dt, progress=progress)  # fmt: skip
    bands = {f"{controller} {k}": montecarlo.envelope(mc.metrics[k]) for k in ctrls}
    plotting.error_envelopes(mc.t_envelope, bands, out / "fig_envelopes.png",
                             f"Held-out plants ({holdout}): start against tuned gains")  # fmt: skip
    return report


# --- derivative-free baselines on the same cost ---------------------------------------
def gradient_cost_ratio(objective: Objective, gains, draws, repeats=5, tail=0) -> float:
    """What one sample rollout through value-and-gradient costs in forward sample rollouts,
    measured: the time of one value-and-gradient of the batch over that of its forward cost;
    with `tail`, the tail gradient's pass over `tail` samples (`tail_value_and_grad`, its
    forward pass over the batch counted apart) per sample over the batch's forward per sample.
    Timed in `repeats` back-to-back pairs (gradient, forward), the median of the pairs'
    ratios: the 2-core VM's speed drifts within minutes, and with every gradient repeat
    timed before the forward ones a drift went into the ratio (the same command's read 9.6
    and 6.75 in two runs an hour apart, and with it the baselines' budget)."""
    n = _size(draws)
    if tail:
        sub, w = {k: np.asarray(v)[:tail] for k, v in draws.items()}, jnp.full(tail, 1.0 / tail)
        grad = lambda: _weighted_grad(objective, gains, sub, w)
    else:
        grad = lambda: value_and_grad(objective, gains, draws)
    fwd = lambda: forward(objective, gains, draws)

    def timed(f):
        t = time.perf_counter()
        jax.block_until_ready(f())
        return time.perf_counter() - t

    jax.block_until_ready(grad())
    jax.block_until_ready(fwd())
    ratios = [(timed(grad) / (tail or n)) / (timed(fwd) / n) for _ in range(repeats)]
    return float(np.median(ratios))


def baselines(objective: Objective, gains0, draws, budget_rollouts: int, *, methods=("cma-es", "nelder-mead"),
              seed=0, sigma0=0.3, log=print) -> dict:  # fmt: skip
    """Minimise the same cost on the batch `draws` with derivative-free methods, each given
    `budget_rollouts` forward rollouts (batch size per cost evaluation). Returns per method
    {"best_cost", "gains", "evaluations", "curve": [(rollouts, wall_s, best cost), ...]}."""
    from jax.flatten_util import ravel_pytree

    flat0, unravel = ravel_pytree(gains0)
    fwd = lambda g, d: forward(objective, g, d)
    k = _size(draws)
    n_evals = max(1, budget_rollouts // k)
    out = {}
    for method in methods:
        curve, best = [], [np.inf, np.asarray(flat0)]
        start = time.perf_counter()

        def f(x):
            v = float(fwd(unravel(jnp.asarray(x)), draws)[0])
            v = v if np.isfinite(v) else 1e30
            if v < best[0]:
                best[0], best[1] = v, np.asarray(x)
            curve.append(((len(curve) + 1) * k, time.perf_counter() - start, best[0]))
            return v

        if method == "cma-es":
            try:
                import cma
            except ImportError as exc:
                raise ImportError("the CMA-ES baseline needs the cma package (pip install 'jaxhydro[tune]')") from exc
            es = cma.CMAEvolutionStrategy(np.asarray(flat0), sigma0, {"maxfevals": n_evals, "seed": seed + 1,
                                                                       "verbose": -9})  # fmt: skip
            while not es.stop() and len(curve) < n_evals:
                xs = es.ask()
                if len(xs) > n_evals - len(curve):  # the budget ends inside this generation
                    for x in xs[: n_evals - len(curve)]:
                        f(x)
                    break
                es.tell(xs, [f(x) for x in xs])
        elif method == "nelder-mead":
            from scipy.optimize import minimize

            minimize(f, np.asarray(flat0), method="Nelder-Mead", options=dict(maxfev=n_evals, xatol=1e-6, fatol=1e-9))
        else:
            raise ValueError(f"unknown baseline {method!r}; choose from ('cma-es', 'nelder-mead')")
        out[method] = dict(best_cost=best[0], gains=unravel(jnp.asarray(best[1])).to_json(), evaluations=len(curve),
                           curve=curve)  # fmt: skip
        log(f"  baseline {method}: best cost {best[0]:.4g} after {len(curve)} evaluations ({len(curve) * k} rollouts)")
    return out


def forward_equivalents(rollouts: dict, ratio: float) -> float:
    """Sample rollouts in forward-rollout equivalents: a gradient one costs `ratio`."""
    return rollouts["forward"] + ratio * rollouts["gradient"]


def _compare(plant, controller, reference, uncertainty, res, batch, seed, t_final, dt, cost, vertices, methods, out,
             log):  # fmt: skip
    """The baselines on the tuner's fixed training batch (the one L-BFGS minimises) with
    the gradient run's budget in forward-rollout equivalents; writes out/baselines.json
    and the cost-against-budget and cost-against-wall-time figures."""
    from .. import plotting

    objective = make_objective(plant, res.start, reference, uncertainty, t_final, dt, cost, batch=batch + vertices)
    draws = training_draws(uncertainty, plant, seed, batch, vertices=vertices)
    tail = next((h["tail"] for h in res.history if "tail" in h), 0)
    ratio = gradient_cost_ratio(objective, res.start, draws, tail=tail)
    budget = int(forward_equivalents(res.rollouts(), ratio))
    log(f"  baselines: gradient/forward ratio {ratio:.2f}, budget {budget} forward rollouts each")
    base = baselines(objective, res.start, draws, budget, methods=methods, seed=seed, log=log)
    # the gradient run's own curve: its best cost so far against what it had spent
    spent, best = res.start_rollouts, res.start_eval
    curve = [(spent, None, best)]
    for h in res.history:
        spent += forward_equivalents(h["rollouts"], ratio)
        if "eval_cost" in h:
            best = min(best, h["eval_cost"])
            curve.append((spent, None, best))
    result = dict(ratio=ratio, budget_rollouts=budget, gradient=dict(best_cost=res.best_eval, curve=curve), **base)
    (pathlib.Path(out) / "baselines.json").write_text(json.dumps(result, indent=1))
    series = {"gradient (evaluation batch)": ([c[0] for c in curve], [c[2] for c in curve])}
    series.update({f"{m} (training batch)": ([c[0] for c in r["curve"]], [c[2] for c in r["curve"]])
                   for m, r in base.items()})  # fmt: skip
    plotting.curves(series, pathlib.Path(out) / "fig_baselines.png", xlabel="forward-rollout equivalents",
                    ylabel="best cost so far", title="gradient against derivative-free, same cost and budget")
    wall = {m: ([c[1] for c in r["curve"]], [c[2] for c in r["curve"]]) for m, r in base.items()}
    plotting.curves(wall, pathlib.Path(out) / "fig_baselines_wall.png", xlabel="wall time (s)",
                    ylabel="best cost on the training batch", title=f"derivative-free baselines (gradient run: "
                    f"{res.wall_s:.0f} s)")  # fmt: skip
    return {k: v for k, v in result.items() if k not in base} | {
        m: {kk: vv for kk, vv in r.items() if kk != "curve"} for m, r in base.items()}
