"""Proportional-Integral Sliding Mode Control: docs/model.md 5, eqs. (30)-(37).

    Z = X - Xd,  sigma = C Z - eta,  eta' = C (A_bar + B_bar K) Z,  eta(0) = 0,
    U = -(C B_bar)^-1 (g1 ||Z|| + g2 ||Xd|| + g3 ||Omega||) s(sigma) + Omega   (37)

with K placing the poles of A_bar + B_bar K, Omega solving (29) exactly and
s(sigma) a switching function (`jaxhydro.switching`). In the sampled loop eta
is advanced by the trapezoid rule between samples; in the continuous mode it
is integrated with the plant.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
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
from .nominal import chain, nominal_input_rows
from .switching import AbstractSwitching, make_switching, safe_norm

DEFAULT_POLES = (-80.0, -100.0, -120.0)  # rad/s, every joint (docs/model.md 5)
DEFAULT_GAMMAS = (1e3, 1e5, 1e5)
DEFAULT_DELTA = 2e4


class PISMC(AbstractController):
    """A designed PISMC (docs/model.md 5). Build it with `PISMC.design`; every field is a leaf.

    The matrices B_bar_r^-1, (C B_bar)^-1 and C (A_bar + B_bar K) are derived at design
    time, so no matrix is inverted per control period: build a new controller with
    `design` rather than editing fields in place.

    Attributes:
        n_g: (N,) inverse gear ratios.
        a_bar_r: (N, 3N) nominal input rows of A_bar.
        b_bar_r: (N, N) nominal input rows of B_bar.
        c: (N, 3N) the sliding surface C.
        k: (N, 3N) the state feedback K.
        gammas: (3,) the switching gains of (37).
        switching: the switching function s(sigma).
        b_bar_inv: (N, N) B_bar_r^-1.
        cb_inv: (N, N) (C B_bar)^-1.
        integral_gain: (N, 3N) C (A_bar + B_bar K).
    """

    n_g: Float[Array, " n"]
    a_bar_r: Float[Array, "n 3n"]
    b_bar_r: Float[Array, "n n"]
    c: Float[Array, "n 3n"]
    k: Float[Array, "n 3n"]
    gammas: Float[Array, " 3"]
    switching: AbstractSwitching
    b_bar_inv: Float[Array, "n n"]
    cb_inv: Float[Array, "n n"]
    integral_gain: Float[Array, "n 3n"]

    @classmethod
    def design(
        cls,
        plant,
        reference,
        poles=DEFAULT_POLES,
        gammas=DEFAULT_GAMMAS,
        delta=DEFAULT_DELTA,
        switching="boundary",
        q_bar=None,
        payload_bar=0.0,
        c3=None,
        leakage_damping=False,
    ) -> PISMC:
        """Design a PISMC on the nominal model (docs/model.md 4-5).

        Differentiable in the poles, gammas, delta and c3 (as `jaxhydro tune` uses it).

        Arguments:
            plant: the nominal `Plant`.
            reference: the reference motion (its midpoint is the default q_bar).
            poles: (N, 3) or (3,) closed-loop poles of A_bar + B_bar K, rad/s, Re < 0.
            gammas: the three positive switching gains of (37).
            delta: the boundary-layer width, in units of sigma (> 0).
            switching: 'boundary' (default), 'unit', 'tanh' or an `AbstractSwitching`.
            q_bar: (N,) the nominal configuration, rad (default: the reference's midpoint).
            payload_bar: the nominal payload, kg.
            c3: (N,) surface weights (default sqrt(B_bar_11 / B_bar_ii)).
            leakage_damping: keep the leakage damping in the nominal model
                (`jaxhydro.nominal.nominal_input_rows`).

        Returns:
            The `PISMC`.

        Raises:
            ValueError: poles, gammas, delta or q_bar out of range or of the wrong shape,
                a reference with another number of joints, or a singular C B_bar.
        """
        n = plant.n_joints
        if reference.n_joints != n:
            raise ValueError(f"reference has {reference.n_joints} joints, the plant {n}")
        poles = validate_poles(poles, n)
        gammas = jnp.asarray(gammas, dtype=float)
        _checks.check_shape("gammas", gammas, (3,))
        _checks.check_positive("gammas", gammas)
        _checks.check_positive("delta", delta)
        q_bar = reference.midpoint if q_bar is None else jnp.asarray(q_bar, dtype=float)
        _checks.check_shape("q_bar", q_bar, (n,))
        _checks.check_nonnegative("payload_bar", payload_bar, "kg")
        if c3 is not None:
            c3 = jnp.broadcast_to(jnp.asarray(c3, dtype=float), (n,))
        fields = _design(plant, q_bar, jnp.asarray(payload_bar, dtype=float), poles, c3, leakage_damping)
        cb = fields["c"][:, 2::3] @ fields["b_bar_r"]
        if _checks.is_concrete(cb):
            cond = np.linalg.cond(np.asarray(cb))
            if not np.isfinite(cond) or cond > 1e12:
                raise ValueError(f"C B_bar must be nonsingular, its condition number is {cond:.3g}")
        return cls(n_g=plant.n_g, gammas=gammas, switching=make_switching(switching, delta), **fields)

    # --- derived matrices (cheap; XLA hoists them out of the loop) -------------
    @property
    def nominal(self):
        """The full nominal model: A_bar (3N, 3N) and B_bar (3N, N)."""
        return chain(self.a_bar_r, self.b_bar_r)

    @property
    def cb(self) -> Float[Array, "n n"]:
        """(N, N) C B_bar."""
        return self.c[:, 2::3] @ self.b_bar_r

    def omega(self, xd, jd):
        """The feedforward Omega of (29).

        Arguments:
            xd: (3N,) desired state.
            jd: (N,) desired motor jerk, rad/s^3.

        Returns:
            (N,) V.
        """
        return feedforward(self.b_bar_inv, self.a_bar_r, xd, jd)

    def integrand(self, x, xd):
        """eta' = C (A_bar + B_bar K) Z (32).

        Arguments:
            x: (3N,) plant state.
            xd: (3N,) desired state.

        Returns:
            (N,) eta'.
        """
        return matvec(self.integral_gain, x - xd)

    def sigma(self, x, xd, eta):
        """The sliding variable sigma = C Z - eta (30).

        Arguments:
            x: (3N,) plant state.
            xd: (3N,) desired state.
            eta: (N,) integral state.

        Returns:
            (N,) sigma.
        """
        return matvec(self.c, x - xd) - eta

    def law(self, x, xd, jd, xi):
        """The control law (37).

        Arguments:
            x: (3N,) plant state.
            xd: (3N,) desired state.
            jd: (N,) desired motor jerk, rad/s^3.
            xi: (N,) the integral state eta.

        Returns:
            The valve inputs (N,) V and a `ControlInfo` (sigma, rho).
        """
        z = x - xd
        omega = self.omega(xd, jd)
        sigma = matvec(self.c, z) - xi
        g1, g2, g3 = self.gammas
        rho = g1 * safe_norm(z) + g2 * safe_norm(xd) + g3 * safe_norm(omega)
        u = omega - matvec(self.cb_inv, rho * self.switching(sigma))
        return u, ControlInfo(sigma=sigma, rho=rho)

    def sigma_rate(self, x, xdot, xd, xd_dot):
        """sigma' = C (X' - Xd') - C (A_bar + B_bar K) Z, for the hitting condition (34).

        Arguments:
            x: (3N,) plant state.
            xdot: (3N,) its rate.
            xd: (3N,) desired state.
            xd_dot: (3N,) its rate.

        Returns:
            (N,) sigma'.
        """
        return self.c @ (xdot - xd_dot) - self.integral_gain @ (x - xd)


@eqx.filter_jit  # one compiled design per plant structure (eager, it costs seconds of dispatch)
def _design(plant, q_bar, payload_bar, poles, c3, leakage_damping: bool) -> dict:
    """The matrices of a PISMC design (docs/model.md 5); c3 None: sqrt(B_bar_11 / B_bar_ii)."""
    n = plant.n_joints
    a_r, b_r = nominal_input_rows(plant, q_bar, payload_bar, leakage_damping=leakage_damping)
    if c3 is None:
        d = jnp.diag(b_r)
        c3 = jnp.sqrt(d[0] / d)
    c = jnp.zeros((n, 3 * n), a_r.dtype).at[jnp.arange(n), 3 * jnp.arange(n) + 2].set(c3)
    k = place_poles(a_r, b_r, poles)
    a, b = chain(a_r, b_r)
    return dict(
        a_bar_r=a_r, b_bar_r=b_r, c=c, k=k, b_bar_inv=jnp.linalg.inv(b_r),
        cb_inv=jnp.linalg.inv(c[:, 2::3] @ b_r), integral_gain=c @ (a + b @ k),
    )  # fmt: skip
