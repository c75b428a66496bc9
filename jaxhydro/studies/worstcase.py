"""The worst plant by gradient, and the sensitivity of the mean error to each parameter.

Both differentiate the closed loop (reverse mode, each step rematerialised:
`gradient_rollout`) with respect to the uncertain parameters, expressed
in their distributions' own variables (`Uncertainty.draws`: a factor where
relative). One compiled function serves both (`errors_and_gradients`: the
worst-joint max and RMS errors of each sample and their gradients), so a study
compiles one backward pass.

* `worst_case`: projected gradient ascent (optax adam) from a few starting
  samples, on the box of each distribution's support (a uniform's [low, high],
  `SUPPORT_SIGMAS` sigma of a normal) inside the physical range, maximising the
  worst-joint max (or RMS) tracking error. Coordinates are scaled to [0, 1] on
  the box, so one learning rate serves every parameter.
* `sensitivity`: d(mean over samples of the worst-joint RMS error) / d(shift of
  parameter p applied to every sample), times p's standard deviation: the
  change in mean RMS error for a one-sigma shift.
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..rollout import Status
from . import batch as batch_lib
from .batch import SampleRollout

OBJECTIVES = ("max", "rms")  # index 0 and 1 of errors_and_gradients' outputs


# the per-step scheme's reverse-mode memory: each step's carry and its RK4 stages' jerks per
# sample and control period (`python -m benchmarks gradient` measures it, `peak_memory_gb_xla`)
BYTES_PER_SAMPLE_STEP = 260
SEGMENTS_FROM_BYTES = 1e9  # reverse passes estimated above this run in sqrt(n) segments
DEFAULT_GRADIENT_BATCH = 64  # the batch assumed where a caller does not give one; `tuning.tune`'s default


def use_segments(n_steps: int, batch: int | None = None) -> bool:
    """Whether a gradient runs in sqrt(n) segments: where the per-step scheme would keep more
    than `SEGMENTS_FROM_BYTES` (`BYTES_PER_SAMPLE_STEP` per sample and period).

    Arguments:
        n_steps: control periods of the rollout.
        batch: samples differentiated at once (default `DEFAULT_GRADIENT_BATCH`).

    Returns:
        True for segments.
    """
    batch = DEFAULT_GRADIENT_BATCH if batch is None else batch
    return batch * n_steps * BYTES_PER_SAMPLE_STEP > SEGMENTS_FROM_BYTES


def gradient_rollout(plant, controller, reference, uncertainty, t_final=3.0, dt=1e-3,
                     checkpoint: bool | None = None, batch: int | None = None, delay: int = 0, estimator=None,
                     seed: int = 0, pressure_limit: float = 1.0) -> SampleRollout:  # fmt: skip
    """A sample's closed loop for gradients, nothing saved along the way.

    Reverse mode keeps each step's carry and its RK4 stages' jerks
    (`BYTES_PER_SAMPLE_STEP` per sample and period) and recomputes the step; with
    `checkpoint` it runs in sqrt(n) rematerialised segments instead
    (`simulate(checkpoint=True)`), memory sublinear in the horizon, at the cost of one more
    forward pass per segment.

    Arguments:
        plant: the nominal `Plant`.
        controller: the designed controller.
        reference: the reference motion.
        uncertainty: the `Uncertainty` whose parameters vary.
        t_final: horizon, s.
        dt: control period, s.
        checkpoint: segments (True), per step (False), or None: segments where the
            per-step scheme would keep more than `SEGMENTS_FROM_BYTES` for `batch` samples
            (`use_segments`).
        batch: the most samples differentiated at once.
        delay: control periods between a measurement and its command (`jaxhydro.simulate`).
        estimator: what the controller sees of the plant's sensors (`jaxhydro.simulate`).
        seed: the sensors' noise seed (`SampleRollout.build`).
        pressure_limit: a run stops where |P_L| > pressure_limit x Ps (`jaxhydro.simulate`).

    Returns:
        A `jaxhydro.studies.batch.SampleRollout`.
    """
    n_steps = int(round(t_final / dt))
    if checkpoint is None:
        checkpoint = use_segments(n_steps, batch)
    return SampleRollout.build(plant, controller, reference, uncertainty, t_final, dt, save_every=n_steps,
                               checkpoint=checkpoint, delay=delay, estimator=estimator, seed=seed,
                               pressure_limit=pressure_limit)  # fmt: skip


@eqx.filter_jit
def errors_and_gradients(rollout: SampleRollout, uncertainty_values, draws: dict, weights):
    """Each sample's worst-joint errors and their gradients with respect to its draws.

    Arguments:
        rollout: a `SampleRollout` (`gradient_rollout`).
        uncertainty_values: draws -> parameter values (traceable).
        draws: name -> (K, ...) draws.
        weights: (2,) the objective's weights on (max, RMS), traced: one compiled program
            serves both objectives.

    Returns:
        errors (K, 2): the worst-joint (max, RMS) errors, rad; ok (K,): finished; and
        grads name -> (K, ...) of weights . errors.
    """

    def per_sample(d):
        r = rollout(uncertainty_values(d))
        s = r.summary
        errs = jnp.stack([jnp.max(s.max_error), jnp.max(s.rms_error)])
        return weights @ errs, (errs, r.status == Status.FINISHED)

    def one(d):
        grads, (errs, ok) = jax.grad(per_sample, has_aux=True)(d)
        return errs, ok, grads

    return jax.vmap(one)(draws)


class _Values(eqx.Module):
    """draws -> parameter values (a pytree, so the jitted function sees the plant's arrays)."""

    uncertainty: object = eqx.field(static=True)
    plant: object

    def __call__(self, d):
        return self.uncertainty.values(d, self.plant)


def _evaluate(rollout, uncertainty, draws, objective):
    weights = np.eye(2)[OBJECTIVES.index(objective)]
    out = errors_and_gradients(rollout, _Values(_Hashable(uncertainty), rollout.plant), draws, weights)
    return jax.device_get(out)


class _Hashable:
    """An Uncertainty as a static (hashable) field, keyed by what `values` depends on (the
    names and the relative and per_joint flags, not the ranges: one compiled program
    serves uncertainties that differ only there)."""

    def __init__(self, unc):
        self.unc = unc
        self.key = repr([(n, d.relative, d.per_joint) for n, d in unc.dists.items()])

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _Hashable) and self.key == other.key

    def values(self, d, plant):
        return self.unc.values(d, plant)


def worst_case(rollout: SampleRollout, uncertainty, start_draws: dict, *, objective: str = "max", steps: int = 20,
               learning_rate: float = 0.05, progress: bool = False) -> dict:  # fmt: skip
    """Projected gradient ascent of the worst-joint error from each of K starts.

    The ascent (optax adam) runs inside the box of each distribution's support, in
    coordinates scaled to [0, 1] on the box. A start whose run fails keeps its best
    finished point.

    Arguments:
        rollout: a `SampleRollout` (`gradient_rollout`).
        uncertainty: the `Uncertainty`.
        start_draws: name -> (K, ...) draws (e.g. the worst Monte Carlo samples).
        objective: "max" or "rms", the worst-joint error maximised.
        steps: ascent steps (>= 1).
        learning_rate: adam's step on the scaled coordinates.
        progress: show a progress bar.

    Returns:
        A dict: "draws" (the best draws per start), "values" (their parameter values),
        "objective" ((K,) best worst-joint error, rad), "history" ((steps + 1, K)),
        "gradient_evaluations", "rollouts" (each a forward and a backward pass), "wall_s".

    Raises:
        ValueError: an unknown objective or a bad step count.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    which = OBJECTIVES.index(objective)
    plant = rollout.plant
    box = uncertainty.draw_box(plant)
    lo = {n: np.asarray(b[0]) for n, b in box.items()}
    width = {n: np.asarray(b[1] - b[0]) for n, b in box.items()}
    s = {n: np.clip((np.asarray(start_draws[n]) - lo[n]) / width[n], 0.0, 1.0) for n in box}
    opt = optax.adam(learning_rate)
    state = opt.init(s)
    start = time.perf_counter()
    k = len(next(iter(start_draws.values())))
    best_val, best_s, history = np.full(k, -np.inf), {n: v.copy() for n, v in s.items()}, []

    from tqdm.auto import tqdm

    for it in tqdm(range(steps + 1), desc="worst case", disable=not progress):
        errs, ok, grads = _evaluate(rollout, uncertainty, {n: lo[n] + width[n] * s[n] for n in s}, objective)
        worst = errs[:, which]
        ok = ok & np.isfinite(worst)
        better = ok & (worst > best_val)
        best_val[better] = worst[better]
        for n in s:
            best_s[n][better] = s[n][better]
        history.append(np.where(ok, worst, np.nan))
        if it == steps:
            break
        # ascent: minimise -error; a failed start gets no push
        g = {n: -np.where(ok.reshape((-1,) + (1,) * (grads[n].ndim - 1)), grads[n], 0.0) * width[n]
             for n in s}  # fmt: skip
        updates, state = opt.update(g, state, s)
        s = {n: np.clip(np.asarray(v), 0.0, 1.0) for n, v in optax.apply_updates(s, updates).items()}
    draws = {n: lo[n] + width[n] * best_s[n] for n in best_s}
    return dict(
        draws=draws, values={n: np.asarray(v) for n, v in uncertainty.values(draws, plant).items()},
        objective=best_val, history=np.array(history), gradient_evaluations=k * (steps + 1),
        rollouts=k * (steps + 1), wall_s=time.perf_counter() - start,
    )  # fmt: skip


def evaluate_in_batches(rollout, uncertainty, draws, objective, batch):
    """`errors_and_gradients` over K samples, `batch` at a time (one compiled shape; the last
    batch padded with its last sample).

    Arguments:
        rollout: a `SampleRollout`.
        uncertainty: the `Uncertainty`.
        draws: name -> (K, ...) draws.
        objective: "max" or "rms".
        batch: samples per call (None: all at once).

    Returns:
        errors (K, 2), ok (K,) and grads for the K samples.
    """
    k = len(next(iter(draws.values())))
    return batch_lib.in_chunks(lambda part: _evaluate(rollout, uncertainty, part, objective), draws, batch or k)


def best_starts(rollout: SampleRollout, uncertainty, candidates: dict, k: int, objective: str = "max"):
    """The k worst candidates by the gradient program's worst-joint error, scored k at a time
    (the ascent's compiled shape); a failed candidate ranks last.

    Arguments:
        rollout: a `SampleRollout`.
        uncertainty: the `Uncertainty`.
        candidates: name -> (C, ...) draws (e.g. the worst samples and the box's vertices).
        k: how many.
        objective: "max" or "rms".

    Returns:
        The chosen indices (k,) and their draws.
    """
    errs, ok, _ = evaluate_in_batches(rollout, uncertainty, candidates, objective, k)
    score = np.where(ok, errs[:, OBJECTIVES.index(objective)], -np.inf)
    chosen = np.argsort(-score)[:k]
    return chosen, {n: v[chosen] for n, v in candidates.items()}


def sensitivity(rollout: SampleRollout, uncertainty, draws: dict, batch: int | None = None) -> list[dict]:
    """Ranked sensitivities of the mean worst-joint RMS error to each parameter.

    The gradient of the mean over the samples with respect to a common shift of a
    parameter's draw, times its standard deviation: the change in mean RMS error for a
    one-sigma shift. Failed samples are left out of the mean.

    Arguments:
        rollout: a `SampleRollout`.
        uncertainty: the `Uncertainty`.
        draws: name -> (K, ...) the samples' draws.
        batch: samples per call (the compiled shape; None: all at once).

    Returns:
        Rows {"parameter", "joint" (from 1, or None for a shared draw), "gradient" (rad
        per draw unit), "spread", "effect_rad" = gradient x spread}, largest |effect| first.
    """
    _, ok, grads = evaluate_in_batches(rollout, uncertainty, draws, "rms", batch)
    count = max(int(ok.sum()), 1)
    mask = lambda v: np.where(ok.reshape((-1,) + (1,) * (v.ndim - 1)), v, 0.0)
    grad = {n: np.sum(mask(v), axis=0) / count for n, v in grads.items()}
    spread = uncertainty.spread()
    rows = []
    for n, g in grad.items():
        for j, gj in enumerate(np.atleast_1d(g)):
            rows.append(dict(parameter=n, joint=j + 1 if np.ndim(g) else None, gradient=float(gj),
                             spread=float(spread[n]), effect_rad=float(gj * spread[n])))  # fmt: skip
    rows.sort(key=lambda r: -abs(r["effect_rad"]))
    return rows


def mean_rms(rollout: SampleRollout, uncertainty, draws: dict, shift: dict, batch: int | None = None) -> float:
    """The mean worst-joint RMS error over shifted draws: what `sensitivity` differentiates,
    for checks by finite differences (the same compiled program's errors).

    Arguments:
        rollout: a `SampleRollout`.
        uncertainty: the `Uncertainty`.
        draws: name -> (K, ...) draws.
        shift: name -> the shift added to every sample's draw.
        batch: samples per call.

    Returns:
        The mean, rad.
    """
    shifted = {n: np.asarray(v) + np.asarray(shift.get(n, 0.0)) for n, v in draws.items()}
    errs, ok, _ = evaluate_in_batches(rollout, uncertainty, shifted, "rms", batch)
    return float(errs[ok, 1].mean())
