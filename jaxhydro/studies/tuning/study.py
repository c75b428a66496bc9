"""`jaxhydro tune`'s whole job: tune, compare with the baselines, evaluate on held-out plants, write the report."""

from __future__ import annotations

import json
import pathlib

import jax
import numpy as np

from ..._checks import check_output_folder
from ..worstcase import DEFAULT_GRADIENT_BATCH
from .cost import Cost
from .derivative_free import compare
from .evaluation import evaluate, unseen_conditions, verdict
from .loop import tune
from .optimisers import option_names, resolve_optimiser
from .tunable import initial_gains


def run(plant, controller, reference, uncertainty, out, *, steps=200, batch=DEFAULT_GRADIENT_BATCH, holdout=512, seed=0,
        learning_rate=None, t_final=3.0, dt=1e-3, init=None, resume=False, progress=True, log=print,
        baseline_methods=(), method=None, optimizer=None, **kw) -> dict:  # fmt: skip
    """`tune`, then score the start, the tuned gains and the baselines' on held-out plants.

    Writes out/gains.json (what `--gains` reads), out/report.json, out/history.json, the
    checkpoint, out/baselines.json (with `baseline_methods`) and figures.

    Arguments:
        plant: the nominal plant.
        controller: "pismc" or "ijc".
        reference: the motion.
        uncertainty: the tuning box (`Uncertainty`).
        out: the output folder.
        steps: `tune`'s steps.
        batch: random plants per step.
        holdout: held-out plants per condition (`evaluate`).
        seed: `tune`'s seed; the held-out plants' is seed + 10,000.
        learning_rate: adam's step (log-gain units; default: `Adam`'s).
        t_final: simulated time per sample, s.
        dt: control period, s.
        init: a gains dict to start from.
        resume: continue from out's checkpoint (`tune`).
        progress: show progress bars.
        log: where messages go.
        baseline_methods: derivative-free baselines at the same budget ("cma-es", "nelder-mead").
        method: a key of `OPTIMISERS` (default "adam").
        optimizer: an `Optimiser` instead of `method`.
        **kw: the rest of `tune`'s arguments (cost, vertices, tail, schedule, max_step, ...).

    Returns:
        The report (also out/report.json): the settings, start and tuned gains, evaluation
        costs, spent rollouts, warnings, the start's failures on the training batch, the
        held-out and unseen assessments and the verdict.
    """
    check_output_folder(out)
    options = {k: kw.pop(k) for k in option_names() if k in kw}
    optimiser = resolve_optimiser(method, optimizer, learning_rate=learning_rate, **options)
    # a bad gains file or schedule is refused before anything is written
    initial_gains(controller, plant, reference, init, schedule=kw.get("schedule", 0), t_final=t_final)
    out = pathlib.Path(out)
    loop = dict(delay=kw.get("delay", 0), estimator=kw.get("estimator"))  # the real loop's, for every evaluation
    res = tune(plant, controller, reference, uncertainty, optimizer=optimiser, steps=steps, batch=batch, seed=seed,
               t_final=t_final, dt=dt, init=init, out=out, resume=resume, progress=progress, log=log, **kw)  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    gains = res.gains.to_json()
    (out / "gains.json").write_text(json.dumps(gains, indent=1))
    cost, vertices = kw.get("cost") or Cost(), kw.get("vertices", 0)
    report = dict(
        controller=controller, method=optimiser.name, optimiser=optimiser.settings(), steps=steps, batch=batch,
        vertices=vertices, seed=seed, schedule=kw.get("schedule", 0),
        n_parameters=int(sum(np.size(a) for a in jax.tree_util.tree_leaves(res.start))),
        learning_rate=optimiser.settings().get("learning_rate"), tail=kw.get("tail", 0), t_final=t_final,
        uncertainty=uncertainty.to_json(), cost=cost.to_json(), start_gains=res.start.to_json(), tuned_gains=gains,
        eval_cost=dict(start=res.start_eval, tuned=res.best_eval), wall_s=res.wall_s, rollouts=res.rollouts(),
        warnings=res.warnings, start_failures=res.start_failures,
        rejected_steps=sum(not h["accepted"] for h in res.history), delay=loop["delay"],
        estimator=None if loop["estimator"] is None else type(loop["estimator"]).__name__,
    )  # fmt: skip
    candidates = {"start": res.start, "tuned": res.gains}
    if baseline_methods:
        report["baselines"] = compare(plant, reference, uncertainty, res, batch=batch, seed=seed, t_final=t_final,
                                      dt=dt, cost=kw.get("cost"), vertices=vertices, methods=baseline_methods,
                                      out=out, log=log, pressure_limit=kw.get("pressure_limit", 1.0), **loop)  # fmt: skip
        for m, r in report["baselines"].items():
            if isinstance(r, dict) and "gains" in r:
                candidates[m] = initial_gains(controller, plant, reference, r["gains"])
    conditions = unseen_conditions(reference, uncertainty)
    log(f"  held-out evaluation: {holdout} plants and {len(conditions)} unseen conditions, {', '.join(candidates)}")
    ev = evaluate(plant, reference, uncertainty, candidates, holdout, seed + 10_000, t_final, dt, kw.get("cost"),
                  conditions, **loop)  # fmt: skip
    report.update(held_out=dict(n_samples=holdout, seed=seed + 10_000, **ev["held_out"]), unseen=ev["unseen"],
                  verdict=verdict(ev))  # fmt: skip
    (out / "report.json").write_text(json.dumps(report, indent=1))
    _figures(plant, controller, reference, uncertainty, res, out, holdout, seed, t_final, dt, optimiser.name, progress,
             loop)  # fmt: skip
    return report


def _figures(plant, controller, reference, uncertainty, res, out, holdout, seed, t_final, dt, method, progress, loop):
    """out/fig_cost.png (the cost curves) and out/fig_envelopes.png (held-out error envelopes)."""
    from ... import plotting
    from .. import montecarlo

    acc = [h for h in res.history if h["accepted"]]
    scored = [h for h in res.history if "eval_cost" in h]
    plotting.curves({"batch cost (accepted steps)": ([h["step"] for h in acc], [h["cost"] for h in acc]),
                     "evaluation-batch cost": ([h["step"] for h in scored], [h["eval_cost"] for h in scored])},
                    out / "fig_cost.png", xlabel="step", ylabel="cost", title=f"tuning {controller} ({method})")  # fmt: skip
    ctrls = {"start": res.start.design(plant, reference), "tuned": res.gains.design(plant, reference)}
    mc = montecarlo.monte_carlo(plant, ctrls, reference, uncertainty, holdout, seed=seed + 10_000,
                                chunk=min(holdout, 1024), t_final=t_final, dt=dt, progress=progress, **loop)  # fmt: skip
    bands = {f"{controller} {k}": montecarlo.envelope(mc.metrics[k]) for k in ctrls}
    plotting.error_envelopes(mc.t_envelope, bands, out / "fig_envelopes.png",
                             f"Held-out plants ({holdout}): start against tuned gains")  # fmt: skip
