"""Can the actuators drive this motion? The load pressure the reference needs, against supply.

Tracking a reference exactly takes, at each instant, the load pressure
P_L = (J_m thm'' + B_m thm' + G thm + G G_n thm^3 + n_g T(q, q', q'')) / D_m
(docs/model.md 2), T the link torques of gravity and inertia along the motion. A
valve can hold at most |P_L| = P_s, so each joint's motor gives at most the
torque D_m P_s (D_m P_s / n_g at the joint). A reference that needs more cannot be
tracked: the rollout would stop at once with "pressure beyond supply". `check`
says so before anything is simulated, naming the joint and by how much.
"""

from __future__ import annotations

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import is_concrete
from .kernels.plant import PlantKernel, kernel_spec

N_TIMES = 201  # samples of the motion the check evaluates (the peak within ~0.5 % of the horizon)


@dataclasses.dataclass(frozen=True)
class Capacity:
    """The load the motion puts on each actuator, per joint (arrays of shape (N,)).

    Attributes:
        needed_pressure: peak |P_L| the reference needs, Pa.
        supply_pressure: P_s, Pa.
        time: when the peak comes, s.
        joint_torque: the peak as a torque at the joint, D_m |P_L| / n_g, N m.
        joint_capacity: D_m P_s / n_g, N m.
    """

    needed_pressure: np.ndarray
    supply_pressure: np.ndarray
    time: np.ndarray
    joint_torque: np.ndarray
    joint_capacity: np.ndarray

    @property
    def ratio(self) -> np.ndarray:
        """needed / available, per joint (above 1: the motion cannot be tracked)."""
        return self.needed_pressure / self.supply_pressure

    def problems(self, limit: float = 1.0) -> str:
        """The joints short of capacity.

        Arguments:
            limit: the largest ratio of needed to available load pressure that is fine.

        Returns:
            One line naming every joint whose ratio exceeds `limit`; empty if none does.
        """
        parts = [f"joint {i + 1} needs {self.joint_torque[i]:,.0f} N m at t = {self.time[i]:.2f} s, "
                 f"{self.ratio[i]:.2f}x what its actuator gives (D_m P_s / n_g = {self.joint_capacity[i]:,.0f} N m)"
                 for i in np.flatnonzero(self.ratio > limit)]  # fmt: skip
        return "; ".join(parts)


@eqx.filter_jit
def _peaks(plant, reference, ts, spec):
    n_g = plant.n_g
    xs = jax.vmap(lambda t: reference.motor_state(t, n_g)[0])(ts)
    if spec is None:
        p = jax.vmap(plant.load_pressure)(xs)
    else:
        kernel = PlantKernel.build(plant, spec)
        p = jnp.stack(jax.vmap(lambda x: kernel.terms(tuple(x))[3])(xs), axis=-1)
    p = jnp.abs(p)
    return jnp.max(p, axis=0), ts[jnp.argmax(p, axis=0)]


def capacity(plant, reference, t_final: float) -> Capacity:
    """The load pressure the reference needs of each actuator over [0, t_final].

    Arguments:
        plant: a `jaxhydro.Plant` (or any plant with `n_g`, `load_pressure`,
            `supply_pressure` and `actuators.Dm`) with concrete values; with a leading batch
            axis on every leaf, each plant of the batch.
        reference: the reference motion (`motor_state(t, n_g)`).
        t_final: horizon, s.

    Returns:
        A `Capacity`, per joint ((N,) arrays; (B, N) for a batch).
    """
    batched = np.ndim(plant.n_g) == 2
    one = jax.tree_util.tree_map(lambda a: a[0], plant) if batched else plant
    spec = kernel_spec(one)
    with jax.ensure_compile_time_eval():  # concrete values, also where the caller is being traced
        ts = jnp.linspace(0.0, float(t_final), N_TIMES)
        peaks = lambda p: _peaks(p, reference, ts, spec)
        needed, when = (np.asarray(a) for a in (jax.vmap(peaks)(plant) if batched else peaks(plant)))
    supply = np.broadcast_to(np.asarray(plant.supply_pressure, float), needed.shape)
    per_torque = np.asarray(plant.actuators.Dm, float) / np.asarray(plant.n_g, float)
    return Capacity(needed, supply, when, needed * per_torque, supply * per_torque)


def applies(plant, reference) -> bool:
    """Whether the check can run.

    Arguments:
        plant: the plant.
        reference: the reference motion.

    Returns:
        True for a hydraulic plant (with `n_g`, `actuators`, `load_pressure`) and a
        reference whose values are concrete and unbatched.
    """
    if not all(hasattr(plant, a) for a in ("n_g", "actuators", "load_pressure", "supply_pressure")):
        return False
    leaves = jax.tree_util.tree_leaves(eqx.filter((plant, reference), eqx.is_array_like))
    return all(is_concrete(x) and np.ndim(x) <= 3 for x in leaves) and np.ndim(plant.n_g) == 1


def warn_batch(plants, reference, t_final: float, *, context: str = "simulate_batch") -> None:
    """Warn where some plants of a batch need more load pressure than their supply (they
    will stop with "pressure beyond supply", reported per sample).

    Arguments:
        plants: a `jaxhydro.Plant` with a leading batch axis on every leaf (concrete values).
        reference: the reference motion.
        t_final: horizon, s.
        context: the caller named in the message.
    """
    if not applies(jax.tree_util.tree_map(lambda a: a[0], plants), reference):
        return
    ratio = capacity(plants, reference, t_final).ratio
    over = np.flatnonzero(ratio.max(axis=1) > 1)
    if over.size:
        worst = int(np.argmax(ratio.max(axis=1)))
        joint = int(np.argmax(ratio[worst]))
        warnings.warn(f"{context}: {over.size} of {len(ratio)} plants need more load pressure than their supply "
                      f"(the worst, sample {worst}, {ratio[worst, joint]:.2f}x on joint {joint + 1}): they will stop "
                      "with 'pressure beyond supply'", stacklevel=3)  # fmt: skip


def check(plant, reference, t_final: float, *, context: str = "simulate") -> None:
    """Raise where the reference needs more load pressure than some actuator's supply.

    Arguments:
        plant: the plant (concrete values; skipped where they are traced).
        reference: the reference motion.
        t_final: horizon, s.
        context: the caller named in the message.

    Raises:
        ValueError: one line naming each joint short of capacity and by how much.
    """
    if not applies(plant, reference):
        return
    problems = capacity(plant, reference, t_final).problems()
    if problems:
        escape = "check_capacity=False runs anyway" if context == "simulate" else "for the nominal plant"
        raise ValueError(
            f"{context}: the reference asks more than the actuators can give: {problems}; use larger motors "
            f"(D_m), a higher supply pressure (Ps) or a slower or lighter motion ({escape})"
        )


@eqx.filter_jit
def along(reference, ts):
    """The reference at each time of ts: its four outputs (q and three derivatives), each (T, N)."""
    return jax.vmap(reference)(ts)


def check_limits(plant, reference, t_final: float) -> None:
    """Raise where the reference leaves a joint's limits (`Arm.joint_limits`) within
    [0, t_final], naming the joint, when and by how much.

    Arguments:
        plant: the plant; skipped where its arm has no limits.
        reference: the reference motion (skipped where its values are traced).
        t_final: horizon, s.

    Raises:
        ValueError: one line naming the first joint whose reference leaves its limits.
    """
    arm = getattr(plant, "arm", None)
    limits = getattr(arm, "joint_limits", None)
    leaves = jax.tree_util.tree_leaves(eqx.filter(reference, eqx.is_array_like))
    if limits is None or not all(is_concrete(x) for x in leaves):
        return
    with jax.ensure_compile_time_eval():
        ts = jnp.linspace(0.0, float(t_final), 4 * N_TIMES)
        q = np.asarray(along(reference, ts)[0])
    lo, hi = np.asarray(limits, float).T
    for i, name in enumerate(arm.names):
        outside = (q[:, i] < lo[i]) | (q[:, i] > hi[i])
        if outside.any():
            first = int(np.argmax(outside))
            worst = int(np.argmax(np.maximum(lo[i] - q[:, i], q[:, i] - hi[i])))
            raise ValueError(f"reference: joint {name!r} is at {q[first, i]:.4g} rad at t = {float(ts[first]):.2f} s "
                             f"(at worst {q[worst, i]:.4g} rad), outside its limits [{lo[i]:.4g}, {hi[i]:.4g}] rad "
                             "(Arm.joint_limits)")  # fmt: skip
