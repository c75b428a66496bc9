"""Reference motions: the interface every motion implements, and the paper's cycloid.

A reference gives, at each time, the desired joint angles and their first three
derivatives. PISMC needs all four (its surface is in the error's second derivative and
its equivalent control in the jerk, docs/model.md 5), so a motion must be continuous up
to q'' and have a bounded, piecewise continuous q''' (a jump in q''' is fine: the
cycloid's jerk jumps at its start and end). `jaxhydro.WaypointReference` and
`jaxhydro.SampledReference` (`jaxhydro.splines`) are such motions through waypoints and
through logged samples.

The cycloidal point-to-point motion of docs/model.md 7, eqs. (41)-(42):

    q_d(t) = q(0) + Delta / (2 pi) [2 pi t / tau - sin(2 pi t / tau)],  0 <= t < tau,
    q_d(t) = q(tau) afterwards,  Delta = q(tau) - q(0).

Derivatives up to the third are closed form. The jerk jumps at t = 0 and
t = tau; at t = tau a sample takes the right-hand limit (0).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _checks


def _as_float(x):
    return jnp.asarray(x, dtype=float)


class AbstractReference(eqx.Module):
    """A reference motion of N joints: what `simulate`, the controllers and the studies track.

    A subclass implements `__call__(t) -> (q, q', q'', q''')` (each (N,): rad, rad/s,
    rad/s^2, rad/s^3, for a scalar time t in s, traceable: the rollout calls it inside
    `jax.jit` and `jax.grad`) and `n_joints`; it may override `breakpoints` (the times
    where q''' jumps, so that adaptive solvers step onto them) and `midpoint` (the
    controllers' default nominal configuration). q, q' and q'' must be continuous and q'''
    bounded: PISMC's equivalent control uses the jerk. `motor_state` follows.
    """

    @abc.abstractmethod
    def __call__(self, t):
        """q, q', q'' and q''' at time t (s), each (N,): rad, rad/s, rad/s^2, rad/s^3."""

    @property
    @abc.abstractmethod
    def n_joints(self) -> int:
        """N, the number of joints."""

    @property
    def breakpoints(self):
        """Times where the jerk jumps (s); none by default."""
        return jnp.zeros((0,))

    @property
    def midpoint(self) -> Float[Array, " n"]:
        """The default nominal configuration q_bar (docs/model.md 4): the middle of the first
        q (`start_time`) and the last (`end_time`)."""
        return 0.5 * (self(self.start_time)[0] + self(self.end_time)[0])

    @property
    def start_time(self):
        """When the motion starts (s); 0 by default."""
        return 0.0

    @property
    def end_time(self):
        """When the motion ends (s): from then on q holds still (by default the last
        breakpoint; a subclass without breakpoints should say)."""
        return jnp.max(self.breakpoints, initial=0.0)

    def time_scaled(self, factor: float) -> AbstractReference:
        """The same motion in `factor` times its time (q_new(t) = q(t / factor)): a study's
        "faster" condition. A subclass that cannot be rescaled leaves this out.

        Arguments:
            factor: > 0; below 1 is faster.

        Returns:
            The rescaled reference.
        """
        raise NotImplementedError(f"{type(self).__name__} cannot be rescaled in time")

    @eqx.filter_jit
    def motor_state(self, t, n_g):
        """The desired state in motor coordinates thm = q / n_g.

        Arguments:
            t: time, s.
            n_g: (N,) inverse gear ratios.

        Returns:
            Xd (3N,) and thm_d''' (N,) rad/s^3 at t.
        """
        q, qd, qdd, qddd = self(t)
        xd = jnp.stack([q, qd, qdd], axis=-1) / n_g[:, None]
        return xd.reshape(-1), qddd / n_g


class CycloidalReference(AbstractReference):
    """The cycloidal point-to-point motion (41)-(42) from q_start to q_goal in `duration`.

    Attributes:
        q_start: (N,) joint angles at t = 0, rad.
        q_goal: (N,) joint angles from t = duration on, rad.
        duration: tau, s (> 0).
    """

    q_start: Float[Array, " n"] = eqx.field(converter=_as_float)
    q_goal: Float[Array, " n"] = eqx.field(converter=_as_float)
    duration: Float[Array, ""] = eqx.field(converter=_as_float)

    def __check_init__(self):
        if self.q_start.ndim != 1:
            raise ValueError(f"q_start must be a 1-D array of joint angles, got shape {self.q_start.shape}")
        _checks.check_shape("q_goal", self.q_goal, self.q_start.shape)
        _checks.check_finite("q_start", self.q_start)
        _checks.check_finite("q_goal", self.q_goal)
        _checks.check_positive("duration", self.duration, "s")

    @property
    def n_joints(self) -> int:
        """N, the number of joints."""
        return self.q_start.shape[0]

    @classmethod
    def within_limits(cls, arm, fraction: float = 0.4, duration: float = 3.0) -> CycloidalReference:
        """The cycloid across the middle `fraction` of each joint's range (`arm.joint_limits`;
        a joint without limits, or an arm without them, takes [-pi, pi]; a one-sided limit
        takes the range of 2 pi from it).

        Arguments:
            arm: the `Arm`.
            fraction: the share of each range the motion covers, in (0, 1].
            duration: tau, s.

        Returns:
            The `CycloidalReference` from mid - fraction/2 x range to mid + fraction/2 x range.
        """
        import numpy as np

        _checks.check_range("fraction", fraction, lo=0.0, lo_open=True, hi=1.0)
        limits = np.asarray(arm.joint_limits or [(-np.inf, np.inf)] * arm.n_joints, dtype=float)
        lo, hi = limits.T
        lo, hi = np.where(np.isfinite(lo), lo, np.where(np.isfinite(hi), hi - 2 * np.pi, -np.pi)), \
            np.where(np.isfinite(hi), hi, np.where(np.isfinite(lo), lo + 2 * np.pi, np.pi))
        limits = np.stack([lo, hi], axis=1)  # a missing side: 2 pi from the other, or +-pi
        mid, span = limits.mean(axis=1), limits[:, 1] - limits[:, 0]
        return cls(mid - 0.5 * fraction * span, mid + 0.5 * fraction * span, duration)

    @property
    def breakpoints(self):
        """Times where the jerk jumps (s): adaptive solvers should step onto them."""
        return jnp.stack([jnp.zeros_like(self.duration), self.duration])

    @property
    def midpoint(self) -> Float[Array, " n"]:
        """(q(0) + q(tau)) / 2, the default nominal configuration q_bar (docs/model.md 4)."""
        return 0.5 * (self.q_start + self.q_goal)

    @property
    def end_time(self):
        """tau, s."""
        return self.duration

    def time_scaled(self, factor: float) -> CycloidalReference:
        """The same cycloid in `factor` times its duration."""
        return CycloidalReference(self.q_start, self.q_goal, factor * self.duration)

    # Both evaluations are jitted: called eagerly (a design, the initial state, a study's
    # times), each of their operations would otherwise compile a program of its own for
    # each shape of t; under a trace the jitted call is inlined.
    @eqx.filter_jit
    def __call__(self, t):
        """The reference and its derivatives at a time.

        Arguments:
            t: time, s.

        Returns:
            q, q', q'' and q''' at t, each (N,): rad, rad/s, rad/s^2, rad/s^3.
        """
        tau = self.duration
        delta = self.q_goal - self.q_start
        moving = (t >= 0) & (t < tau)
        s = 2 * jnp.pi * jnp.clip(t, 0.0, tau) / tau
        q = self.q_start + delta / (2 * jnp.pi) * (s - jnp.sin(s))
        q = jnp.where(t >= tau, self.q_goal, q)
        qd = jnp.where(moving, delta / tau * (1 - jnp.cos(s)), 0.0)
        qdd = jnp.where(moving, delta * 2 * jnp.pi / tau**2 * jnp.sin(s), 0.0)
        qddd = jnp.where(moving, delta * (2 * jnp.pi) ** 2 / tau**3 * jnp.cos(s), 0.0)
        return q, qd, qdd, qddd
