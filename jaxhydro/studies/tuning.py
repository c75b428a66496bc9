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
  by the mean or by CVaR (the mean of the worst `alpha` fraction).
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
  Checkpoints every `checkpoint_every` steps; `resume=True` continues.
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

from .. import design as design_lib
from ..ijc import DEFAULT_POLES as IJC_POLES, IJC
from ..pismc import DEFAULT_DELTA, DEFAULT_GAMMAS, DEFAULT_POLES as PISMC_POLES, PISMC
from ..rollout import Status
from .batch import SampleRollout


# --- tunable gains -------------------------------------------------------------------
class PISMCGains(eqx.Module):
    """raw_poles (N, 3): poles -exp(raw) rad/s; raw_gammas (3,); raw_delta (); raw_c3 (N,) or None."""

    raw_poles: jax.Array
    raw_gammas: jax.Array
    raw_delta: jax.Array
    raw_c3: jax.Array | None = None

    @classmethod
    def from_values(cls, n_joints=3, poles=PISMC_POLES, gammas=DEFAULT_GAMMAS, delta=DEFAULT_DELTA, c3=None,
                    tune_c3=False, plant=None, reference=None) -> "PISMCGains":  # fmt: skip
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
    def from_values(cls, n_joints=3, poles=IJC_POLES, **_) -> "IJCGains":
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


def initial_gains(name: str, plant, reference, gains: dict | None = None, tune_c3: bool = False):
    """Tunable gains of controller `name`, starting from a gains dict (default: the defaults)."""
    if name not in GAINS:
        raise ValueError(f"unknown controller {name!r}; choose from {sorted(GAINS)}")
    kw = {k: v for k, v in (gains or {}).items() if k != "controller"}
    return GAINS[name].from_values(plant.n_joints, tune_c3=tune_c3, plant=plant, reference=reference, **kw)


# --- the robust cost ----------------------------------------------------------------
def _f(x):
    return jnp.asarray(x, dtype=float)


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
    margin_cap: jax.Array = eqx.field(default=2.0, converter=_f)
    failure_cost: jax.Array = eqx.field(default=1e4, converter=_f)  # a failed sample (no gradient)
    reduce: str = eqx.field(default="cvar", static=True)  # "mean" or "cvar"
    alpha: float = eqx.field(default=0.1, static=True)  # CVaR level: the mean of the worst alpha fraction

    def __check_init__(self):
        if self.reduce not in ("mean", "cvar"):
            raise ValueError(f"reduce must be 'mean' or 'cvar', got {self.reduce!r}")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")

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
        return jnp.mean(jnp.sort(costs)[-k:])


class Objective(eqx.Module):
    """The batch cost of gains: design on the nominal plant, roll out every sample."""

    rollout: SampleRollout
    reference: object
    nominal: object
    uncertainty_values: object  # draws -> parameter values (a static-hashable wrapper)
    cost: Cost
    t_final: float = eqx.field(static=True)
    margin_ts: jax.Array

    def __call__(self, gains, draws):
        ctrl = gains.design(self.nominal, self.reference)
        ro = eqx.tree_at(lambda r: r.controller, self.rollout, ctrl)

        def one(d):
            values = self.uncertainty_values(d)
            plant = ro.plant_for(values)  # built once: the rollout and the margin share it
            cost, terms, ok, chattering = self.cost.per_sample(ro.simulate(plant), plant, self.t_final)
            margin = jnp.zeros((), cost.dtype)
            if isinstance(ctrl, PISMC):  # on this sample's plant: a stiffer one has less margin
                margin = design_lib.sampled_loop_margin(plant, ctrl, self.reference, self.margin_ts, spec=ro.spec)
                terms["margin"] = self.cost.margin * jax.nn.relu(margin - self.cost.margin_cap) ** 2
                cost = cost + terms["margin"]
            return cost, terms, ok, chattering, margin

        costs, terms, ok, chattering, margin = jax.vmap(one)(draws)
        total = self.cost.reduce_batch(costs)
        aux = dict(terms={k: jnp.mean(v) for k, v in terms.items()}, n_failed=jnp.sum(~ok), margin=jnp.max(margin),
                   n_chattering=jnp.sum(chattering & ok))  # fmt: skip
        return total, aux


def make_objective(plant, gains, reference, uncertainty, t_final=3.0, dt=1e-3, cost: Cost | None = None) -> Objective:
    """The batch cost `objective(gains, draws) -> (cost, aux)` of `tune`, for gains of the
    kind of `gains` (the start), plants from `uncertainty` around the nominal `plant`."""
    from .worstcase import _Hashable, _Values

    n_steps = int(round(t_final / dt))
    ro = SampleRollout.build(plant, gains.design(plant, reference), reference, uncertainty, t_final, dt,
                             save_every=n_steps, checkpoint=True)  # fmt: skip
    return Objective(ro, reference, plant, _Values(_Hashable(uncertainty), plant), cost if cost is not None else Cost(),
                     float(t_final), jnp.linspace(0.0, t_final, 61))  # fmt: skip


def evaluation_draws(uncertainty, plant, seed, batch):
    """The fixed evaluation batch `tune` scores gains on (seed as given to `tune`)."""
    return uncertainty.draws(jax.random.fold_in(jax.random.PRNGKey(seed), 1), np.arange(batch), plant)


@eqx.filter_jit
def value_and_grad(objective: Objective, gains, draws):
    """((cost, aux), gradient) of `objective` at gains: one compiled program per objective
    structure (objectives built with the same settings share it)."""
    return eqx.filter_value_and_grad(objective, has_aux=True)(gains, draws)


@eqx.filter_jit
def forward(objective: Objective, gains, draws):
    """(cost, aux) of `objective` at gains, compiled like `value_and_grad`."""
    return objective(gains, draws)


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


def tune(plant, controller: str, reference, uncertainty, *, optimizer=None, steps=200, batch=64,
         fresh_samples=True, seed=0, t_final=3.0, dt=1e-3, init: dict | None = None, tune_c3=False,
         cost: Cost | None = None, clip=1.0, eval_every=10, eval_batch=None, check_every=25, jump_factor=5.0,
         max_rejections=10, checkpoint_every=10, out=None, resume=False, progress=True, log=print) -> TuneResult:  # fmt: skip
    """Tune `controller` ('pismc' or 'ijc') on `plant` (the nominal) against `uncertainty`.

    optimizer: an optax transformation (default adam(0.02)) applied after clipping
    the gradient's global norm to `clip`. batch: plants per step (fresh samples each
    step unless fresh_samples=False). init: a gains dict to start from (default:
    the controller's defaults). Returns a `TuneResult`; with `out`, writes
    out/checkpoint.pkl and out/history.json every `checkpoint_every` steps.
    """
    for name, v, lo in (("steps", steps, 1), ("batch", batch, 1), ("eval_every", eval_every, 1),
                        ("checkpoint_every", checkpoint_every, 1)):  # fmt: skip
        if not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    optimizer = optax.chain(optax.clip_by_global_norm(clip), optimizer or optax.adam(0.02))
    gains0 = initial_gains(controller, plant, reference, init, tune_c3)
    objective = make_objective(plant, gains0, reference, uncertainty, t_final, dt, cost)
    key = jax.random.PRNGKey(seed)
    eval_draws = evaluation_draws(uncertainty, plant, seed, eval_batch or batch)
    fixed = uncertainty.draws(jax.random.fold_in(key, 2), np.arange(batch), plant)

    def batch_draws(k):
        if not fresh_samples:
            return fixed
        return uncertainty.draws(jax.random.fold_in(key, 3), np.arange(k * batch, (k + 1) * batch), plant)

    def score(g):
        (v, _), _ = value_and_grad(objective, g, eval_draws)
        return float(v)

    ckpt = pathlib.Path(out) / "checkpoint.pkl" if out is not None else None
    start = time.perf_counter()
    if resume and ckpt is not None and ckpt.exists():
        with open(ckpt, "rb") as f:
            st = pickle.load(f)
        gains, opt_state, history, best, best_eval, start_eval, lr_scale, k0, warnings = st
        log(f"  resumed at step {k0} from {ckpt}")
    else:
        gains, opt_state = gains0, optimizer.init(gains0)
        start_eval = score(gains0)
        best, best_eval, history, lr_scale, k0, warnings = gains0, start_eval, [], 1.0, 0, []
    from tqdm.auto import tqdm

    bar = tqdm(range(k0, steps), desc=f"tune {controller}", disable=not progress, initial=k0, total=steps)
    rejections = 0
    last_good = (gains, opt_state)
    for k in bar:
        draws = batch_draws(k)
        (value, aux), grad = value_and_grad(objective, gains, draws)
        value, gnorm = float(value), _norm(grad)
        accepted = [h for h in history if h["accepted"]]
        recent = [h["cost"] for h in accepted[-10:]]
        norms = [h["grad_norm"] for h in accepted[-10:]]
        reason = None
        if not (np.isfinite(value) and _finite(grad)):
            reason = "non-finite cost or gradient"
        elif recent and value > jump_factor * np.median(recent):
            reason = f"cost jumped {value / np.median(recent):.1f}x (a chattering cliff?)"
        elif len(norms) >= 3 and gnorm > 1e3 * np.median(norms):
            reason = f"gradient norm {gnorm:.3g} exploded ({gnorm / np.median(norms):.0f}x its recent median)"
        rec = dict(step=k, cost=value, grad_norm=gnorm, accepted=reason is None, reason=reason,
                   margin=float(aux["margin"]), n_failed=int(aux["n_failed"]), n_chattering=int(aux["n_chattering"]),
                   terms={t: float(v) for t, v in aux["terms"].items()}, gains=gains.to_json())  # fmt: skip
        if reason is None:
            rejections = 0
            last_good = (gains, opt_state)
            updates, opt_state = optimizer.update(grad, opt_state, gains)
            updates = jax.tree_util.tree_map(lambda u: lr_scale * u, updates)
            new = optax.apply_updates(gains, updates)
            if k % check_every == 0 and gnorm > 0:
                rec["directional_check"] = _directional_check(objective, gains, grad, draws, value)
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
                history.append(rec)
                break
        if (k + 1) % eval_every == 0 or k + 1 == steps:
            e = score(gains)
            rec["eval_cost"] = e
            if np.isfinite(e) and e < best_eval:
                best, best_eval = gains, e
        history.append(rec)
        bar.set_postfix(cost=f"{value:.4g}", best=f"{best_eval:.4g}")
        if ckpt is not None and ((k + 1) % checkpoint_every == 0 or k + 1 == steps):
            _save(ckpt, (gains, opt_state, history, best, best_eval, start_eval, lr_scale, k + 1, warnings))
    bar.close()
    for w in warnings[-5:]:
        log("  " + w)
    return TuneResult(best, gains0, history, best_eval, start_eval, warnings, time.perf_counter() - start)


def _directional_check(objective, gains, grad, draws, value, rel_step=1e-3):
    """Compare the gradient along its own direction with a central difference of the cost."""
    leaves = jax.tree_util.tree_leaves(grad)
    gnorm = np.sqrt(sum(float(np.sum(np.asarray(x) ** 2)) for x in leaves))
    direction = jax.tree_util.tree_map(lambda g: g / gnorm, grad)
    h = rel_step
    plus = jax.tree_util.tree_map(lambda p, d: p + h * d, gains, direction)
    minus = jax.tree_util.tree_map(lambda p, d: p - h * d, gains, direction)
    (fp, _), _ = value_and_grad(objective, plus, draws)
    (fm, _), _ = value_and_grad(objective, minus, draws)
    fd = (float(fp) - float(fm)) / (2 * h)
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
def run(plant, controller, reference, uncertainty, out, *, steps=200, batch=64, holdout=512, seed=0,
        learning_rate=0.02, t_final=3.0, dt=1e-3, init=None, resume=False, progress=True, log=print,
        baseline_methods=(), **kw) -> dict:  # fmt: skip
    """`tune`, then a Monte Carlo on `holdout` independent plants with the start and the
    tuned gains; writes out/gains.json, out/report.json, out/history.json and figures."""
    from .. import plotting
    from . import montecarlo

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = tune(plant, controller, reference, uncertainty, optimizer=optax.adam(learning_rate), steps=steps,
               batch=batch, seed=seed, t_final=t_final, dt=dt, init=init, out=out, resume=resume,
               progress=progress, log=log, **kw)  # fmt: skip
    gains = res.gains.to_json()
    (out / "gains.json").write_text(json.dumps(gains, indent=1))
    log(f"  held-out evaluation: {holdout} plants, start and tuned gains")
    ctrls = {"start": res.start.design(plant, reference), "tuned": res.gains.design(plant, reference)}
    mc = montecarlo.monte_carlo(plant, ctrls, reference, uncertainty, holdout, seed=seed + 10_000,
                                chunk=min(holdout, 1024), t_final=t_final, dt=dt, progress=progress)  # fmt: skip
    held = {k: {m: mc.summary["controllers"][k][m] for m in ("worst_joint_max_error_rad", "worst_joint_rms_error_rad",
                                                              "n_failed", "n_chattering", "failures")}
            for k in ctrls}  # fmt: skip
    report = dict(
        controller=controller, steps=steps, batch=batch, seed=seed, learning_rate=learning_rate, t_final=t_final,
        uncertainty=uncertainty.to_json(), start_gains=res.start.to_json(), tuned_gains=gains,
        eval_cost=dict(start=res.start_eval, tuned=res.best_eval), wall_s=res.wall_s, warnings=res.warnings,
        held_out=dict(n_samples=holdout, seed=seed + 10_000, **held),
        rejected_steps=sum(not h["accepted"] for h in res.history),
    )  # fmt: skip
    if baseline_methods:
        report["baselines"] = _compare(plant, controller, reference, uncertainty, res, batch, seed, t_final, dt,
                                       kw.get("cost"), baseline_methods, out, log)  # fmt: skip
    (out / "report.json").write_text(json.dumps(report, indent=1))
    plotting.curves({"batch cost (accepted steps)": ([h["step"] for h in res.history if h["accepted"]],
                                                     [h["cost"] for h in res.history if h["accepted"]]),
                     "evaluation-batch cost": ([h["step"] for h in res.history if "eval_cost" in h],
                                               [h["eval_cost"] for h in res.history if "eval_cost" in h])},
                    out / "fig_cost.png", xlabel="step", ylabel="cost", title=f"tuning {controller}")  # fmt: skip
    bands = {f"{controller} {k}": montecarlo.envelope(mc.metrics[k]) for k in ctrls}
    plotting.error_envelopes(mc.t_envelope, bands, out / "fig_envelopes.png",
                             f"Held-out plants ({holdout}): start against tuned gains")  # fmt: skip
    return report


# --- derivative-free baselines on the same cost ---------------------------------------
def gradient_cost_ratio(objective: Objective, gains, draws, repeats=3) -> float:
    """Measured time of one value-and-gradient over time of one forward cost, same batch."""
    fwd = lambda g, d: forward(objective, g, d)
    jax.block_until_ready(fwd(gains, draws))
    jax.block_until_ready(value_and_grad(objective, gains, draws))

    def timed(f):
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(f())
            ts.append(time.perf_counter() - t)
        return min(ts)

    return timed(lambda: value_and_grad(objective, gains, draws)) / timed(lambda: fwd(gains, draws))


def baselines(objective: Objective, gains0, draws, budget_rollouts: int, *, methods=("cma-es", "nelder-mead"),
              seed=0, sigma0=0.3, log=print) -> dict:  # fmt: skip
    """Minimise the same cost on the batch `draws` with derivative-free methods, each given
    `budget_rollouts` forward rollouts (batch size per cost evaluation). Returns per method
    {"best_cost", "gains", "evaluations", "curve": [(rollouts, wall_s, best cost), ...]}."""
    from jax.flatten_util import ravel_pytree

    flat0, unravel = ravel_pytree(gains0)
    fwd = lambda g, d: forward(objective, g, d)
    k = len(next(iter(draws.values())))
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


def _compare(plant, controller, reference, uncertainty, res, batch, seed, t_final, dt, cost, methods, out, log):
    """The gradient run against the baselines at an equal budget of forward-rollout
    equivalents, on the tuner's evaluation batch; writes out/baselines.json and a figure."""
    from .. import plotting

    objective = make_objective(plant, res.start, reference, uncertainty, t_final, dt, cost)
    draws = evaluation_draws(uncertainty, plant, seed, batch)
    ratio = gradient_cost_ratio(objective, res.start, draws)
    budget = int(len(res.history) * batch * ratio)
    log(f"  baselines: gradient/forward ratio {ratio:.2f}, budget {budget} forward rollouts each")
    base = baselines(objective, res.start, draws, budget, methods=methods, seed=seed, log=log)
    scored = [(h["step"], h["eval_cost"]) for h in res.history if "eval_cost" in h]
    grad_curve, best = [], res.start_eval
    for step, e in scored:
        best = min(best, e)
        grad_curve.append(((step + 1) * batch * ratio, None, best))
    result = dict(ratio=ratio, budget_rollouts=budget, gradient=dict(best_cost=res.best_eval, curve=grad_curve),
                  **base)  # fmt: skip
    (pathlib.Path(out) / "baselines.json").write_text(json.dumps(result, indent=1))
    series = {"adam (gradient)": ([c[0] for c in grad_curve], [c[2] for c in grad_curve])}
    series.update({m: ([c[0] for c in r["curve"]], [c[2] for c in r["curve"]]) for m, r in base.items()})
    plotting.curves(series, pathlib.Path(out) / "fig_baselines.png", xlabel="forward-rollout equivalents",
                    ylabel="best cost on the evaluation batch", title="gradient against derivative-free, same cost")
    wall = {m: ([c[1] for c in r["curve"]], [c[2] for c in r["curve"]]) for m, r in base.items()}
    plotting.curves(wall, pathlib.Path(out) / "fig_baselines_wall.png", xlabel="wall time (s)",
                    ylabel="best cost on the evaluation batch", title=f"derivative-free baselines (gradient run: "
                    f"{res.wall_s:.0f} s)")  # fmt: skip
    return {k: v for k, v in result.items() if k not in ("cma-es", "nelder-mead")} | {
        m: {kk: vv for kk, vv in r.items() if kk != "curve"} for m, r in base.items()}
