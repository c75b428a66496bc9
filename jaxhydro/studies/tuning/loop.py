"""The tuning loop: `tune` steps an `Optimiser` on the batch cost, scores, keeps the best, checkpoints."""

from __future__ import annotations

import collections
import dataclasses
import pathlib
import time

import jax.numpy as jnp
import numpy as np

from ...rollout import Status
from ...utils import start_compiling
from .. import parameters
from ..worstcase import DEFAULT_GRADIENT_BATCH
from . import checkpoint
from .cost import Cost
from .objective import (
    _size,
    _weighted_grad,
    evaluation_draws,
    forward,
    make_objective,
    tail_value_and_grad,
    training_draws,
    value_and_grad,
)
from .optimisers import _norm, resolve_optimiser
from .tunable import initial_gains

DEFAULT_MAX_START_FAILURES = 0.25  # the share of the training batch the start gains may fail


@dataclasses.dataclass
class TuneResult:
    """What `tune` found and spent.

    Attributes:
        gains: the best scored gains (the start included).
        start: the start gains.
        history: one record per step: cost, grad_norm, accepted, reason, the gains it was
            taken at, rollouts spent, eval_cost where scored, and the optimiser's entries.
        best_eval: the best gains' cost on the evaluation batch.
        start_eval: the start gains' cost on the evaluation batch.
        warnings: what the run reported (rejected steps, stops, failing start plants).
        wall_s: this call's wall time, s.
        start_rollouts: forward sample rollouts spent on the start (its score and its check
            on the training batch).
        start_failures: the start gains on the training batch: n_failed, n_samples and
            reasons (`Status` label -> count).
    """

    gains: object
    start: object
    history: list
    best_eval: float
    start_eval: float
    warnings: list
    wall_s: float
    start_rollouts: int = 0
    start_failures: dict = dataclasses.field(default_factory=dict)

    def rollouts(self) -> dict:
        """Sample rollouts spent in all: {"gradient": through value-and-gradient, "forward": cost only}."""
        out = dict(gradient=0, forward=self.start_rollouts)
        for h in self.history:
            for k in out:
                out[k] += h.get("rollouts", {}).get(k, 0)
        return out


def _telling(uncertainty, draws, failed) -> list[str]:
    """The parameters, those whose failed samples stand out most from the batch first."""
    def spread(name):
        x = np.asarray(draws[name], dtype=float).reshape(len(draws[name]), -1)
        sd = x.std(axis=0)
        return float(np.max(np.abs(x[failed].mean(axis=0) - x.mean(axis=0)) / np.where(sd > 0, sd, np.inf)))

    return sorted(uncertainty.dists, key=spread, reverse=True)


def _why(reasons: dict) -> str:
    """Failures by reason, e.g. "3 pressure beyond supply, 1 diverged"."""
    return ", ".join(f"{n} {label}" for label, n in reasons.items())


def _plant_values(uncertainty, draws, i, names) -> str:
    """Sample i's drawn parameters `names`, e.g. "payload=52.1 kg, Ps=0.93 x nominal"."""
    out = []
    for name in names:
        x = np.asarray(draws[name][i], dtype=float)
        num = "[" + ", ".join(f"{v:.3g}" for v in x.ravel()) + "]" if x.ndim else f"{float(x):.3g}"
        unit = " x nominal" if uncertainty.dists[name].relative else f" {parameters.get(name).unit}"
        out.append(f"{name}={num}{unit}")
    return ", ".join(out)


@dataclasses.dataclass
class _Problem:
    """What every step of one tuning shares: the objective, its batches and the tail."""

    objective: object
    plant: object
    uncertainty: object
    seed: int
    batch: int
    vertices: int
    fresh: bool
    tail: int
    fixed: dict  # the fixed training batch
    eval_draws: dict

    def batch_draws(self, k, history) -> dict:
        """Step k's plants: fresh ones, or the fixed batch (a new one after each stall)."""
        if self.fresh:
            return training_draws(self.uncertainty, self.plant, self.seed, self.batch, k, self.vertices)
        n = sum(bool(h.get("batch_refreshed")) for h in history)
        return self.fixed if n == 0 else training_draws(self.uncertainty, self.plant, self.seed, self.batch, n - 1,
                                                        self.vertices)  # fmt: skip

    def score(self, gains) -> float:
        return float(forward(self.objective, gains, self.eval_draws)[0])

    def gradient(self, gains, draws, carried):
        """(value, aux, gradient, rollouts spent, tail info) at gains; `carried`: (gains,
        draws, forward result) of the last step, reused by a tail gradient at the same point."""
        if self.tail:
            reuse = carried if carried is not None and carried[0] is gains and carried[1] is draws else None
            (value, aux), grad, info = tail_value_and_grad(self.objective, gains, draws, self.tail,
                                                           reuse[2] if reuse else None)  # fmt: skip
            return value, aux, grad, dict(gradient=self.tail, forward=0 if reuse else _size(draws)), info
        (value, aux), grad = value_and_grad(self.objective, gains, draws)
        return value, aux, grad, dict(gradient=_size(draws), forward=0), {}

    def compile(self, gains, check_start: bool):
        """Start compiling the forward programs the run calls (one thread per core). Returns
        (wait for the forward pass over the fixed batch or None, compile the gradient and wait
        for all): a start that fails its check raises before the gradient is compiled, and
        the process need not wait for that compilation to exit."""
        key = lambda d: tuple((n, np.shape(v)) for n, v in d.items())
        batches = {key(d): d for d in [self.eval_draws] + ([self.fixed] if self.tail or check_start else [])}
        first = key(self.fixed) if key(self.fixed) in batches else None
        order = sorted(batches, key=lambda s: s != first)  # the fixed batch's forward pass first
        waits = start_compiling(forward.lower(self.objective, gains, batches[s]) for s in order)

        def gradient_and_all():
            if self.tail:
                sub = {n: np.asarray(v)[: self.tail] for n, v in self.fixed.items()}
                lowered = _weighted_grad.lower(self.objective, gains, sub, jnp.ones(self.tail))
            else:
                lowered = value_and_grad.lower(self.objective, gains, self.fixed)
            for wait in waits + start_compiling([lowered]):
                wait()

        return (waits[0] if first is not None else None), gradient_and_all

    def start_failures(self, gains, max_share: float) -> dict:
        """The start gains on the fixed training batch: raise where more than `max_share` fail."""
        _, aux = forward(self.objective, gains, self.fixed)
        status, t_stop = np.asarray(aux["status"]), np.asarray(aux["t_stop"])
        failed = np.flatnonzero(status != Status.FINISHED)
        reasons = dict(collections.Counter(Status(int(c)).label for c in status[failed]).most_common())
        out = dict(n_failed=int(failed.size), n_samples=int(status.size), reasons=reasons)
        if failed.size > max_share * status.size:
            names = _telling(self.uncertainty, self.fixed, failed)
            first = failed[np.argsort(t_stop[failed], kind="stable")][:3]
            plants = "; ".join(f"{_plant_values(self.uncertainty, self.fixed, i, names)} "
                               f"({Status(int(status[i])).label} at {float(t_stop[i]):.2f} s)" for i in first)  # fmt: skip
            raise ValueError(f"the start gains fail {failed.size} of {status.size} "
                             f"training plants ({_why(reasons)}), more than "
                             f"max_start_failures = {100 * max_share:g} %: a failed plant costs a flat failure_cost "
                             f"with no gradient through its run, so the tuning cannot improve on it; the first to "
                             f"fail: {plants}; narrow the uncertainty or start from gains that hold more of it")  # fmt: skip
        return out


def _build(plant, reference, uncertainty, gains0, cost, run: dict, estimator=None) -> _Problem:
    """The objective and the batches of a run with settings `run` (`tune`'s)."""
    batch, vertices, seed = run["batch"], run["vertices"], run["seed"]
    objective = make_objective(plant, gains0, reference, uncertainty, run["t_final"], run["dt"], cost,
                               batch=batch + vertices, delay=run.get("delay", 0), estimator=estimator,
                               seed=seed, pressure_limit=run.get("pressure_limit", 1.0))  # fmt: skip
    eval_draws = evaluation_draws(uncertainty, plant, seed, run["eval_batch"], run["eval_vertices"])
    fixed = training_draws(uncertainty, plant, seed, batch, vertices=vertices)
    tail = run["tail"] if 0 < run["tail"] < _size(fixed) else 0  # a tail of the whole batch is the plain gradient
    return _Problem(objective, plant, uncertainty, seed, batch, vertices, run["fresh_samples"], tail, fixed,
                    eval_draws)  # fmt: skip


@dataclasses.dataclass
class _State:
    """A run's progress: what a checkpoint holds."""

    gains: object
    opt: object  # the optimiser's state
    best: object
    best_eval: float
    start_eval: float
    start_rollouts: int
    start_failures: dict
    history: list = dataclasses.field(default_factory=list)
    warnings: list = dataclasses.field(default_factory=list)
    steps_done: int = 0
    stopped: bool = False  # the optimiser ended the run: a resume takes no further step
    carried: object = None  # (gains, draws, forward result) of a line search's accepted trial

    def tree(self) -> dict:
        return dict(gains=self.gains, state=self.opt, best=self.best)

    def progress(self) -> dict:
        return dict(steps_done=self.steps_done, stopped=self.stopped, best_eval=self.best_eval,
                    start_eval=self.start_eval,
                    start_rollouts=self.start_rollouts, start_failures=self.start_failures, warnings=self.warnings,
                    history=self.history)  # fmt: skip

    @classmethod
    def restore(cls, tree, progress) -> _State:
        return cls(tree["gains"], tree["state"], tree["best"], **progress)

    def scored(self, problem: _Problem, rec: dict) -> None:
        """Score the current gains on the evaluation batch into `rec`; keep them if best."""
        e = problem.score(self.gains)
        rec["rollouts"]["forward"] += _size(problem.eval_draws)
        rec["eval_cost"] = e
        if np.isfinite(e) and e < self.best_eval:
            self.best, self.best_eval = self.gains, e


def _step(problem: _Problem, optimiser, st: _State, k: int) -> tuple[dict, bool]:
    """Step k: the gradient on its batch, the optimiser's step. Returns (record, stop)."""
    draws = problem.batch_draws(k, st.history)
    value, aux, grad, spent, tail_info = problem.gradient(st.gains, draws, st.carried)
    value = float(value)
    step = optimiser.step(problem.objective, st.gains, st.opt, value, grad, draws, k=k, history=st.history)
    spent["forward"] += step.forward_rollouts
    rec = dict(step=k, cost=value, grad_norm=_norm(grad), accepted=step.reason is None, reason=step.reason,
               margin=float(aux["margin"]), n_failed=int(aux["n_failed"]), n_chattering=int(aux["n_chattering"]),
               terms={t: float(v) for t, v in aux["terms"].items()}, gains=st.gains.to_json(), rollouts=spent,
               **tail_info, **step.info)  # fmt: skip
    if step.new_batch:
        rec["batch_refreshed"] = True  # a stall is often a kink of this batch's CVaR: new plants move it
    st.carried = (step.gains, draws, step.forwarded) if step.forwarded is not None else None
    st.gains, st.opt = step.gains, step.state
    st.warnings.extend(step.warnings)
    if step.stop:
        st.warnings.append(step.stop)
    return rec, step.stop is not None


def _start(problem: _Problem, gains0, optimiser, cost: Cost, max_start_failures: float, log) -> _State:
    """The state before the first step: the start checked on the training batch and scored."""
    failures = problem.start_failures(gains0, max_start_failures)
    st = _State(gains0, optimiser.init(gains0), gains0, np.inf, np.inf,
                _size(problem.eval_draws) + _size(problem.fixed), failures)  # fmt: skip
    st.start_eval = st.best_eval = problem.score(gains0)
    n, k = failures["n_failed"], failures["n_samples"]
    if n:
        msg = f"the start gains fail {n} of {k} training plants ({_why(failures['reasons'])}); tuning goes on"
        if cost.reduce == "cvar" and n >= cost.cvar_count(k):
            msg += (f" but the CVaR's worst {cost.cvar_count(k)} are all failed plants, whose flat failure_cost "
                    "says nothing of their runs, until a batch holds fewer")  # fmt: skip
        st.warnings.append(msg)
        log("  " + msg)
    return st


def _run_settings(steps, checkpoint_every, max_start_failures, cost, **run) -> dict:
    """`run` (what decides a run's steps), its arguments checked."""
    for name, v, lo in (("steps", steps, 1), ("checkpoint_every", checkpoint_every, 1), *(
            (k, run[k], lo) for k, lo in (("batch", 1), ("eval_batch", 1), ("eval_every", 1), ("vertices", 0),
                                          ("eval_vertices", 0), ("tail", 0)))):  # fmt: skip
        if not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    if run["tail"] and cost.reduce != "cvar":
        raise ValueError("tail needs the CVaR reduction (cost.reduce='cvar'): the mean weighs every sample")
    if not 0 <= max_start_failures <= 1:
        raise ValueError(f"max_start_failures must be a share in [0, 1], got {max_start_failures!r}")
    return run


def _settings(plant, controller, reference, uncertainty, optimiser, gains0, cost, estimator=None, **run) -> dict:
    """Everything that decides a run's steps (not how many: a resume may run further)."""
    from ..montecarlo import fingerprint

    realism = {} if estimator is None else dict(estimator=f"{type(estimator).__name__}:{fingerprint(estimator)}")
    return dict(controller=controller, optimiser=optimiser.settings(), **run, cost=cost.to_json(),
                uncertainty=uncertainty.to_json(), start_gains=gains0.to_json(), plant=fingerprint(plant),
                reference=fingerprint(reference), **realism)  # fmt: skip


def tune(plant, controller: str, reference, uncertainty, *, method: str | None = None, optimizer=None, steps=200,
         batch=DEFAULT_GRADIENT_BATCH, fresh_samples=True, seed=0, t_final=3.0, dt=1e-3, init: dict | None = None,
         tune_c3=False, schedule=0, cost: Cost | None = None, vertices=0, eval_vertices=None, eval_every=10,
         eval_batch=None, tail=0, max_start_failures=DEFAULT_MAX_START_FAILURES, checkpoint_every=10, out=None,
         resume=False, progress=True, log=print, delay=0, estimator=None, pressure_limit=1.0,
         **options) -> TuneResult:  # fmt: skip
    """Tune a controller's gains on `plant` (the nominal) against `uncertainty`.

    Each step hands the batch cost's gradient to the optimiser (`Adam`, `LBFGS`, `Optax`,
    your own `Optimiser`). The gains are scored on a fixed evaluation batch every `eval_every`
    steps and the best scored, the start included, returned. Before the first step the start
    runs on the training batch: where more than `max_start_failures` of it fails (a failed
    plant's flat cost has no gradient), a ValueError says which plants fail and why; fewer
    failures go into the warnings.

    Arguments:
        plant: the nominal plant.
        controller: "pismc" or "ijc".
        reference: the motion.
        uncertainty: the `Uncertainty` the plants are drawn from.
        method: a key of `OPTIMISERS`, shorthand for its class with `options` (None: "adam").
        optimizer: an `Optimiser` (e.g. `Adam(0.02)`, `LBFGS(max_step=0.5)`), or an optax
            transformation (run as `Optax(optimizer)`).
        steps: steps in all (a resume runs from where its checkpoint stopped).
        batch: random plants per step.
        fresh_samples: new plants every step, where the optimiser takes them (not L-BFGS).
        seed: the seed of every batch.
        t_final: simulated time per sample, s.
        dt: control period, s.
        init: a gains dict to start from (default: the controller's defaults).
        tune_c3: PISMC: also tune the surface weights c3.
        schedule: 0, or K >= 2 knots evenly spaced on [0, t_final] (`ScheduledGains`).
        cost: the `Cost` (default: `Cost()`).
        vertices: every batch also holds up to this many vertices of the box (`Uncertainty.vertices`).
        eval_vertices: the evaluation batch's vertices (default: 64 where vertices > 0, else 0).
        eval_every: steps between scores on the evaluation batch.
        eval_batch: the evaluation batch's random plants (default: `batch`).
        tail: > 0 (CVaR only): gradients through the `tail` costliest plants (`tail_value_and_grad`).
        max_start_failures: the share of the training batch the start gains may fail.
        checkpoint_every: steps between checkpoints (with `out`).
        out: the folder of the checkpoint (checkpoint.json, checkpoint_*.eqx) and history.json.
        resume: continue from `out`'s checkpoint; a folder made with other settings (all but
            `steps`, the checkpointing and the log) raises ValueError naming each.
        progress: show a progress bar.
        log: where messages go.
        delay: control periods between a measurement and its command (`jaxhydro.simulate`);
            the valve, friction and sensors are the plant's (`default_plant(valve=...)`), and
            the uncertainty may vary them (e.g. omega_v): the gains are tuned robust to them.
        estimator: what the controller sees of the plant's sensors (`jaxhydro.simulate`);
            the batch's i-th plant draws the noise of index i.
        pressure_limit: the training runs stop where |P_L| > pressure_limit x Ps (>= 1; inf:
            never, the cost's pressure term steers the gains instead: a stopped run's flat
            failure cost has no gradient). The evaluations stop at the supply pressure.
        **options: settings of `method`'s class (`Adam`: learning_rate, clip, ...; `LBFGS`:
            max_step, max_backtracks, ...); the other class's are ignored.

    Returns:
        A `TuneResult`.
    """
    start = time.perf_counter()
    cost = cost if cost is not None else Cost()
    optimiser = resolve_optimiser(method, optimizer, **options)
    run = _run_settings(steps, checkpoint_every, max_start_failures, cost, batch=batch, vertices=vertices, seed=seed,
                        fresh_samples=bool(fresh_samples and optimiser.fresh_samples), t_final=float(t_final),
                        dt=float(dt), schedule=schedule, tune_c3=tune_c3, tail=tail,
                        eval_batch=batch if eval_batch is None else eval_batch,
                        eval_vertices=(64 if vertices else 0) if eval_vertices is None else eval_vertices,
                        eval_every=eval_every, **({"delay": delay} if delay else {}),
                        **({"pressure_limit": float(pressure_limit)} if pressure_limit != 1.0 else {}))  # fmt: skip
    gains0 = initial_gains(controller, plant, reference, init, tune_c3, schedule, t_final)
    settings = _settings(plant, controller, reference, uncertainty, optimiser, gains0, cost, estimator, **run)
    like = dict(gains=gains0, state=optimiser.init(gains0), best=gains0)
    restored = checkpoint.open_run(out, settings, like, resume) if out is not None else None
    problem = _build(plant, reference, uncertainty, gains0, cost, run, estimator)
    fixed_ready, all_ready = problem.compile(gains0, check_start=restored is None)
    if restored is not None:
        all_ready()
        st = _State.restore(*restored)
        log(f"  resumed at step {st.steps_done} from {out}")
    else:
        fixed_ready()  # the start's check first: a failing start raises without waiting for the gradient
        st = _start(problem, gains0, optimiser, cost, max_start_failures, log)
        all_ready()
    logged = len(st.warnings)  # the start's, logged already
    _steps(problem, optimiser, st, steps, eval_every, checkpoint_every, out, settings,
           f"tune {controller} ({optimiser.name})", progress)  # fmt: skip
    for w in st.warnings[max(logged, len(st.warnings) - 5):]:
        log("  " + w)
    return TuneResult(st.best, gains0, st.history, st.best_eval, st.start_eval, st.warnings,
                      time.perf_counter() - start, st.start_rollouts, st.start_failures)  # fmt: skip


def _steps(problem, optimiser, st: _State, steps, eval_every, checkpoint_every, out, settings, desc, progress):
    """Steps from st.steps_done to `steps`, scoring every `eval_every` and checkpointing."""
    from tqdm.auto import tqdm

    k0 = st.steps_done
    if st.stopped:  # resumed after the optimiser had ended the run
        return
    bar = tqdm(range(k0, steps), desc=desc, disable=not progress, initial=k0, total=steps)
    for k in bar:
        rec, stop = _step(problem, optimiser, st, k)
        if stop or (k + 1) % eval_every == 0 or k + 1 == steps:
            st.scored(problem, rec)
        st.history.append(rec)
        st.steps_done, st.stopped = k + 1, bool(stop)
        bar.set_postfix(cost=f"{rec['cost']:.4g}", best=f"{st.best_eval:.4g}")
        if out is not None and (stop or (k + 1) % checkpoint_every == 0 or k + 1 == steps):
            checkpoint.save(pathlib.Path(out), settings, st.tree(), st.progress())
        if stop:
            break
    bar.close()
