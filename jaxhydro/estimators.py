"""State estimators: the motor state X from the sensors' measurements (issue 44).

The controllers act on X = [thm_i, thm_i', thm_i''] per joint (3N,), motor rad, rad/s,
rad/s^2; a rig measures the joint angles q = n_g thm (and the load pressures P_L,
`jaxhydro.sensors`). An estimator is a small pytree with the sampled-data pair

* `init(x0, measurement, dt, n_g) -> state`: its state before the first sample, from the
  initial estimate x0 (3N,) (the rollout passes the true initial state, the reference's
  Xd(0));
* `step(state, measurement, dt, n_g) -> (x_hat, state)`: the estimate x_hat (3N,) at this
  sample and the state for the next, called once per control period at every sample
  k = 0, 1, 2, ..., k = 0 included, right after `init`.

`dt` is the control period (s; a Python float or a 0-d array) and `n_g` (N,) the inverse
gear ratios. States are pytrees of arrays and every tunable parameter is an array leaf, so
`jax.lax.scan` carries an estimator's state, `jax.vmap` batches it and `jax.grad`
differentiates through it. With an exact measurement (q = n_g thm), the first estimate of
every estimator here is x0 itself. A new estimator is one subclass.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _checks
from .plant import Plant
from .sensors import Measurement
from .utils import as_float

# Levant (2003)'s lambda_2, lambda_1, lambda_0: the recursive second-order differentiator's
# gains on the corrections of z0, z1 and z2 ("lambda_0 = 1.1, lambda_1 = 1.5, lambda_2 = 2,
# lambda_3 = 3, lambda_4 = 5, lambda_5 = 8 suffice for n <= 5").
LEVANT_GAINS = (2.0, 1.5, 1.1)


def _per_joint(name: str, value) -> None:
    """A parameter must be a scalar (every joint) or an (N,) array (one per joint)."""
    if np.ndim(value) > 1:
        raise ValueError(
            f"{name} must be a scalar or an (N,) array (one per joint), got shape {np.shape(value)}"
        )


def _motor_angle(measurement: Measurement, n_g) -> Float[Array, " n"]:
    """The measured motor angles thm = q_meas / n_g, rad."""
    _checks.check_shape("measurement.q", measurement.q, np.shape(n_g))
    return measurement.q / n_g


def _like(param, x):
    """A parameter in the dtype of the signal x (a float32 loop stays float32)."""
    return jnp.asarray(param, dtype=x.dtype)


def _split(x, n_joints: int):
    """(3N,) joint-by-joint state -> thm, thm', thm'' (each (N,))."""
    _checks.check_shape("x0", x, (3 * n_joints,))
    xs = x.reshape(n_joints, 3)
    return xs[:, 0], xs[:, 1], xs[:, 2]


def _join(thm, thm_d, thm_dd) -> Float[Array, " 3n"]:
    """thm, thm', thm'' (each (N,)) -> the (3N,) joint-by-joint state."""
    return jnp.stack([thm, thm_d, thm_dd], axis=-1).reshape(-1)


def lowpass_alpha(cutoff, dt):
    """The coefficient alpha = 1 - exp(-2 pi f_c dt) of a discrete first-order low-pass
    y_k = y_(k-1) + alpha (u_k - y_(k-1)): the exact discretisation of 1 / (1 + s / (2 pi f_c))
    for an input held over each period (alpha = 1 for f_c = inf: no filter).

    Arguments:
        cutoff: f_c, Hz.
        dt: the sample period, s.

    Returns:
        alpha, the shape of `cutoff`.
    """
    return -jnp.expm1(-2 * jnp.pi * cutoff * dt)


class AbstractEstimator(eqx.Module):
    """The base class of a state estimator: a subclass implements `init` and `step`."""

    @abc.abstractmethod
    def init(self, x0, measurement: Measurement, dt, n_g):
        """The estimator's state before the first sample.

        Arguments:
            x0: (3N,) initial state estimate (motor rad, rad/s, rad/s^2).
            measurement: the `Measurement` at the first sample.
            dt: the control period, s.
            n_g: (N,) inverse gear ratios.

        Returns:
            The state, a pytree of arrays.
        """

    @abc.abstractmethod
    def step(self, state, measurement: Measurement, dt, n_g):
        """One control period.

        Arguments:
            state: the state returned by `init` or by the previous `step`.
            measurement: this sample's `Measurement`.
            dt: the control period, s.
            n_g: (N,) inverse gear ratios.

        Returns:
            x_hat (3N,), the estimate of the motor state at this sample, and the new state.
        """


class ExactState(AbstractEstimator):
    """The ideal loop's estimator: x_hat is the true state `measurement.x`.

    The only estimator that reads `Measurement.x`; its state is the empty tuple.
    """

    def init(self, x0, measurement: Measurement, dt, n_g):
        return ()

    def step(self, state, measurement: Measurement, dt, n_g):
        return measurement.x, state


class FilterState(eqx.Module):
    """`FilteredDifference`'s state: its signals at the previous sample.

    Attributes:
        thm: (N,) the measured motor angles, rad.
        vel: (N,) the filtered velocity thm', rad/s.
        acc: (N,) the filtered acceleration thm'', rad/s^2.
    """

    thm: Float[Array, " n"]
    vel: Float[Array, " n"]
    acc: Float[Array, " n"]


class FilteredDifference(AbstractEstimator):
    """Backward differences through discrete first-order low-pass filters.

    Per joint, with thm_k = q_meas,k / n_g and the filter coefficient
    alpha = 1 - exp(-2 pi f_c dt) (the exact discretisation of the continuous filter
    1 / (1 + s / (2 pi f_c)) for an input held over each period)::

        thm'_k  = thm'_k-1  + alpha ((thm_k - thm_k-1) / dt - thm'_k-1)
        thm''_k = thm''_k-1 + alpha ((thm'_k - thm'_k-1) / dt - thm''_k-1)

    and x_hat = [thm_k, thm'_k, thm''_k] (the angle itself unfiltered). The filter is
    stable for any f_c > 0 and dt > 0 (0 < alpha < 1).

    Lag: each backward difference delays by dt/2 and each filter, at low frequency, by
    dt (1 - alpha) / alpha = dt / (exp(2 pi f_c dt) - 1) (about 1 / (2 pi f_c) - dt/2), so
    thm' lags by T = dt/2 + dt (1 - alpha) / alpha, about 1 / (2 pi f_c), and thm'' by
    2 T: the errors are about T |thm''| and 2 T |thm'''| on a smooth motion (exact in
    steady state: thm'' of a constant acceleration; thm' of a constant velocity). On a
    sinusoid of angular frequency w the estimates are its exact discrete frequency
    response, amplitude |H(e^(i w dt))| and phase arg H.

    The state before the first sample is chosen so that, with an exact measurement, the
    first estimate is x0 (the filters start in the state a motion of constant
    acceleration x0 would have left them in after the last period).

    Attributes:
        cutoff: f_c, the filters' cutoff frequency, Hz (> 0; a scalar or (N,) per joint).

    Raises:
        ValueError: a cutoff <= 0 or not finite, or an array of more than one dimension.
    """

    cutoff: Float[Array, "*n"] = eqx.field(converter=as_float)

    def __check_init__(self):
        _per_joint("cutoff", self.cutoff)
        _checks.check_positive("cutoff", self.cutoff, "Hz")

    def alpha(self, dt) -> Float[Array, "*n"]:
        """The filters' coefficient alpha = 1 - exp(-2 pi f_c dt), in (0, 1).

        Arguments:
            dt: the control period, s.

        Returns:
            alpha, the shape of `cutoff`.
        """
        return lowpass_alpha(self.cutoff, dt)

    def lag(self, dt) -> Float[Array, "*n"]:
        """T, the low-frequency delay of the velocity estimate (that of thm'' is 2 T), s.

        Arguments:
            dt: the control period, s.

        Returns:
            T = dt/2 + dt (1 - alpha) / alpha, the shape of `cutoff`.
        """
        alpha = self.alpha(dt)
        return dt / 2 + dt * (1 - alpha) / alpha

    def init(self, x0, measurement: Measurement, dt, n_g) -> FilterState:
        thm0, vel0, acc0 = _split(jnp.asarray(x0), np.shape(n_g)[0])
        alpha = _like(self.alpha(dt), thm0)
        vel_prev = vel0 - dt * acc0
        # the backward difference that takes the filtered velocity from vel_prev to vel0
        diff0 = vel_prev + dt * acc0 / alpha
        thm_prev = _motor_angle(measurement, n_g) - dt * diff0
        return FilterState(thm=thm_prev, vel=vel_prev, acc=jnp.broadcast_to(acc0, thm_prev.shape))

    def step(self, state: FilterState, measurement: Measurement, dt, n_g):
        thm = _motor_angle(measurement, n_g)
        alpha = _like(self.alpha(dt), thm)
        vel = state.vel + alpha * ((thm - state.thm) / dt - state.vel)
        acc = state.acc + alpha * ((vel - state.vel) / dt - state.acc)
        return _join(thm, vel, acc), FilterState(thm=thm, vel=vel, acc=acc)


def signed_power(e, p, eps=0.0):
    """|e|^p sign(e), optionally regularised: e (e^2 + eps^2)^((p - 1) / 2).

    With eps = 0 it is exact; its gradient p |e|^(p-1) is then unbounded near e = 0 for
    p < 1 and taken as 0 at e = 0 exactly (no NaN). With eps > 0 it is smooth: a linear
    gain eps^(p-1) for |e| << eps, the exact power for |e| >> eps.

    Arguments:
        e: array.
        p: the exponent (a Python number), in [0, 1] (0: the sign function).
        eps: the regularisation width, >= 0, units of e.

    Returns:
        The signed power, shaped like e.
    """
    s = e * e + eps * eps
    nz = s > 0
    s = jnp.where(nz, s, 1.0)
    if p == 0:  # sign(e) itself where eps = 0: its gradient is exactly 0
        return jnp.where(eps > 0, e / jnp.sqrt(s), jnp.sign(e))
    return jnp.where(nz, e * s ** ((p - 1) / 2), 0.0)


class LevantState(eqx.Module):
    """`LevantDifferentiator`'s state.

    Attributes:
        z: (N, 3) the estimates of thm, thm', thm'' (rad, rad/s, rad/s^2) at the next sample.
    """

    z: Float[Array, "n 3"]


class LevantDifferentiator(AbstractEstimator):
    """Levant's robust exact differentiator of order 2, on each motor angle thm = q_meas / n_g.

    Continuous form (A. Levant, "Higher-order sliding modes, differentiation and
    output-feedback control", Int. J. Control 76(9/10), 924-941, 2003), with f = thm
    measured and L >= |thm'''| (the Lipschitz constant of thm'')::

        z0' = v0,  v0 = -lambda_2 L^(1/3) |z0 - f|^(2/3) sign(z0 - f) + z1
        z1' = v1,  v1 = -lambda_1 L^(1/2) |z1 - v0|^(1/2) sign(z1 - v0) + z2
        z2' = -lambda_0 L sign(z2 - v1)

    with the paper's lambda_2, lambda_1, lambda_0 = 2, 1.5, 1.1 (`LEVANT_GAINS`; "lambda_0 =
    1.1, lambda_1 = 1.5, lambda_2 = 2, ... suffice for n <= 5"). Since z1 - v0 =
    lambda_2 L^(1/3) |e|^(2/3) sign(e), e = z0 - f, this is the non-recursive form with
    k1 = lambda_2, k2 = lambda_1 lambda_2^(1/2) (2.12), k3 = lambda_0::

        z0' = -k1 L^(1/3) [e]^(2/3) + z1,  z1' = -k2 L^(2/3) [e]^(1/3) + z2,  z2' = -k3 L [e]^0

    ([e]^p = |e|^p sign(e)), which is what is integrated.

    Discretisation: one step per control period, the sample f_k held, in the discrete form
    of Livne and Levant ("Proper discretization of homogeneous differentiators",
    Automatica 50(8), 2007-2014, 2014): explicit Euler plus the Taylor term of z2 in z0,
    tau = dt::

        z0 <- z0 + tau (-k1 L^(1/3) [e]^(2/3) + z1) + tau^2/2 z2
        z1 <- z1 + tau (-k2 L^(2/3) [e]^(1/3) + z2)
        z2 <- z2 + tau (-k3 L [e]^0)

    The map is homogeneous: measured in units of L tau^(3-i), the errors evolve
    independently of L and tau, so it is stable for every L and dt where it is for one,
    and without noise its errors after convergence are |z_i - thm^(i)| <= mu_i L tau^(3-i)
    (Levant 2003, sampled differentiator). The Taylor term makes a quadratic thm
    (thm''' = 0) a fixed point (e = 0, z exact); plain Euler would leave a velocity error
    of about tau |thm''| / 2. Sub-stepping within the period would not help: with the
    sample held, the sub-steps drive z0 to a stale value (a delay of about dt/2). With
    noise of amplitude eps_f on f the errors become of order L^(i/3) eps_f^((3-i)/3).

    Smoothing: [e]^p is replaced by e (e^2 + eps^2)^((p-1)/2) (`signed_power`) with
    eps = c L tau^3, c = `smoothing`, which keeps the map homogeneous. For |e| >> eps it is
    the exact power; for |e| << eps a linear correction, whose discrete map is stable for
    c >= 2 (spectral radius 0.99 at c = 2, 0.93 at c = 3, the default). With c = 0, the published
    discontinuous form, sign() has zero gradient and the powers' gradients are unbounded
    near e = 0 (0 at e = 0 exactly): gradients are finite but miss the sliding mode's
    response (on a sinusoid, d sum(x_hat^2) / d amplitude comes out 25 to 230 times too
    small). With c of 2 to 5 they match the true state's to within 3 %, a quadratic stays
    a fixed point in floating point (no chattering excited by rounding), and the errors
    are smaller: measured mu for i = 0, 1, 2 on sinusoids with L = 3 max|thm'''| are
    1.3, 1.2, 0.9 at c = 3 against 4.6, 4.4, 2.7 at c = 0 (0.4, 0.4, 0.3 against the same
    4.6, 4.4, 2.7 at L = 10 max|thm'''|). Under noise much larger than eps the two
    behave alike.

    The estimate at sample k is z before it takes in f_k (the prediction from the previous
    samples), so the first one is x0. The paper's motion (about 1.8 rad in 2 s along a
    cycloid, n_g = 0.1) has |thm'''| <= 1.8 (2 pi)^2 / 2^3 / 0.1 = 89 rad/s^3: L of 1.5
    to 3 times that (a larger L converges faster from a wrong x0 and passes more noise).
    The closed loop's own jerk can exceed the reference's.

    Attributes:
        lipschitz: L, the bound on |thm'''|, rad/s^3 (> 0; a scalar or (N,) per joint).
        gains: (3,) lambda_2, lambda_1, lambda_0 of the recursive form (> 0).
        smoothing: c, the width of the powers' regularisation in units of L dt^3 (>= 0;
            0: the discontinuous form; a scalar or (N,) per joint).

    Raises:
        ValueError: a value outside its range, or a wrong shape.
    """

    lipschitz: Float[Array, "*n"] = eqx.field(converter=as_float)
    gains: Float[Array, " 3"] = eqx.field(converter=as_float, default=LEVANT_GAINS)
    smoothing: Float[Array, "*n"] = eqx.field(converter=as_float, default=3.0)

    def __check_init__(self):
        _per_joint("lipschitz", self.lipschitz)
        _checks.check_positive("lipschitz", self.lipschitz, "rad/s^3")
        _checks.check_shape("gains", self.gains, (3,))
        _checks.check_positive("gains", self.gains)
        _per_joint("smoothing", self.smoothing)
        _checks.check_nonnegative("smoothing", self.smoothing, "(units of L dt^3)")

    def init(self, x0, measurement: Measurement, dt, n_g) -> LevantState:
        return LevantState(z=jnp.stack(_split(jnp.asarray(x0), np.shape(n_g)[0]), axis=-1))

    def step(self, state: LevantState, measurement: Measurement, dt, n_g):
        f = _motor_angle(measurement, n_g)
        z0, z1, z2 = state.z[:, 0], state.z[:, 1], state.z[:, 2]
        gains, big_l = _like(self.gains, f), _like(self.lipschitz, f)
        k1, k2, k3 = gains[0], gains[1] * jnp.sqrt(gains[0]), gains[2]
        e = z0 - f
        eps = _like(self.smoothing, f) * big_l * dt**3
        v0 = -k1 * jnp.cbrt(big_l) * signed_power(e, 2 / 3, eps) + z1
        v1 = -k2 * jnp.cbrt(big_l) ** 2 * signed_power(e, 1 / 3, eps) + z2
        v2 = -k3 * big_l * signed_power(e, 0.0, eps)
        z_next = jnp.stack([z0 + dt * v0 + 0.5 * dt * dt * z2, z1 + dt * v1, z2 + dt * v2], axis=-1)
        return state.z.reshape(-1), LevantState(z=z_next)


class ObserverState(eqx.Module):
    """`PressureObserver`'s state.

    Attributes:
        velocity: the state of its velocity estimator (a pytree of arrays).
        acc: (N,) the filtered thm'' at the previous sample, rad/s^2.
    """

    velocity: object
    acc: Float[Array, " n"]


# PressureObserver's default velocity estimator: a filtered difference of cutoff 200 Hz
# (velocity lag about 0.9 ms at dt = 1 ms); `PressureObserver`'s docstring says why.
PRESSURE_OBSERVER_VELOCITY_CUTOFF = 200.0


def _default_velocity() -> AbstractEstimator:
    return FilteredDifference(PRESSURE_OBSERVER_VELOCITY_CUTOFF)


class PressureObserver(AbstractEstimator):
    """The motor accelerations from the measured load pressures through a model of the plant.

    The motor equation (docs/model.md 2) coupled to the arm gives thm'' algebraically
    from (thm, thm', P_L)::

        J_tot thm'' = Dm P_L - Bm thm' - G thm - G Gn thm^3 - F(thm') - Ng (c(q, q') + g(q))

    with J_tot = diag(Jm) + Ng M(q) Ng, q = n_g thm, Ng = diag(n_g), F the shaft friction
    (`Plant.physical_rhs`, whose thm'' row this is). At each sample the `velocity`
    estimator gives thm and thm' from the angles; the measured P_L and those give thm''
    through `model`, optionally through a first-order low-pass filter of cutoff f_c
    (alpha = 1 - exp(-2 pi f_c dt), thm''_k = alpha a_k + (1 - alpha) thm''_k-1, a_k the
    model's value; f_c = inf: a_k itself). x_hat = [thm, thm' of `velocity`, thm''] (the
    velocity estimator's own thm'' is not used).

    Accuracy: with the true plant as `model`, exact thm and thm', and the exact P_L, thm''
    is exact (to rounding). A transducer noise of standard deviation sigma_p (Pa) reaches
    thm'' as J_tot^-1 Dm sigma_p (rad/s^2; the map is affine in P_L). A velocity error
    e_v (rad/s) adds J_tot^-1 (Bm + Ng dc/dq' Ng) e_v. A model whose arm differs (e.g. in
    its payload) errs by J_tot,m^-1 Ng (T - T_m), T and T_m the true and the model's
    inverse dynamics at the true (q, q', q''): at rest, its gravity error divided by its
    own J_tot.

    There is no delay: thm'' is that of the present sample (f_c = inf).

    Closed loop, measured (the paper's motion over 3 s, `PISMC.design(default_plant(),
    ref)`, dt = 1 ms; the plant `default_plant(10.0)` with an encoder of 2^20 counts per
    revolution, no angle noise, pressure noise sigma_p; max |q - q_ref| per joint, mrad;
    the exact state gives 0.125 / 0.30 / 0.75)::

        velocity       model  sigma_p = 0        2e4 Pa             1e5 Pa
        Filtered 200   10 kg  0.115 0.317 0.765  0.131 0.326 0.803  0.383 0.359 0.952
        Filtered 200    0 kg  4.82  3.84  21.6   4.82  3.84  21.5   4.82  3.84  21.4
        Filtered 1000  10 kg  0.119 0.310 0.758  0.119 0.322 0.797  0.371 0.354 0.943
        Levant 1e4     10 kg  0.122 0.305 0.755  0.125 0.312 0.788  0.359 0.357 0.940
        Levant 3e3     10 kg  0.131 0.320 0.748  0.123 0.338 0.769  P_L > Ps at 0.51 s
        Levant 2e3     10 kg  P_L > Ps at 0.27 s (0.17 s at L <= 1e3, exact angles too)
        ExactState     10 kg  0.125 0.303 0.750  0.125 0.313 0.787  0.355 0.349 0.934

    (Filtered f_c: `FilteredDifference(f_c)`, Hz; Levant L: `LevantDifferentiator(L)`,
    rad/s^3; ExactState: the true thm and thm', thm'' from the pressure.)

    Hence the default velocity, `FilteredDifference(200.0)`: the lowest cutoff that keeps
    every error within 8 % of the exact velocity's at each noise level (150 Hz: up to
    20 %, 100 Hz: up to 35 %); with the encoder's quantisation alone the rollout's
    chattering detector stays off at 100 to 200 Hz and goes on from 400 Hz. Levant's differentiator needs L of 3e3 to 1e4 rad/s^3
    (the closed loop's |thm'''| reaches 2e3 to 1.4e4 rad/s^3 in its first 50 ms,
    against 89 rad/s^3 for the reference), fails under 1e5 Pa at L = 3e3, and sets the
    detector off at L = 1e4 with the payload-free model. Pressure noise barely moves the
    tracking but reaches the valve: with sigma_p = 2e4 Pa the input's second difference
    (`Summary.u_high_frequency`) is about 43 V on joint 1 against 1.8 V without (0.02 V
    with the exact state), and the chattering detector reports it with every velocity
    estimator (ExactState included). `cutoff` trades it: 200 Hz divides it by 2.9 and
    100 Hz by 5.6 at no cost in tracking (within 0.01 mrad); 50 Hz adds error (0.55 / 0.46 / 0.82 mrad at 2e4 Pa)
    and loses the loop with Levant's differentiator. The default cutoff is inf (none):
    the exact map. The model's payload matters most (its torque error divided by the
    model's J_tot): a model 1 kg light gives 0.27 / 0.46 / 1.18 mrad, 2 kg light
    0.54 / 0.64 / 2.13, 5 kg light 1.57 / 1.51 / 5.85 and the payload-free model
    4.8 / 3.8 / 21.6 (sigma_p = 2e4 Pa).

    Attributes:
        model: the controller's model of the plant (a `jaxhydro.Plant`; its parameters
            are leaves, so they may be traced, batched and differentiated).
        velocity: the estimator of thm (rad) and thm' (rad/s) from the angles, any
            `AbstractEstimator` (default `FilteredDifference(200.0)`, a 200 Hz cutoff;
            `ExactState` reads the true thm and thm', as no rig can).
        cutoff: f_c, the low-pass filter's cutoff on the pressure-derived thm'', Hz
            (> 0, inf for none, the default; a scalar or (N,) per joint).

    Raises:
        TypeError: `model` not a `jaxhydro.Plant`, or `velocity` not an estimator.
        ValueError: a cutoff <= 0 or NaN, or an array of more than one dimension.
    """

    model: Plant
    velocity: AbstractEstimator = eqx.field(default_factory=_default_velocity)
    cutoff: Float[Array, "*n"] = eqx.field(converter=as_float, default=float("inf"))

    def __check_init__(self):
        if not isinstance(self.model, Plant):
            raise TypeError(f"model must be a jaxhydro.Plant, got {type(self.model).__name__}")
        if not isinstance(self.velocity, AbstractEstimator):
            raise TypeError(f"velocity must be a jaxhydro estimator, got {self.velocity!r}")
        _per_joint("cutoff", self.cutoff)
        if _checks.is_concrete(self.cutoff) and not np.all(np.asarray(self.cutoff) > 0):
            raise ValueError(f"cutoff must be in (0, inf] Hz, got {np.asarray(self.cutoff)}")

    def alpha(self, dt) -> Float[Array, "*n"]:
        """The filter's coefficient alpha = 1 - exp(-2 pi f_c dt), in (0, 1] (1 for f_c = inf).

        Arguments:
            dt: the control period, s.

        Returns:
            alpha, the shape of `cutoff`.
        """
        return lowpass_alpha(self.cutoff, dt)

    def acceleration(self, thm, thm_d, p_load) -> Float[Array, " n"]:
        """The motor accelerations the model gives for (thm, thm', P_L), unfiltered.

        Arguments:
            thm: (N,) motor angles, rad.
            thm_d: (N,) motor speeds, rad/s.
            p_load: (N,) load pressures, Pa.

        Returns:
            (N,) thm'', rad/s^2, in the dtype of thm.
        """
        n = self.model.n_joints
        for name, v in (("thm", thm), ("thm_d", thm_d), ("p_load", p_load)):
            _checks.check_shape(name, v, (n,))
        thm = jnp.asarray(thm)
        y = jnp.stack([thm, jnp.asarray(thm_d, thm.dtype), jnp.asarray(p_load, thm.dtype)], axis=-1)
        rate = self.model.physical_rhs(y.reshape(-1), jnp.zeros_like(thm))  # P_L's rate unused
        return rate.reshape(n, 3)[:, 1].astype(thm.dtype)

    def _joints(self, n_g) -> int:
        n = self.model.n_joints
        if np.shape(n_g) != (n,):
            raise ValueError(
                f"n_g must have shape ({n},) (the model's joints), got {np.shape(n_g)}"
            )
        return n

    def init(self, x0, measurement: Measurement, dt, n_g) -> ObserverState:
        thm0, _, acc0 = _split(jnp.asarray(x0), self._joints(n_g))
        velocity = self.velocity.init(x0, measurement, dt, n_g)
        return ObserverState(velocity=velocity, acc=jnp.broadcast_to(acc0, thm0.shape))

    def step(self, state: ObserverState, measurement: Measurement, dt, n_g):
        x_v, velocity = self.velocity.step(state.velocity, measurement, dt, n_g)
        thm, thm_d, _ = _split(x_v, self._joints(n_g))
        raw = self.acceleration(thm, thm_d, measurement.p_load)
        alpha = _like(self.alpha(dt), raw)
        acc = alpha * raw + (1 - alpha) * state.acc.astype(raw.dtype)  # alpha = 1: raw exactly
        return _join(thm, thm_d, acc), ObserverState(velocity=velocity, acc=acc)
