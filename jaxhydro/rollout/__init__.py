"""Closed-loop rollout: plant + controller + reference -> `SimResult`.

Two modes:

* ``"sampled"`` (default): the loop a real controller runs. The control is
  computed every `dt` seconds and held (zero-order hold) while the plant is
  integrated over the period by `substeps` classic RK4 steps, all inside
  `lax.scan`.
* ``"continuous"``: the control law evaluated continuously and the controller's
  integral state integrated with the plant by an adaptive diffrax solver
  (Tsit5); meant for smooth switching functions, to check the sampled loop. The
  plant's right-hand side is the fast kernel's where it applies (the same values as
  `Plant.rhs`, a fraction of the compile time).

Two implementations of the sampled loop give the same trajectories (the tests
hold them together to 1e-11, the plant's dynamics to 1e-12):

* `fast` (used whenever it can be): the plant as a scalar kernel with the
  arm's geometry folded in (`jaxhydro.kernels`), the batch the minor axis
  under vmap, RK4 by hand;
* `reference`: the array implementation (`jaxhydro.plant.Plant.rhs`, the RK4
  of diffrax); it serves every `AbstractPlant` (e.g. `LinearPlant`), any diffrax
  solver, and arms whose geometry is traced.

The rollout is a pure function of pytrees: it jit-compiles, vmaps over plants
(payloads, parameters) and controllers, and differentiates end to end.

A run that goes wrong stops being integrated: from the first sample where the
state is non-finite, the tracking error exceeds `max_error`, or |P_L| exceeds
the supply pressure, the state is frozen and `status` says why (`Status`);
`t_stop` is the time of that first failing sample (t_final for a run that
finished). Arrays therefore stay finite.
"""

from __future__ import annotations

import dataclasses
import inspect
import warnings

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks, capacity
from .._compat import unwrap_jit
from ..controller import AbstractController
from ..kernels.arm import ArmSpec
from ..kernels.plant import kernel_spec_and_reason
from ..plant import AbstractPlant, Plant
from ..utils import compile_concurrently, gc_paused, staging
from ..valve import substeps_for
from .fast import simulate_fast
from .feedback import Feedback
from .reference import RK4, simulate_reference
from .results import SimResult, Status, Summary

__all__ = ["RK4", "SimResult", "Status", "Summary", "simulate", "simulate_batch"]

KERNELS = ("auto", "fast", "reference")


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """The static (compile-time) settings of a rollout."""

    n_steps: int
    dt: float
    substeps: int
    mode: str
    save_every: int
    solver: diffrax.AbstractSolver
    rtol: float
    atol: float
    checkpoint: bool
    max_solver_steps: int
    delay: int = 0  # control periods between a measurement and the command computed from it
    pressure_limit: float = 1.0  # a run stops where |P_L| > pressure_limit Ps


def _seconds(name, v) -> float:
    """A concrete positive number of seconds (Python number, or a 0-d array)."""
    if isinstance(v, jax.core.Tracer):
        raise TypeError(f"{name} sets the number of steps, so it must be concrete, not traced (got {v!r})")
    try:
        arr = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != () or not np.isfinite(arr) or not arr > 0:
        raise ValueError(f"{name} must be a positive finite number of seconds (a scalar), got {v!r}")
    return float(arr)


def _check_config(t_final, dt, substeps, mode, save_every, max_error, delay=0, valve=None, pressure_limit=1.0):
    """Check the settings; returns (n_steps, t_final, dt, substeps), substeps=None resolved
    to those that resolve the valve (`valve.substeps_for`)."""
    t_final, dt = _seconds("t_final", t_final), _seconds("dt", dt)
    if t_final < dt:
        raise ValueError(f"t_final ({t_final} s) must be at least dt ({dt} s)")
    n_steps = int(round(t_final / dt))
    if abs(n_steps * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(f"t_final ({t_final} s) must be a whole number of control periods dt ({dt} s)")
    if substeps is None:
        substeps = 1 if valve is None else substeps_for(valve, dt)
    if not isinstance(substeps, (int, np.integer)) or isinstance(substeps, bool) or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    if mode not in ("sampled", "continuous"):
        raise ValueError(f"mode must be 'sampled' or 'continuous', got {mode!r}")
    if not isinstance(save_every, (int, np.integer)) or save_every < 1 or n_steps % save_every:
        raise ValueError(
            f"save_every must be an integer >= 1 that divides the {n_steps} steps, got {save_every!r}"
        )
    if not max_error > 0:
        raise ValueError(f"max_error must be > 0 rad, got {max_error!r}")
    _checks.check_delay(delay)
    if delay >= n_steps:
        raise ValueError(f"delay ({delay} control periods) must be less than the run's {n_steps} periods")
    if delay and mode != "sampled":
        raise ValueError(f"delay={delay} needs mode='sampled' (a delay is counted in control periods)")
    if not (isinstance(pressure_limit, (int, float, np.integer, np.floating)) and pressure_limit >= 1.0):
        raise ValueError(f"pressure_limit must be a number >= 1 (times the supply pressure; inf: never stop on it), "
                         f"got {pressure_limit!r}")  # fmt: skip
    if valve is not None and valve.n_states and mode != "sampled":
        raise ValueError(f"mode={mode!r}: a valve with dynamics ({type(valve).__name__}) needs mode='sampled'")
    return n_steps, t_final, dt, int(substeps)


def _check_arguments(plant, controller, reference):
    for name, value, kind in (("plant", plant, AbstractPlant), ("controller", controller, AbstractController)):
        if not isinstance(value, kind):
            raise TypeError(
                f"simulate(plant, controller, reference, ...): {name} must be a jaxhydro.{kind.__name__}, "
                f"got {type(value).__name__}"
            )
    if not (callable(reference) and hasattr(reference, "motor_state") and hasattr(reference, "n_joints")):
        raise TypeError(
            "simulate(plant, controller, reference, ...): reference must be a reference motion "
            f"(a jaxhydro.AbstractReference, e.g. jaxhydro.CycloidalReference), got {type(reference).__name__}"
        )


def _fast_spec(plant, mode, solver, kernel):
    """The ArmSpec for the fast kernel, or None for the reference path: with a warning where
    a hydraulic `Plant` cannot take the kernel (`kernel_spec_and_reason`), an error where
    kernel='fast' asks for it."""
    if kernel == "reference":
        return None
    spec, why = kernel_spec_and_reason(plant)
    if spec is None and kernel == "auto" and isinstance(plant, Plant):
        warnings.warn(f"jaxhydro.simulate: using the reference rollout: {why}", stacklevel=4)
    if spec is not None and mode == "sampled" and solver is not None and not isinstance(solver, RK4):
        spec, why = None, f"solver={type(solver).__name__} (the fast kernel integrates with RK4)"
    if spec is None and kernel == "fast":
        raise ValueError(f"kernel='fast' cannot run this rollout: {why}")
    return spec


def simulate(
    plant: AbstractPlant,
    controller: AbstractController,
    reference,
    t_final: float = 3.0,
    dt: float = 1e-3,
    *,
    substeps: int | None = None,
    mode: str = "sampled",
    x0=None,
    save_every: int = 1,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = 1e-9,
    atol: float = 1e-9,
    max_error: float = float(np.pi),
    checkpoint: bool = False,
    max_solver_steps: int = 1_000_000,
    kernel: str = "auto",
    check_capacity: bool = True,
    delay: int = 0,
    estimator=None,
    key=None,
    pressure_limit: float = 1.0,
) -> SimResult:
    """Run the closed loop from t = 0 to t_final.

    Every setting is checked before anything is traced, and (with concrete values) the
    load pressure the reference needs against each actuator's supply (`jaxhydro.capacity`).

    Arguments:
        plant: the plant (`jaxhydro.Plant`, `LinearPlant` or any `AbstractPlant`).
        controller: an `AbstractController` (e.g. `PISMC.design(...)`, `IJC.design(...)`).
        reference: the reference motion (e.g. `CycloidalReference`).
        t_final: horizon, s.
        dt: control period, s (the controller runs every dt; zero-order hold).
        substeps: RK4 steps per control period (sampled mode). Default: 1 for the paper's
            static valve; for a valve with dynamics enough that the step resolves the spool
            (omega_v * dt / substeps <= 0.125, `jaxhydro.valve.substeps_for`), where the
            max tracking error is within 0.5 % of its converged value. A loop
            that chatters (e.g. a delay near the stability edge) may need more: check by doubling.
        mode: "sampled" (the loop a real controller runs) or "continuous" (the law
            evaluated continuously, an adaptive diffrax solver; to check the sampled loop).
        x0: initial motor state (3N,), default the reference's Xd(0).
        save_every: keep every k-th sample in the result's arrays (`summary` covers all).
        solver: a diffrax solver; default RK4 (sampled) or Tsit5 with a PID step-size
            controller that steps onto the reference's breakpoints (continuous).
        rtol: the adaptive solver's relative tolerance (continuous mode).
        atol: the adaptive solver's absolute tolerance (continuous mode).
        max_error: a tracking error beyond this (rad) stops the run (`Status.DIVERGED`).
        checkpoint: rematerialise the loop in about sqrt(n) segments in reverse mode
            (memory sublinear in the horizon, one more forward pass).
        max_solver_steps: the adaptive solver's step budget (continuous mode).
        kernel: "auto" (the fast kernel where it applies, else the reference
            implementation, with a warning saying why), "fast" (raise if it does not
            apply) or "reference".
        check_capacity: refuse a reference that needs more load pressure than some
            actuator's supply (False: run anyway; it will stop with `Status.OVERPRESSURE`).
        delay: whole control periods between a measurement and its command (sampled mode):
            the command applied over [t_k, t_k+1) is the one computed from the state at
            t_(k - delay), zero before; the controller's own state advances every period.
        estimator: what the controller sees (sampled mode): an `AbstractEstimator` that
            reconstructs the motor state from the plant's `sensors` (`FilteredDifference`,
            `LevantDifferentiator`, ...); None: the exact state (`ExactState`).
        key: a `jax.random` key for the sensors' noise (sample k's from fold_in(key, k));
            None: `jax.random.key(0)`. The same key gives the same run.
        pressure_limit: a run stops (`Status.OVERPRESSURE`) at the first sample where some
            |P_L| exceeds pressure_limit x Ps (>= 1; inf: never, the peak is still in
            `summary.peak_load_pressure`). Beyond Ps the valve passes no flow from the supply,
            so P_L got there by the motor pumping against a closed port: the model's edge.

    Returns:
        A `SimResult`: saved samples (t, q, q_ref, u, sigma, load_pressure), `status`,
        `t_stop` and the per-joint `summary` of every sample up to `t_stop`.

    Raises:
        ValueError: a setting out of range, or a reference beyond the actuators' capacity.
        TypeError: an argument of the wrong kind.
    """
    feedback = _feedback(plant, estimator, key, mode)  # before anything compiles (the capacity check)
    cfg, spec, x0, max_error = _prepare(
        plant, controller, reference, t_final, dt, substeps=substeps, mode=mode, x0=x0, save_every=save_every,
        solver=solver, rtol=rtol, atol=atol, max_error=max_error, checkpoint=checkpoint,
        max_solver_steps=max_solver_steps, kernel=kernel, check_capacity=check_capacity, delay=delay,
        pressure_limit=pressure_limit,
    )  # fmt: skip
    return run_prepared(plant, controller, reference, x0, max_error, cfg, spec, feedback)


def _feedback(plant, estimator, key, mode) -> Feedback | None:
    """The loop's `Feedback` (None for the exact state), refused outside the sampled mode."""
    if not isinstance(plant, AbstractPlant):
        return None  # `_prepare` names the argument
    feedback = Feedback.of(plant, estimator, key)
    if feedback is not None and mode != "sampled":
        raise ValueError("sensors and estimators need mode='sampled' (they act at the control samples)")
    return feedback


def compile_ahead(runs, workers: int | None = None) -> None:
    """Compile the programs of several `simulate` calls at once, before they run.

    Each program is traced in turn while the last compiles (`utils.compile_concurrently`),
    so a study of a few compile-bound runs keeps every core busy. The calls that follow,
    with arguments of the same shapes, find their programs compiled (JAX's caches).

    Arguments:
        runs: ``(plant, controller, reference, kwargs)`` per call, `kwargs` the keyword
            arguments of `simulate` (t_final, dt, mode, ...; its defaults elsewhere).
        workers: compile threads (default: one per core).
    """
    def lowered():
        for plant, controller, reference, kw in runs:
            call = inspect.signature(simulate).bind(plant, controller, reference, **kw)
            call.apply_defaults()  # simulate's defaults, as the call that follows takes them
            estimator, key = call.arguments.pop("estimator"), call.arguments.pop("key")
            feedback = _feedback(plant, estimator, key, call.arguments["mode"])
            cfg, spec, x0, max_error = _prepare(*call.args, **call.kwargs)
            program = simulate_fast if spec is not None and cfg.mode == "sampled" else simulate_reference
            yield program.lower(plant, controller, reference, x0, max_error, feedback, cfg, spec)

    compile_concurrently(lowered(), workers)


def run_prepared(plant, controller, reference, x0, max_error, cfg, spec, feedback=None):
    """The rollout of settings checked by `_prepare`: the fast loop where the kernel applies
    (spec) in sampled mode; else the reference loop, or the continuous loop (on the kernel's
    right-hand side where spec is given).

    Traced into a user's program (an argument is a tracer, under `jax.jit`) the loop is
    traced inline rather than as a jitted function of its own, which vmap would batch in a
    second pass (a smaller program that compiles faster). Under an eager `jax.vmap` or
    `jax.grad` alone the jitted loop is called, so the transformation makes one compiled
    program, not one per operation. The garbage collector is paused meanwhile
    (`utils.gc_paused`): tracing allocates many short-lived objects."""
    program = simulate_fast if spec is not None and cfg.mode == "sampled" else simulate_reference
    traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves((plant, controller, reference, x0)))
    if traced and staging():
        program = unwrap_jit(program)
    with gc_paused():
        return program(plant, controller, reference, x0, max_error, feedback, cfg, spec)


def _prepare(plant, controller, reference, t_final, dt, *, substeps=None, mode="sampled", x0=None, save_every=1,
             solver=None, rtol=1e-9, atol=1e-9, max_error=float(np.pi), checkpoint=False,
             max_solver_steps=1_000_000, kernel="auto", spec=None, check_capacity=False, delay=0,
             pressure_limit=1.0):  # fmt: skip
    """Check every setting (before anything is traced); return (cfg, spec or None, x0, max_error).
    With `check_capacity`, also the reference against the actuators (`capacity.check`)."""
    _check_arguments(plant, controller, reference)
    n_steps, t_final, dt, substeps = _check_config(t_final, dt, substeps, mode, save_every, max_error, delay,
                                                   plant.valve, pressure_limit)  # fmt: skip
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    n = plant.n_joints
    if reference.n_joints != n:
        raise ValueError(f"reference has {reference.n_joints} joints, the plant {n}")
    capacity.check_limits(plant, reference, t_final)
    if check_capacity:
        capacity.check(plant, reference, t_final)
    if spec is None:
        spec = _fast_spec(plant, mode, solver, kernel)
    if solver is None:
        solver = RK4() if mode == "sampled" else diffrax.Tsit5()
    cfg = RolloutConfig(
        n_steps=n_steps, dt=dt, substeps=int(substeps), mode=mode,
        save_every=int(save_every), solver=solver, rtol=float(rtol), atol=float(atol),
        checkpoint=bool(checkpoint), max_solver_steps=int(max_solver_steps), delay=int(delay),
        pressure_limit=float(pressure_limit),
    )  # fmt: skip
    if x0 is None:
        x0 = reference.motor_state(jnp.zeros((), dtype=controller.n_g.dtype), controller.n_g)[0]
    x0 = jnp.asarray(x0)
    if x0.shape != (3 * n,):
        raise ValueError(f"x0 must have shape ({3 * n},), got {x0.shape}")
    return cfg, spec, x0, jnp.asarray(max_error, x0.dtype)


_GEOMETRY = (lambda p: p.arm.joint_axis, lambda p: p.arm.joint_rotation)


def _batch_size(plants) -> int:
    sizes = {np.shape(leaf)[0] for leaf in jax.tree_util.tree_leaves(plants) if np.ndim(leaf) > 0}
    sizes |= {np.shape(plants.u_max)[0]} if np.ndim(plants.u_max) else set()
    if len(sizes) != 1:
        raise ValueError(f"plants must carry one leading batch axis on every leaf, got leading sizes {sorted(sizes)}")
    return sizes.pop()


def simulate_batch(plants: Plant, controller, reference, t_final: float = 3.0, dt: float = 1e-3, *, mesh=None, **kw):
    """`simulate` for a batch of plants, sharded over all local devices.

    Arguments:
        plants: a `Plant` with a leading batch axis (B) on every leaf, e.g.
            ``jax.vmap(lambda xi: jh.default_plant(payload=xi))(payloads)``. The arm's
            geometry (joint axes and fixed rotations) must be the same for every sample,
            so that the fast kernel applies.
        controller: the controller every sample runs (unbatched).
        reference: the reference motion.
        t_final: horizon, s.
        dt: control period, s.
        mesh: a `jax.sharding.Mesh` with axis 'batch' (default: a 1-D mesh over
            `jax.devices()`); the batch is padded to a multiple of its device count.
        **kw: other keyword arguments of `simulate`; `check_capacity` (default True) warns
            where some plants need more load pressure than their supply, instead of refusing;
            with `key`, sample i's sensor noise comes from fold_in(key, i).

    Returns:
        What ``jax.vmap(lambda p: simulate(p, ...))(plants)`` returns: a `SimResult` with a
        leading batch axis; `status` is per sample (a failed sample is never averaged in).
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    if not isinstance(plants, Plant):
        raise TypeError(f"simulate_batch: plants must be a batched jaxhydro.Plant, got {type(plants).__name__}")
    b = _batch_size(plants)
    for get in _GEOMETRY:
        geo = np.asarray(get(plants))
        if not np.all(geo == geo[:1]):
            raise ValueError("simulate_batch: joint_axis and joint_rotation must be the same for every sample")
    first = jax.tree_util.tree_map(lambda a: a[0], plants)
    check_capacity = kw.pop("check_capacity", True)
    estimator, key = kw.pop("estimator", None), kw.pop("key", None)
    feedback = _feedback(first, estimator, key, kw.get("mode", "sampled"))
    cfg, spec, x0, max_error = _prepare(first, controller, reference, t_final, dt, **kw)
    if check_capacity:  # a batch is a study: samples beyond their actuators are reported, not refused
        capacity.warn_batch(plants, reference, cfg.n_steps * cfg.dt)
    if spec is not None:  # structural zeros: those of every sample
        spec = ArmSpec.from_arm(plants.arm, plants.gravity, batched=True)
    mesh = mesh or Mesh(np.array(jax.devices()), ("batch",))
    pad = (-b) % mesh.devices.size
    keys = None if feedback is None else jax.vmap(lambda i: jax.random.fold_in(feedback.key, i))(jnp.arange(b + pad))
    if pad:
        plants = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, 0)]), plants)
    plants = jax.device_put(plants, NamedSharding(mesh, PartitionSpec("batch")))
    out = _batched_rollout(plants, controller, reference, x0, max_error, cfg, spec, feedback, keys)
    return jax.tree_util.tree_map(lambda a: a[:b], out) if pad else out


@eqx.filter_jit
def _batched_rollout(plants, controller, reference, x0, max_error, cfg, spec, feedback, keys):
    def one(p, key):
        f = None if feedback is None else eqx.tree_at(lambda f: f.key, feedback, key)
        return run_prepared(p, controller, reference, x0, max_error, cfg, spec, f)

    return jax.vmap(one)(plants, keys)
