"""Tuned gains against their start on held-out plants and on conditions the tuner never saw."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .cost import Cost
from .objective import assess, make_objective


def unseen_conditions(reference, uncertainty) -> dict:
    """Conditions the tuner never sees.

    faster: the same motion in 90 % of its time (accelerations x1.23, where the default
    gains chatter on a share of the plants); heavier: payload uniform 10-15 kg (beyond the
    default box's 10 kg); weaker: supply pressure and bulk modulus uniform 0.75-0.9 x nominal
    (the default box: 0.9-1.1). Where the box varies the valve's bandwidth omega_v: the
    plants at its low end, its middle and its high end (each +-2 %), and a slower valve
    (0.6-0.9 x the low end): how the gains hold across valve bandwidths.

    Arguments:
        reference: the tuned motion (its `time_scaled(0.9)` is the "faster" condition, left
            out where the motion cannot be rescaled).
        uncertainty: the tuning box.

    Returns:
        name -> (description, reference, uncertainty).
    """
    from ..uncertainty import Uncertainty, Uniform

    d = uncertainty.dists
    valves = {}
    if "omega_v" in d:
        lo, hi = (float(np.min(b)) for b in d["omega_v"].support())
        rel, unit = d["omega_v"].relative, " x nominal" if d["omega_v"].relative else " rad/s"
        for name, (a, b) in {"valve_low": (0.98 * lo, 1.02 * lo), "valve_mid": (0.98 * (lo * hi) ** 0.5, 1.02 * (lo * hi) ** 0.5),
                             "valve_high": (0.98 * hi, 1.02 * hi), "valve_slower": (0.6 * lo, 0.9 * lo)}.items():  # fmt: skip
            valves[name] = (f"omega_v uniform {a:.4g}-{b:.4g}{unit}", reference,
                            Uncertainty({**d, "omega_v": Uniform(a, b, relative=rel, per_joint=d["omega_v"].per_joint)}))  # fmt: skip
    try:
        faster = {"faster": ("the motion in 90 % of its time", reference.time_scaled(0.9), uncertainty)}
    except NotImplementedError:  # a motion of one's own that cannot be rescaled
        faster = {}
    return {
        **faster,
        "heavier": ("payload uniform 10-15 kg", reference, Uncertainty({**d, "payload": Uniform(10.0, 15.0)})),
        "weaker": ("Ps and beta_e uniform 0.75-0.9 x nominal", reference,
                   Uncertainty({**d, "Ps": Uniform(0.75, 0.9, relative=True),
                                "beta_e": Uniform(0.75, 0.9, relative=True)})),
        **valves,
    }  # fmt: skip


def evaluate(plant, reference, uncertainty, candidates: dict, n_samples=512, seed=10_000, t_final=3.0, dt=1e-3,
             cost=None, conditions=None, delay=0, estimator=None) -> dict:  # fmt: skip
    """`assess` every candidate on independent plants of the box and under each unseen condition.

    Scored by the exact CVaR (the cost's smoothing off).

    Arguments:
        plant: the nominal plant.
        reference: the motion.
        uncertainty: the tuning box.
        candidates: name -> tunable gains (e.g. {"start": ..., "tuned": ...}).
        n_samples: plants per condition.
        seed: the held-out plants' seed.
        t_final: simulated time per sample, s.
        dt: control period, s.
        cost: the `Cost` (default: `Cost()`).
        conditions: name -> (description, reference, uncertainty) (default: `unseen_conditions`).
        delay: control periods between a measurement and its command (`jaxhydro.simulate`).
        estimator: what the controller sees of the plant's sensors (`jaxhydro.simulate`).

    Returns:
        {"held_out": {name: assessment}, "unseen": {condition: {"description", name: assessment}}}.
    """
    conditions = unseen_conditions(reference, uncertainty) if conditions is None else conditions
    cost = dataclasses.replace(cost if cost is not None else Cost(), smoothing=0.0)
    g0 = next(iter(candidates.values()))
    out = {}
    for cond, (desc, ref, unc) in [("held_out", ("the tuning box", reference, uncertainty))] + list(conditions.items()):
        objective = make_objective(plant, g0, ref, unc, t_final, dt, cost, delay=delay, estimator=estimator, seed=seed)
        draws = unc.draws(jax.random.PRNGKey(seed), np.arange(n_samples), plant)
        out[cond] = dict(description=desc, **{name: assess(objective, g, draws) for name, g in candidates.items()})
    return dict(held_out=out.pop("held_out"), unseen=out)


def _ratio(b, a):
    return b / a if a and b is not None and np.isfinite(a) else None


def verdict(evaluation: dict, start="start") -> dict:
    """Each candidate against the start.

    Arguments:
        evaluation: `evaluate`'s result.
        start: the start's name among the candidates.

    Returns:
        name -> {"held_out": ratios, "unseen": {condition: ratios}}, the ratios being
        cost_ratio, outcome_cost_ratio (see `assess`), rms_q99_ratio (the worst joint's RMS
        error), tv_median_ratio (TV(U); a chattering input: > 2), n_chattering and n_failed;
        a ratio to a zero or missing start value is None.
    """
    def ratios(block, name):
        a, b = block[start], block[name]
        q = lambda x: x["worst_joint_rms_error_rad"]["q99"]
        tv = lambda x: x["u_total_variation_volt"]["q50"]
        return dict(cost_ratio=_ratio(b["cost"], a["cost"]), outcome_cost_ratio=_ratio(b["outcome_cost"],
                    a["outcome_cost"]), rms_q99_ratio=_ratio(q(b), q(a)) if q(b) else None,
                    tv_median_ratio=_ratio(tv(b), tv(a)) if tv(b) else None, n_chattering=b["n_chattering"],
                    n_failed=b["n_failed"])  # fmt: skip

    names = [n for n in evaluation["held_out"] if n not in (start, "description")]
    return {name: dict(held_out=ratios(evaluation["held_out"], name),
                       unseen={c: ratios(blk, name) for c, blk in evaluation["unseen"].items()}) for name in names}
