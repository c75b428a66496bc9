"""Servo-valve spool dynamics: from the held command U to the opening the flow law takes
(docs/model.md 9).

The paper's valve is static: the spool sits where the command puts it, X_v = K_v U. A
real spool lags the command. A valve model is one small class with the spool's states, their
rate under the held command and the opening they give; the actuators carry one
(`Actuators.valve`), and the rollout integrates its states with the plant in the same RK4
steps. The opening u_v is in volts of command (X_v = K_v u_v), so the flow law (4)-(12)
takes u_v where the paper has U. Every parameter is a leaf (a scalar shared by the joints
or an (N,) array, one per joint) that traces, vmaps and differentiates.

A new valve model is one subclass: `n_states`, `rate`, `opening`, `bandwidth`.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _checks
from .utils import as_float


class AbstractValve(eqx.Module):
    """The base class of a valve model: the spool's states z and the opening u_v they give.

    `rate` and `opening` work elementwise: the states and the command are arrays of one
    shape (an (N,) array of joints, or the scalars of one joint in the fast kernel, `joint`).
    """

    n_states: ClassVar[int]  # spool states per joint

    @abc.abstractmethod
    def rate(self, z: tuple, u) -> tuple:
        """The spool states' rates under the held command.

        Arguments:
            z: `n_states` arrays shaped like u: the spool states.
            u: the held (saturated) command U, V.

        Returns:
            `n_states` arrays, the rates of z.
        """

    @abc.abstractmethod
    def opening(self, z: tuple, u):
        """The spool opening u_v the flow law takes, V of command.

        Arguments:
            z: the spool states.
            u: the held command U, V.

        Returns:
            u_v, shaped like u.
        """

    @property
    @abc.abstractmethod
    def bandwidth(self) -> Float[Array, "*n"]:
        """The spool's fastest rate, rad/s (inf for a static valve): the rollout's step
        must resolve it (`substeps_for`)."""

    def joint(self, i: int, n_joints: int) -> AbstractValve:
        """The valve of joint i alone: each parameter's entry i (a shared one as it is).

        Arguments:
            i: the joint.
            n_joints: N.

        Returns:
            A valve of the same class with scalar parameters.
        """

        def pick(a):
            return a if np.ndim(a) == 0 else a[..., i]

        return type(self)(**{name: pick(getattr(self, name)) for name in self.parameter_names()})

    def initial_state(self, like) -> tuple:
        """The spool at rest and closed, u_v(0) = u_v'(0) = 0.

        Arguments:
            like: an array shaped and typed like the command.

        Returns:
            `n_states` zero arrays.
        """
        return tuple(jnp.zeros_like(like) for _ in range(self.n_states))

    def check_joints(self, n_joints: int) -> None:
        """Raise ValueError unless every parameter is a scalar or has shape (N,).

        Arguments:
            n_joints: N.
        """
        for name in self.parameter_names():
            shape = np.shape(getattr(self, name))
            if shape not in ((), (n_joints,)):
                raise ValueError(f"{name} must be a scalar or have shape ({n_joints},), got {shape}")

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        """The model's parameters, the names the uncertainty spec and the CLI accept."""
        return tuple(f.name for f in dataclasses.fields(cls))


class IdealValve(AbstractValve):
    """The paper's static valve: the spool follows the command at once, u_v = U (the default)."""

    n_states: ClassVar[int] = 0

    def rate(self, z, u):
        return ()

    def opening(self, z, u):
        return u

    @property
    def bandwidth(self):
        return jnp.asarray(np.inf)


class FirstOrderValve(AbstractValve):
    """A first-order spool lag: u_v' = omega_v (U - u_v).

    Attributes:
        omega_v: the spool's bandwidth, rad/s (> 0; servo valves: 2 pi x 50-200 Hz), a
            scalar (every joint) or (N,).

    Raises:
        ValueError: omega_v not finite and > 0 (checked on concrete values).
    """

    n_states: ClassVar[int] = 1
    omega_v: Float[Array, "*n"] = eqx.field(converter=as_float)

    def __check_init__(self):
        _checks.check_positive("omega_v", self.omega_v, "rad/s")

    def rate(self, z, u):
        (u_v,) = z
        return (self.omega_v * (u - u_v),)

    def opening(self, z, u):
        return z[0]

    @property
    def bandwidth(self):
        return self.omega_v


class SecondOrderValve(AbstractValve):
    """A second-order spool: u_v'' = omega_v^2 (U - u_v) - 2 zeta_v omega_v u_v'.

    Attributes:
        omega_v: the spool's natural frequency, rad/s (> 0), a scalar or (N,).
        zeta_v: its damping ratio (>= 0; servo valves about 0.5-0.9), a scalar or (N,).

    Raises:
        ValueError: omega_v not finite and > 0, or zeta_v not finite and >= 0 (checked on
            concrete values).
    """

    n_states: ClassVar[int] = 2
    omega_v: Float[Array, "*n"] = eqx.field(converter=as_float)
    zeta_v: Float[Array, "*n"] = eqx.field(converter=as_float, default=0.7)

    def __check_init__(self):
        _checks.check_positive("omega_v", self.omega_v, "rad/s")
        _checks.check_nonnegative("zeta_v", self.zeta_v)

    def rate(self, z, u):
        u_v, u_v_rate = z
        w = self.omega_v
        return (u_v_rate, w * w * (u - u_v) - 2 * self.zeta_v * w * u_v_rate)

    def opening(self, z, u):
        return z[0]

    @property
    def bandwidth(self):
        return self.omega_v


VALVES = {"ideal": IdealValve, "first-order": FirstOrderValve, "second-order": SecondOrderValve}

# with omega_v * h <= 0.125 (h the RK4 step) the max tracking error is within 0.5 % of its
# converged value on the cases of benchmarks/real_loop_reference.py (80-300 Hz valves)
MAX_STEP_PHASE = 0.125


def substeps_for(valve: AbstractValve, dt: float) -> int:
    """The RK4 steps per control period that resolve the valve: the smallest count with
    bandwidth * dt / substeps <= `MAX_STEP_PHASE` (1 for a static valve).

    Arguments:
        valve: the valve model, concrete parameters.
        dt: the control period, s.

    Returns:
        The count, >= 1.

    Raises:
        ValueError: the valve's parameters are traced (pass `substeps=` instead).
    """
    if valve.n_states == 0:
        return 1
    if not _checks.is_concrete(valve):
        raise ValueError(
            "substeps: the valve's parameters are traced, so the steps that resolve it cannot be "
            "chosen; pass substeps= (e.g. jaxhydro.valve.substeps_for(valve, dt) of the fastest valve)"
        )
    fastest = float(np.max(np.asarray(valve.bandwidth)))
    return max(1, int(np.ceil(fastest * float(dt) / MAX_STEP_PHASE - 1e-9)))
