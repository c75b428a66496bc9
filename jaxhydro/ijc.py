"""Independent Joint linear Controller: docs/model.md 6, eqs. (43)-(44).

Each joint is a SISO servo on its own actuator with the constant reflected
inertia J_i = Jm + n_g^2 M_ii(q_bar, 0); coupling, gravity and Coriolis are
ignored:  U_i = K_i Z_i + Omega_i, with K_i by pole placement on (a_i, b_i)
and Omega_i from thm_d''' = a_i . Xd_i + b_i Omega_i.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _checks
from .controller import (
    AbstractController,
    ControlInfo,
    feedforward,
    matvec,
    place_poles,
    validate_poles,
)
from .nominal import nominal_input_rows

DEFAULT_POLES = (-70.0, -87.5, -105.0)  # rad/s, every joint (docs/model.md 6)


class IJC(AbstractController):
    """A designed independent joint controller (docs/model.md 6). Build it with `IJC.design`.

    Attributes:
        n_g: (N,) inverse gear ratios.
        a_r: (N, 3N) the decoupled nominal input rows.
        b_r: (N, N) diagonal: each joint's input gain.
        k: (N, 3N) block-diagonal state feedback.
    """

    n_g: Float[Array, " n"]
    a_r: Float[Array, "n 3n"]
    b_r: Float[Array, "n n"]
    k: Float[Array, "n 3n"]

    @classmethod
    def design(
        cls, plant, reference, poles=DEFAULT_POLES, q_bar=None, payload_bar=0.0, leakage_damping=False
    ) -> IJC:
        """Design each joint's servo on its own actuator and reflected inertia.

        Arguments:
            plant: the nominal `Plant`.
            reference: the reference motion (its midpoint is the default q_bar).
            poles: (N, 3) or (3,) closed-loop poles per joint, rad/s, Re < 0.
            q_bar: (N,) the nominal configuration, rad (default: the reference's midpoint).
            payload_bar: the nominal payload, kg.
            leakage_damping: as in `PISMC.design`.

        Returns:
            The `IJC`.

        Raises:
            ValueError: poles or q_bar out of range or of the wrong shape, or a reference
                with another number of joints.
        """
        n = plant.n_joints
        if reference.n_joints != n:
            raise ValueError(f"reference has {reference.n_joints} joints, the plant {n}")
        poles = validate_poles(poles, n)
        q_bar = reference.midpoint if q_bar is None else jnp.asarray(q_bar, dtype=float)
        _checks.check_shape("q_bar", q_bar, (n,))
        _checks.check_nonnegative("payload_bar", payload_bar, "kg")
        a_r, b_r, k = _design(plant, q_bar, jnp.asarray(payload_bar, dtype=float), poles, leakage_damping)
        return cls(n_g=plant.n_g, a_r=a_r, b_r=b_r, k=k)

    def law(self, x, xd, jd, xi):
        """The control law U_i = K_i Z_i + Omega_i (43)-(44).

        Arguments:
            x: (3N,) plant state.
            xd: (3N,) desired state.
            jd: (N,) desired motor jerk, rad/s^3.
            xi: unused (no integral state).

        Returns:
            The valve inputs (N,) V and a `ControlInfo` of zeros.
        """
        omega = feedforward(jnp.diag(1.0 / jnp.diag(self.b_r)), self.a_r, xd, jd)
        u = matvec(self.k, x - xd) + omega
        return u, ControlInfo(sigma=jnp.zeros_like(omega), rho=jnp.zeros((), dtype=x.dtype))


@eqx.filter_jit  # one compiled design per plant structure (eager, it costs a second of dispatch)
def _design(plant, q_bar, payload_bar, poles, leakage_damping: bool):
    a_r, b_r = nominal_input_rows(plant, q_bar, payload_bar, decoupled=True, leakage_damping=leakage_damping)
    return a_r, b_r, place_poles(a_r, b_r, poles)
