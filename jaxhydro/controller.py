"""The controller interface and the linear-design pieces PISMC and IJC share.

A controller is a small pytree with

* `law(x, xd, jd, xi) -> (u, info)`: the control (V) from the state x, the
  desired state xd and motor jerk jd (motor coordinates) and its integral
  state xi;
* `integrand(x, xd) -> xi'`: the rate of its integral state (empty if none);

and `at(t) -> controller`, the controller in force at time t (itself; a gain
schedule, `jaxhydro.schedule.Scheduled`, interpolates its designs), from
which the base class derives the sampled-data pair

* `init(t0, x0, reference) -> state`,
* `step(state, t, x, reference) -> (u, info, state)` (and `step_desired`,
  the same with the reference already evaluated),

advancing xi by the trapezoid rule between samples, and the continuous-time
form the rollout integrates with the plant. A new controller is one subclass.
"""

from __future__ import annotations

import abc
import functools
import operator

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _checks
from .nominal import block_rows


class ControlInfo(eqx.Module):
    """Per-sample diagnostics of a control law.

    Attributes:
        sigma: (N,) the sliding variable (0 for controllers without a surface).
        rho: () the switching gain rho = gamma1 ||Z|| + gamma2 ||Xd|| + gamma3 ||Omega||
            (0 for controllers without one).
    """

    sigma: Float[Array, " n"]
    rho: Float[Array, ""]


class ControllerState(eqx.Module):
    """A controller's state between samples.

    Attributes:
        xi: (k,) the integral state (empty for a controller without one).
        rate: (k,) xi' at the last sample.
        t: () that sample's time, s.
    """

    xi: Float[Array, " k"]
    rate: Float[Array, " k"]
    t: Float[Array, ""]


class AbstractController(eqx.Module):
    """The base class of every controller.

    A subclass has a field `n_g` (N,), the inverse gear ratios that express the
    joint-space reference in motor coordinates, and implements `law` (and `integrand`
    where it has an integral state); `init`, `step` and the continuous-time form follow.
    """

    n_g: eqx.AbstractVar[Float[Array, " n"]]

    @abc.abstractmethod
    def law(self, x, xd, jd, xi) -> tuple[Float[Array, " n"], ControlInfo]:
        """The control law.

        Arguments:
            x: (3N,) plant state (motor coordinates).
            xd: (3N,) desired state.
            jd: (N,) desired motor jerk, rad/s^3.
            xi: (k,) integral state.

        Returns:
            The valve inputs (N,) V, and a `ControlInfo`.
        """

    def integrand(self, x, xd) -> Float[Array, " k"]:
        """The integral state's rate (none by default).

        Arguments:
            x: (3N,) plant state.
            xd: (3N,) desired state.

        Returns:
            (k,) xi'.
        """
        return jnp.zeros(0, dtype=x.dtype)

    def at(self, t) -> AbstractController:
        """The controller in force at a time: itself, unless its gains vary with time.

        Arguments:
            t: time, s.

        Returns:
            A controller of fixed gains.
        """
        return self

    def desired(self, t, reference):
        """The reference in motor coordinates.

        Arguments:
            t: time, s.
            reference: the reference motion.

        Returns:
            Xd (3N,) and thm_d''' (N,) at t.
        """
        return reference.motor_state(t, self.n_g)

    def init(self, t0, x0, reference) -> ControllerState:
        """The controller's state at the first sample.

        Arguments:
            t0: the start time, s.
            x0: (3N,) the plant's initial state.
            reference: the reference motion.

        Returns:
            A `ControllerState` with a zero integral state.
        """
        xd, _ = self.desired(t0, reference)
        rate = self.at(t0).integrand(x0, xd)
        return ControllerState(xi=jnp.zeros_like(rate), rate=rate, t=jnp.asarray(t0, x0.dtype))

    def step(self, state: ControllerState, t, x, reference):
        """One control period: the integral state by the trapezoid rule, then the law.

        Arguments:
            state: the `ControllerState` of the previous sample.
            t: this sample's time, s.
            x: (3N,) the plant state.
            reference: the reference motion.

        Returns:
            The valve inputs (N,) V, a `ControlInfo` and the new `ControllerState`.
        """
        return self.step_desired(state, t, x, *self.desired(t, reference))

    def step_desired(self, state: ControllerState, t, x, xd, jd):
        """`step` with the reference already evaluated (e.g. tabulated in advance).

        Arguments:
            state: the `ControllerState` of the previous sample.
            t: this sample's time, s.
            x: (3N,) the plant state.
            xd: (3N,) the desired state at t.
            jd: (N,) the desired motor jerk at t, rad/s^3.

        Returns:
            The valve inputs (N,) V, a `ControlInfo` and the new `ControllerState`.
        """
        now = self.at(t)
        rate = now.integrand(x, xd)
        xi = state.xi + 0.5 * (t - state.t) * (state.rate + rate)
        u, info = now.law(x, xd, jd, xi)
        return u, info, ControllerState(xi=xi, rate=rate, t=jnp.asarray(t, x.dtype))


# --- linear design on the input rows (docs/model.md 5-6) ----------------------------
def validate_poles(poles, n_joints: int) -> np.ndarray | Float[Array, "n 3"]:
    """Check and broadcast poles: three per joint, real part < 0, complex ones with their conjugate.

    Arguments:
        poles: (N, 3) per joint, or (3,) for every joint, rad/s.
        n_joints: N.

    Returns:
        (N, 3) poles.

    Raises:
        ValueError: a wrong shape, a pole with Re >= 0, or a complex pole without its
            conjugate (value checks on concrete poles only).
    """
    poles_arr = jnp.asarray(poles)
    if poles_arr.shape not in ((3,), (n_joints, 3)):
        raise ValueError(
            f"poles must have shape ({n_joints}, 3) (three per joint) or (3,) (the same three for every joint), "
            f"got shape {poles_arr.shape}"
        )
    if poles_arr.ndim == 1:
        poles_arr = jnp.broadcast_to(poles_arr, (n_joints, 3))
    if _checks.is_concrete(poles_arr):
        p = np.asarray(poles_arr, dtype=complex)
        if not np.all(np.isfinite(p)) or np.any(p.real >= 0):
            raise ValueError(f"poles must have negative real part (Re p < 0 rad/s), got {p.tolist()}")
        for i, row in enumerate(p):
            if not np.allclose(np.sort_complex(row), np.sort_complex(row.conj()), rtol=1e-9, atol=1e-9):
                raise ValueError(f"poles of joint {i} must come with their complex conjugates, got {row.tolist()}")
    return poles_arr


def characteristic_rows(poles: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
    """Per joint, minus the coefficients (c0, c1, c2) of prod_k (s - p_k) = s^3 + c2 s^2 + c1 s + c0.

    That is the input row of the companion matrix with eigenvalues `poles`.
    Differentiable in real poles.

    Arguments:
        poles: (N, 3) rad/s.

    Returns:
        (N, 3) rows (real).
    """
    p1, p2, p3 = poles[:, 0], poles[:, 1], poles[:, 2]
    c2 = -(p1 + p2 + p3)
    c1 = p1 * p2 + p1 * p3 + p2 * p3
    c0 = -p1 * p2 * p3
    rows = -jnp.stack([c0, c1, c2], axis=-1)
    return jnp.real(rows) if jnp.iscomplexobj(rows) else rows


def place_poles(a_r, b_r, poles) -> Float[Array, "n 3n"]:
    """The state feedback K = B_r^-1 (A_des_r - A_r): A + B K has exactly the poles (docs/model.md 5).

    Differentiable in the poles.

    Arguments:
        a_r: (N, 3N) input rows of A.
        b_r: (N, N) input rows of B.
        poles: (N, 3) rad/s.

    Returns:
        (N, 3N) K.
    """
    a_des = block_rows(characteristic_rows(poles).astype(a_r.dtype))
    return jnp.linalg.solve(b_r, a_des - a_r)


@jax.custom_jvp
def matvec(m: Float[Array, "k n"], v: Float[Array, " n"]) -> Float[Array, " k"]:
    """m @ v written out as k sums of n products.

    For the controllers' small matrices (N x 3N): elementwise work that XLA fuses with
    its neighbours (under vmap, (B,) arrays) rather than a matrix-product call per
    product and control period.

    Arguments:
        m: (k, n) matrix.
        v: (n,) vector.

    Returns:
        (k,) m @ v.
    """
    k, n = m.shape
    rows, vs = [[m[i, j] for j in range(n)] for i in range(k)], [v[j] for j in range(n)]
    return jnp.stack([functools.reduce(operator.add, (a * b for a, b in zip(row, vs))) for row in rows])


@matvec.defjvp
def _matvec_jvp(primals, tangents):
    """Under differentiation, m @ v as broadcast products of m's rows and the whole v:
    jax's scan hoists a loop-invariant slice out of the loop as a buffer (and XLA kernel)
    of its own, so the k n scalars m[i, j] of the elementwise form would each be one;
    here k rows are, and the tangent keeps m and v whole (under vmap, with the tangents
    batched, `rollout.fast._batched_tangents`, each sample's cotangent of a shared m is one
    (k, n) accumulation per step, summed over the batch after the loop). The forward pass
    keeps the elementwise form, which runs faster there."""
    (m, v), (dm, dv) = primals, tangents
    # one row at a time, stacked like the elementwise form (vmap places the batch alike)
    primal = jnp.stack([jnp.sum(m[i] * v, axis=-1) for i in range(m.shape[0])])
    return primal, jnp.sum(dm * v + m * dv, axis=-1)


def feedforward(b_inv, a_r, xd, jd) -> Float[Array, " n"]:
    """The feedforward Omega = B_r^-1 (thm_d''' - A_r Xd), the exact solution of (29).

    Arguments:
        b_inv: (N, N) B_r^-1.
        a_r: (N, 3N) input rows of A.
        xd: (3N,) desired state.
        jd: (N,) desired motor jerk, rad/s^3.

    Returns:
        (N,) Omega, V.
    """
    return matvec(b_inv, jd - matvec(a_r, xd))
