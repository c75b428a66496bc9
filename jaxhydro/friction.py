"""Friction torque on the motor shafts: Coulomb, viscous and Stribeck (docs/model.md 9).

The motor equation of docs/model.md 2 gains a friction torque F(thm'):

    Jm thm'' + Bm thm' + G thm + G Gn thm^3 + n_g T + F(thm') = Dm P_L,

so the load pressure recovered from the state gains F / Dm, and the third-order form (4)
(the motor equation differentiated once, P_L' substituted) gains

    Jm thm''' += -(4 beta_e / Vt) Kt F(thm') - F'(thm') thm''.

The sign of the speed is smoothed by tanh(thm' / speed_scale), so F is differentiable
everywhere (the rollout differentiates through it and RK4 integrates it); below
`speed_scale` the Coulomb torque fades linearly to zero, which is the price of smoothness.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _checks
from .utils import as_float


class Friction(eqx.Module):
    """Coulomb + viscous + Stribeck friction on each motor shaft, smoothed at zero speed:

        F(v) = (coulomb + stribeck exp(-(v / stribeck_speed)^2)) tanh(v / speed_scale) + viscous v.

    Every field a scalar (every joint) or an (N,) array (one per joint).

    Attributes:
        coulomb: the Coulomb torque, N m (>= 0).
        viscous: viscous friction beyond the actuators' Bm, N m s/rad (>= 0).
        stribeck: the breakaway torque's excess over the Coulomb torque, N m (>= 0).
        stribeck_speed: the speed over which the Stribeck excess decays, rad/s (> 0).
        speed_scale: the speed below which the sign of the speed is smoothed, rad/s (> 0;
            small against the motion's speeds, and resolved by the step: the friction's
            rate F'(v) thm'' grows like coulomb / speed_scale).

    Raises:
        ValueError: a value outside its range (checked on concrete values).
    """

    coulomb: Float[Array, "*n"] = eqx.field(converter=as_float, default=0.0)
    viscous: Float[Array, "*n"] = eqx.field(converter=as_float, default=0.0)
    stribeck: Float[Array, "*n"] = eqx.field(converter=as_float, default=0.0)
    stribeck_speed: Float[Array, "*n"] = eqx.field(converter=as_float, default=0.1)
    speed_scale: Float[Array, "*n"] = eqx.field(converter=as_float, default=0.01)

    def __check_init__(self):
        for name in ("coulomb", "viscous", "stribeck"):
            unit = "N m s/rad" if name == "viscous" else "N m"
            _checks.check_nonnegative(name, getattr(self, name), unit)
        _checks.check_positive("stribeck_speed", self.stribeck_speed, "rad/s")
        _checks.check_positive("speed_scale", self.speed_scale, "rad/s")

    def torque(self, speed):
        """F(thm'), N m.

        Arguments:
            speed: motor speeds thm', rad/s ((N,), or one joint's scalar with `joint`).

        Returns:
            The friction torques, shaped like speed.
        """
        level = self.coulomb + self.stribeck * jnp.exp(-((speed / self.stribeck_speed) ** 2))
        return level * jnp.tanh(speed / self.speed_scale) + self.viscous * speed

    def torque_and_rate(self, speed, accel):
        """F(thm') and its rate F'(thm') thm''.

        Arguments:
            speed: motor speeds thm', rad/s.
            accel: motor accelerations thm'', rad/s^2.

        Returns:
            F (N m) and dF/dt (N m/s), shaped like speed.
        """
        return jax.jvp(self.torque, (speed,), (accel,))

    def joint(self, i: int) -> Friction:
        """The friction of joint i alone (each parameter's entry i; a shared one as it is).

        Arguments:
            i: the joint.

        Returns:
            A `Friction` of scalars.
        """
        pick = lambda a: a if jnp.ndim(a) == 0 else a[..., i]
        return Friction(**{f: pick(getattr(self, f)) for f in FRICTION_SYMBOLS})


FRICTION_SYMBOLS = ("coulomb", "viscous", "stribeck", "stribeck_speed", "speed_scale")
