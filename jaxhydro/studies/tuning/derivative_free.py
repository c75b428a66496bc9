"""Derivative-free baselines (CMA-ES, Nelder-Mead) on the gradient's cost and budget, counted in forward rollouts."""

from __future__ import annotations

import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from .objective import (
    Objective,
    _size,
    _weighted_grad,
    forward,
    make_objective,
    training_draws,
    value_and_grad,
)

BASELINES = ("cma-es", "nelder-mead")


def gradient_cost_ratio(objective: Objective, gains, draws, repeats=5, tail=0) -> float:
    """What one sample rollout through value-and-gradient costs in forward sample rollouts, measured.

    The time of one value-and-gradient of the batch over that of its forward cost (with
    `tail`: the tail gradient's reverse pass over `tail` samples per sample, against the
    batch's forward pass per sample). Timed in `repeats` back-to-back (gradient, forward)
    pairs and the median of their ratios taken, so that a drift of the machine's speed
    does not enter the ratio.

    Arguments:
        objective: the `Objective`.
        gains: the gains to time at.
        draws: the batch.
        repeats: timed pairs.
        tail: 0, or the tail gradient's samples (`tail_value_and_grad`).

    Returns:
        The ratio (dimensionless).
    """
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


def _minimise(method, f, x0, n_evals, seed, sigma0, curve):
    """Run `method` on f from x0 until it has made `n_evals` evaluations (counted in `curve`)."""
    if method == "cma-es":
        try:
            import cma
        except ImportError as exc:
            raise ImportError("the CMA-ES baseline needs the cma package (pip install 'jaxhydro[tune]')") from exc
        es = cma.CMAEvolutionStrategy(x0, sigma0, {"maxfevals": n_evals, "seed": seed + 1, "verbose": -9})
        while not es.stop() and len(curve) < n_evals:
            xs = es.ask()
            if len(xs) > n_evals - len(curve):  # the budget ends inside this generation
                for x in xs[: n_evals - len(curve)]:
                    f(x)
                break
            es.tell(xs, [f(x) for x in xs])
    elif method == "nelder-mead":
        from scipy.optimize import minimize

        minimize(f, x0, method="Nelder-Mead", options=dict(maxfev=n_evals, xatol=1e-6, fatol=1e-9))
    else:
        raise ValueError(f"unknown baseline {method!r}; choose from {BASELINES}")


def baselines(objective: Objective, gains0, draws, budget_rollouts: int, *, methods=BASELINES, seed=0, sigma0=0.3,
              log=print) -> dict:  # fmt: skip
    """Minimise the same cost on the batch `draws` with derivative-free methods.

    Arguments:
        objective: the `Objective`.
        gains0: the start gains.
        draws: the batch every evaluation runs.
        budget_rollouts: forward sample rollouts each method may spend (batch size per
            evaluation).
        methods: among "cma-es" (needs cma) and "nelder-mead" (needs scipy).
        seed: CMA-ES's seed.
        sigma0: CMA-ES's initial step, log-gain units.
        log: where messages go.

    Returns:
        method -> {"best_cost", "gains" (the gains file's form), "evaluations", "curve":
        [(rollouts, wall_s, best cost so far), ...]}.
    """
    from jax.flatten_util import ravel_pytree

    flat0, unravel = ravel_pytree(gains0)
    k = _size(draws)
    n_evals = max(1, budget_rollouts // k)
    out = {}
    for method in methods:
        curve, best = [], [np.inf, np.asarray(flat0)]
        start = time.perf_counter()

        def f(x):
            v = float(forward(objective, unravel(jnp.asarray(x)), draws)[0])
            v = v if np.isfinite(v) else 1e30
            if v < best[0]:
                best[0], best[1] = v, np.asarray(x)
            curve.append(((len(curve) + 1) * k, time.perf_counter() - start, best[0]))
            return v

        _minimise(method, f, np.asarray(flat0), n_evals, seed, sigma0, curve)
        out[method] = dict(best_cost=best[0], gains=unravel(jnp.asarray(best[1])).to_json(), evaluations=len(curve),
                           curve=curve)  # fmt: skip
        log(f"  baseline {method}: best cost {best[0]:.4g} after {len(curve)} evaluations ({len(curve) * k} rollouts)")
    return out


def forward_equivalents(rollouts: dict, ratio: float) -> float:
    """Sample rollouts in forward-rollout equivalents.

    Arguments:
        rollouts: {"forward": ..., "gradient": ...} (`TuneResult.rollouts`).
        ratio: what a gradient rollout costs in forward ones (`gradient_cost_ratio`).

    Returns:
        forward + ratio x gradient.
    """
    return rollouts["forward"] + ratio * rollouts["gradient"]


def compare(plant, reference, uncertainty, res, *, batch, seed, t_final, dt, cost, vertices, methods, out,
            log=print, delay=0, estimator=None, pressure_limit=1.0) -> dict:  # fmt: skip
    """The baselines on the tuner's fixed training batch with the gradient run's budget.

    The budget is what the gradient run spent (`TuneResult.rollouts`) in forward-rollout
    equivalents at the measured `gradient_cost_ratio`. Writes out/baselines.json and the
    cost-against-budget and cost-against-wall-time figures.

    Arguments:
        plant: the nominal plant.
        reference: the motion.
        uncertainty: the tuning box.
        res: the `TuneResult`.
        batch: the random plants of `tune`'s batches.
        seed: `tune`'s seed.
        t_final: simulated time per sample, s.
        dt: control period, s.
        cost: the `Cost` (None: the default).
        vertices: the vertices of `tune`'s batches.
        methods: the baselines to run.
        out: the folder to write to.
        log: where messages go.
        delay: control periods between a measurement and its command (`tune`'s).
        estimator: what the controller sees of the plant's sensors (`tune`'s).
        pressure_limit: where the training runs stop on pressure (`tune`'s).

    Returns:
        ratio, budget_rollouts, the gradient's best cost, and per method its result
        without the curve.
    """
    objective = make_objective(plant, res.start, reference, uncertainty, t_final, dt, cost, batch=batch + vertices,
                               delay=delay, estimator=estimator, seed=seed, pressure_limit=pressure_limit)  # fmt: skip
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
    _figures(pathlib.Path(out), curve, base, res.wall_s)
    return {k: v for k, v in result.items() if k not in base} | {
        m: {kk: vv for kk, vv in r.items() if kk != "curve"} for m, r in base.items()}


def _figures(out, curve, base, wall_s) -> None:
    from ... import plotting

    series = {"gradient (evaluation batch)": ([c[0] for c in curve], [c[2] for c in curve])}
    series.update({f"{m} (training batch)": ([c[0] for c in r["curve"]], [c[2] for c in r["curve"]])
                   for m, r in base.items()})  # fmt: skip
    plotting.curves(series, out / "fig_baselines.png", xlabel="forward-rollout equivalents",
                    ylabel="best cost so far", title="gradient against derivative-free, same cost and budget")
    wall = {m: ([c[1] for c in r["curve"]], [c[2] for c in r["curve"]]) for m, r in base.items()}
    plotting.curves(wall, out / "fig_baselines_wall.png", xlabel="wall time (s)",
                    ylabel="best cost on the training batch",
                    title=f"derivative-free baselines (gradient run: {wall_s:.0f} s)")  # fmt: skip
