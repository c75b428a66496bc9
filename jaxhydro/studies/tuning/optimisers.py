"""The optimisers `tune` steps with, as strategy objects: `Adam`, any optax transformation (`Optax`), `LBFGS`.

An optimiser is one class with `init(gains) -> state` and `step(...) -> Step`; `tune` calls
them and keeps the rest (batches, scoring, the best gains, checkpoints). A new optimiser
subclasses `Optimiser` and writes `init`, `update` (a step with a finite cost and gradient)
and `reject` (a step without). Its state must be a pytree whose structure `init` fixes, so
that a checkpoint can be read back into it. `OPTIMISERS` maps the CLI's `--method` names to
the classes.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .objective import _size, forward


def _finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))


def _norm(tree) -> float:
    return float(np.sqrt(sum(float(np.sum(np.asarray(x) ** 2)) for x in jax.tree_util.tree_leaves(tree))))


def _axpy(a, x, y):
    """a x + y over pytrees of gains."""
    return jax.tree_util.tree_map(lambda u, v: a * u + v, x, y)


def _dot(x, y) -> float:
    return float(sum(float(np.sum(np.asarray(u) * np.asarray(v)))
                     for u, v in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y))))  # fmt: skip


@dataclasses.dataclass
class Step:
    """What one optimiser step did.

    Attributes:
        gains: the gains to go on from (the step's result, or where a rejection went back to).
        state: the optimiser's state after the step.
        reason: why the step was rejected; None where it was accepted.
        info: entries for the step's history record.
        forward_rollouts: forward sample rollouts the step spent (e.g. a line search's).
        forwarded: `forward`'s result at the new gains on the step's draws, where the step
            computed it (a tail gradient reuses it).
        warnings: messages for the run's log and report.
        stop: why the run ends here; None to go on.
        new_batch: draw a new fixed batch for the next steps.
    """

    gains: Any
    state: Any
    reason: str | None = None
    info: dict = dataclasses.field(default_factory=dict)
    forward_rollouts: int = 0
    forwarded: Any = None
    warnings: list = dataclasses.field(default_factory=list)
    stop: str | None = None
    new_batch: bool = False


class Optimiser:
    """The strategy of a tuning's steps (subclass it as a frozen dataclass).

    Attributes:
        name: the name reports and checkpoints record (`OPTIMISERS`' key for the built-in ones).
        fresh_samples: whether it may step on fresh plants every step (else on a fixed batch).
    """

    name: ClassVar[str] = "optimiser"
    fresh_samples: ClassVar[bool] = True

    def init(self, gains):
        """The state at the start.

        Arguments:
            gains: the start gains.

        Returns:
            A pytree whose structure depends on the gains' only (a checkpoint is read back into it).
        """
        raise NotImplementedError

    def step(self, objective, gains, state, value, grad, draws, *, k: int, history: list) -> Step:
        """One step from `gains`; a non-finite cost or gradient goes to `reject`.

        Arguments:
            objective: the `Objective` (for the forward evaluations a step may make).
            gains: the current gains.
            state: the optimiser's state.
            value: the batch cost at `gains` (float).
            grad: its gradient (a pytree like `gains`, log units).
            draws: the step's batch.
            k: the step's index.
            history: the records of the steps before (for guards on recent costs).

        Returns:
            The `Step`.
        """
        if not (np.isfinite(value) and _finite(grad)):
            return self.reject(gains, state, "non-finite cost or gradient", k=k)
        return self.update(objective, gains, state, value, grad, draws, k=k, history=history)

    def update(self, objective, gains, state, value, grad, draws, *, k: int, history: list) -> Step:
        """A step with a finite cost and gradient; its arguments are `step`'s.

        Returns:
            The `Step`: the new gains and state, or a rejection (`Step.reason`).
        """
        raise NotImplementedError

    def reject(self, gains, state, reason: str, *, k: int) -> Step:
        """A step refused before any update.

        Arguments:
            gains: the current gains.
            state: the optimiser's state.
            reason: why (it goes into the history).
            k: the step's index.

        Returns:
            The `Step`, its `reason` set: where to go on from, and whether to stop.
        """
        raise NotImplementedError

    def settings(self) -> dict:
        """Its name and settings (JSON): what a report records and a resume compares."""
        fields = dataclasses.fields(self) if dataclasses.is_dataclass(self) else ()
        return {"name": self.name, **{f.name: getattr(self, f.name) for f in fields}}


class GuardedState(NamedTuple):
    """`Adam`'s and `Optax`'s state: the transformation's, the step-size factor, the last accepted point."""

    inner: Any
    scale: jax.Array  # the step size's factor, halved at each rejection, regrown after accepted steps
    last_gains: Any  # the gains of the last accepted step, before its update
    last_inner: Any
    rejections: jax.Array  # rejected steps in a row


def _check_positive(obj, *names):
    for name in names:
        v = getattr(obj, name)
        if not v > 0:
            raise ValueError(f"{type(obj).__name__}: {name} must be > 0, got {v!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class _Guarded(Optimiser):
    """An optax transformation after gradient clipping, with the guards `Adam` describes."""

    clip: float = 1.0
    jump_factor: float = 5.0
    max_rejections: int = 10
    check_every: int = 25
    recovery: float = 1.25

    def __post_init__(self):
        _check_positive(self, "clip", "jump_factor")
        if not self.recovery >= 1:
            raise ValueError(f"{type(self).__name__}: recovery must be >= 1, got {self.recovery!r}")
        for name in ("max_rejections", "check_every"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{type(self).__name__}: {name} must be an integer >= 1, got {v!r}")

    def transformation(self) -> optax.GradientTransformation:
        raise NotImplementedError

    def _chain(self):
        return optax.chain(optax.clip_by_global_norm(self.clip), self.transformation())

    def init(self, gains) -> GuardedState:
        inner = self._chain().init(gains)
        return GuardedState(inner, jnp.asarray(1.0), gains, inner, jnp.asarray(0))

    def _guard(self, value, gnorm, history) -> str | None:
        accepted = [h for h in history if h["accepted"]][-10:]
        costs = np.median([h["cost"] for h in accepted]) if accepted else 0.0
        norms = np.median([h["grad_norm"] for h in accepted]) if len(accepted) >= 3 else 0.0
        if costs > 0 and value > self.jump_factor * costs:
            return f"cost jumped {value / costs:.1f}x (a chattering cliff?)"
        if norms > 0 and gnorm > 1e3 * norms:  # a zero median (a flat cost) is no history to judge by
            return f"gradient norm {gnorm:.3g} exploded ({gnorm / norms:.0f}x its recent median)"
        return None

    def update(self, objective, gains, state, value, grad, draws, *, k, history) -> Step:
        gnorm = _norm(grad)
        reason = self._guard(value, gnorm, history)
        if reason is not None:
            return self.reject(gains, state, reason, k=k)
        updates, inner = self._chain().update(grad, state.inner, gains)
        updates = jax.tree_util.tree_map(lambda u: state.scale * u, updates)
        # a rejection may come from a hard batch rather than the step, so the step size grows
        # back once steps are accepted again: repeated rejections cannot stall the run for good
        scale = jnp.minimum(1.0, state.scale * self.recovery)
        out = Step(optax.apply_updates(gains, updates), GuardedState(inner, scale, gains, state.inner,
                                                                      jnp.asarray(0)))  # fmt: skip
        if k % self.check_every == 0 and gnorm > 0:
            check = _directional_check(objective, gains, grad, draws)
            out.info["directional_check"] = check
            out.forward_rollouts = 2 * _size(draws)
            if not check["agrees"]:
                out.warnings.append(f"step {k}: the gradient disagrees with a finite difference along it ({check}); "
                                    "the loop may be past the chattering boundary")  # fmt: skip
        return out

    def reject(self, gains, state, reason, *, k) -> Step:
        scale, n = state.scale * 0.5, state.rejections + 1
        out = Step(state.last_gains, GuardedState(state.last_inner, scale, state.last_gains, state.last_inner, n),
                   reason=reason)  # fmt: skip
        out.warnings.append(f"step {k}: rejected ({reason}); back to the last accepted gains, "
                            f"step size x{float(scale):g}")  # fmt: skip
        if int(n) >= self.max_rejections:
            out.stop = f"stopped after {int(n)} rejected steps in a row"
        return out


@dataclasses.dataclass(frozen=True)
class Adam(_Guarded):
    """Adam on fresh plants every step, the gradient's global norm clipped, with guards.

    A step whose cost jumps past `jump_factor` x the median of the last accepted steps (a
    chattering cliff), or whose gradient norm exceeds 1,000 x their median, is rejected: the
    gains go back to where the last accepted step started and the step size is halved,
    to grow back by `recovery` per accepted step (up to its start); `max_rejections` in a
    row end the run. Every `check_every` steps a central difference
    along the gradient tells whether it still describes the cost (past the chattering
    boundary the loop is chaotic and it does not).

    Arguments:
        learning_rate: adam's step, log-gain units.
        clip: the gradient's global norm is clipped to this.
        jump_factor: a cost above this x the recent accepted steps' median is rejected.
        max_rejections: rejected steps in a row that end the run.
        check_every: steps between directional finite-difference checks of the gradient.
        recovery: the step size's factor after each accepted step (>= 1; 1: no regrowth).
    """

    name: ClassVar[str] = "adam"
    learning_rate: float = 0.02

    def __post_init__(self):
        super().__post_init__()
        _check_positive(self, "learning_rate")

    def transformation(self) -> optax.GradientTransformation:
        return optax.adam(self.learning_rate)


@dataclasses.dataclass(frozen=True)
class Optax(_Guarded):
    """Any optax transformation, on fresh plants every step, with `Adam`'s clipping and guards.

    Arguments:
        optimizer: the optax transformation (e.g. `optax.sgd(1e-3)`). A resume cannot compare
            its own settings, only the guards'.
        clip: as `Adam`'s.
        jump_factor: as `Adam`'s.
        max_rejections: as `Adam`'s.
        check_every: as `Adam`'s.
        recovery: as `Adam`'s.
    """

    name: ClassVar[str] = "optax"
    optimizer: optax.GradientTransformation

    def transformation(self) -> optax.GradientTransformation:
        return self.optimizer

    def settings(self) -> dict:
        return {k: v for k, v in super().settings().items() if k != "optimizer"}


class LBFGSState(NamedTuple):
    """`LBFGS`'s state: optax's L-BFGS memory and the stalls in a row."""

    inner: Any
    stalls: jax.Array


@functools.cache
def _lbfgs(memory_size: int):
    """The L-BFGS direction -H g (optax) and its jitted update."""
    t = optax.chain(optax.scale_by_lbfgs(memory_size=memory_size), optax.scale(-1.0))
    return t, jax.jit(t.update)


@dataclasses.dataclass(frozen=True)
class LBFGS(Optimiser):
    """optax's L-BFGS direction on a fixed batch with a backtracking line search: no step raises its cost.

    The direction's length is capped at `max_step` and halved until the batch cost falls by
    the Armijo condition (at most `max_backtracks` forward evaluations). Where no decrease is
    found, the memory is reset and a new fixed batch drawn (a stall is often a kink of the
    batch's CVaR, which new plants move); `max_stalls` stalls in a row end the run.

    Arguments:
        max_step: the longest step, log-gain units.
        max_backtracks: forward evaluations per line search.
        memory_size: the curvature pairs L-BFGS keeps.
        max_stalls: stalls in a row that end the run.
    """

    name: ClassVar[str] = "lbfgs"
    fresh_samples: ClassVar[bool] = False
    max_step: float = 0.5
    max_backtracks: int = 8
    memory_size: int = 10
    max_stalls: int = 3

    def __post_init__(self):
        if not self.max_step > 0:
            raise ValueError(f"max_step must be > 0 (log-gain units), got {self.max_step}")
        for name in ("max_backtracks", "memory_size", "max_stalls"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")

    def init(self, gains) -> LBFGSState:
        return LBFGSState(_lbfgs(self.memory_size)[0].init(gains), jnp.asarray(0))

    def update(self, objective, gains, state, value, grad, draws, *, k, history) -> Step:
        t, t_update = _lbfgs(self.memory_size)
        direction, inner = t_update(grad, state.inner, gains)
        slope = _dot(grad, direction)
        if not (np.isfinite(slope) and slope < 0):  # curvature lost (non-convex): restart the memory
            direction, slope = jax.tree_util.tree_map(lambda g: -g, grad), -_norm(grad) ** 2
            inner = t.init(gains)
        length = _norm(direction)
        alpha = min(1.0, self.max_step / length) if length > 0 else 0.0
        for n in range(1, self.max_backtracks + 1):
            trial = _axpy(alpha, direction, gains)
            fwd = forward(objective, trial, draws)
            f = float(fwd[0])
            if np.isfinite(f) and f <= value + 1e-4 * alpha * slope:
                return Step(trial, LBFGSState(inner, jnp.asarray(0)), forward_rollouts=n * _size(draws), forwarded=fwd,
                            info=dict(step_length=alpha * length, trial_cost=f, trials=n))  # fmt: skip
            alpha *= 0.5
        reason = f"no decrease along the L-BFGS direction in {self.max_backtracks} halvings"
        out = self.reject(gains, state, reason, k=k)
        out.info.update(line_search=reason, trials=self.max_backtracks)
        out.forward_rollouts = self.max_backtracks * _size(draws)
        return out

    def reject(self, gains, state, reason, *, k) -> Step:
        stalls = state.stalls + 1
        out = Step(gains, LBFGSState(_lbfgs(self.memory_size)[0].init(gains), stalls), reason=reason, new_batch=True)
        out.warnings.append(f"step {k}: {reason}; L-BFGS memory reset, a new training batch")
        if int(stalls) >= self.max_stalls:
            out.stop = (f"stopped at step {k}: no decrease on {int(stalls)} batches in a row (converged, or at a "
                        "chattering cliff where the gradient no longer describes the cost)")  # fmt: skip
        return out


OPTIMISERS: dict[str, type[Optimiser]] = {"adam": Adam, "lbfgs": LBFGS}


def option_names() -> set[str]:
    """The settings of the built-in optimisers (what `tune` and `run` pass on to them)."""
    return {f.name for cls in (*OPTIMISERS.values(), Optax) for f in dataclasses.fields(cls)} - {"optimizer"}


def resolve_optimiser(method: str | None = None, optimizer=None, **options) -> Optimiser:
    """The optimiser a `method` name or an `optimizer` stands for.

    Arguments:
        method: a key of `OPTIMISERS` ("adam", "lbfgs"); None: "adam", or `optimizer`'s.
        optimizer: an `Optimiser` (taken as it is), an optax transformation (wrapped in
            `Optax`), or None.
        **options: settings of the class `method` names (e.g. learning_rate, max_step); None
            values, and the settings of another built-in optimiser, are ignored.

    Returns:
        The `Optimiser`.
    """
    unknown = sorted(set(options) - option_names())
    if unknown:
        raise TypeError(f"unknown optimiser settings {unknown}; the settings are {sorted(option_names())}")
    given = {k: v for k, v in options.items() if v is not None}
    if isinstance(optimizer, Optimiser):
        if method is not None and method != optimizer.name:
            raise ValueError(f"method {method!r} and optimizer {optimizer.name!r} disagree: give one")
        if given:
            raise ValueError(f"{sorted(given)} are settings of the optimizer itself: set them there")
        return optimizer
    if method is not None and method not in OPTIMISERS:
        raise ValueError(f"method must be one of {tuple(OPTIMISERS)}, got {method!r}")
    if optimizer is not None:
        if method not in (None, "adam"):
            raise ValueError(f"method {method!r} takes no optax optimizer (its step is its own)")
        cls, given = Optax, {**given, "optimizer": optimizer}
    else:
        cls = OPTIMISERS[method or "adam"]
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in given.items() if k in names})


def _directional_check(objective, gains, grad, draws, rel_step=1e-3) -> dict:
    """The gradient along its own direction against a central difference of the cost there."""
    gnorm = _norm(grad)
    direction = jax.tree_util.tree_map(lambda g: g / gnorm, grad)
    h = rel_step
    fp = float(forward(objective, _axpy(h, direction, gains), draws)[0])
    fm = float(forward(objective, _axpy(-h, direction, gains), draws)[0])
    fd = (fp - fm) / (2 * h)
    return dict(gradient=gnorm, finite_difference=fd, agrees=bool(np.isfinite(fd) and abs(fd - gnorm) <= 0.5 * abs(gnorm)))
