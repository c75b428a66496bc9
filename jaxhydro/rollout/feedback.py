"""What lies between the plant and the controller in the sampled loop: sensors, an
estimator and a delay (docs/model.md 9). Both implementations of the loop (`fast`,
`reference`) take each sample through these functions.

At sample k the plant's sensors (`Plant.sensors`, if any) measure q and P_L with noise
drawn from fold_in(key, k); the estimator turns the measurements into the state the
controller sees; the controller's command waits `delay` periods before it is applied
(zero before the first). The paper's loop (no sensors, the exact state, no delay)
carries nothing and computes nothing here.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..estimators import AbstractEstimator, ExactState
from ..sensors import Measurement


class Feedback(eqx.Module):
    """The estimator the controller looks through and the key of the sensors' noise.

    Attributes:
        estimator: an `AbstractEstimator`.
        key: a `jax.random` key; sample k's noise is drawn from fold_in(key, k).
    """

    estimator: AbstractEstimator
    key: jax.Array

    @classmethod
    def of(cls, plant, estimator, key) -> Feedback | None:
        """The loop's feedback, or None for the paper's (no sensors, the exact state).

        Arguments:
            plant: the plant (its `sensors`, or None).
            estimator: an estimator, or None (`ExactState`).
            key: the noise key (a `jax.random` key or an int seed), or None (`jax.random.key(0)`).

        Returns:
            A `Feedback`, or None.
        """
        if estimator is not None and not isinstance(estimator, AbstractEstimator):
            raise TypeError(f"estimator must be a jaxhydro estimator (e.g. jaxhydro.FilteredDifference), got {estimator!r}")
        exact = estimator is None or type(estimator) is ExactState
        if exact and plant.sensors is not None and not plant.sensors.ideal:
            warnings.warn("the plant's sensors have noise, but the controller sees the exact state "
                          "(estimator=None or ExactState): pass an estimator (e.g. jaxhydro.PressureObserver) "
                          "for the noise to reach the controller", stacklevel=4)  # fmt: skip
        if exact:
            return None  # the true state: nothing to measure
        return cls(estimator, _key(key))


def _key(key):
    """A `jax.random` key from a key (new-style or raw uint32), an int seed or None (seed 0)."""
    if key is None or isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        return jax.random.key(0 if key is None else int(key))
    if isinstance(key, (jax.Array, np.ndarray)) and (
        jnp.issubdtype(key.dtype, jax.dtypes.prng_key) or (key.dtype == jnp.uint32 and key.shape[-1:] == (2,))
    ):
        return key
    raise TypeError(f"key must be a jax.random key (e.g. jax.random.key(0)) or an int seed, got {key!r}")


def start(feedback: Feedback | None, plant, x0, q0, p_l0, dt, n_g, delay: int, n_joints: int, zero):
    """The loop's state besides the controller's at the first sample: (the estimator's state,
    the commands waiting to be applied, oldest first: `delay` zero commands).

    Arguments:
        feedback: the `Feedback`, or None.
        plant: the plant.
        x0: (3N,) the initial state.
        q0: (N,) its joint angles, rad.
        p_l0: (N,) its load pressures, Pa.
        dt: the control period, s.
        n_g: (N,) inverse gear ratios.
        delay: control periods between a measurement and its command.
        n_joints: N.
        zero: a zero scalar of the loop's dtype.

    Returns:
        (estimator state or (), pending commands: `delay` tuples of N scalars).
    """
    pending = tuple((zero,) * n_joints for _ in range(delay))
    if feedback is None:
        return (), pending
    return feedback.estimator.init(x0, Measurement(q=q0, p_load=p_l0, x=x0), dt, n_g), pending


def seen_state(feedback: Feedback | None, plant, est_state, k, x, q, p_l, dt, n_g):
    """The state the controller sees at sample k, and the estimator's new state.

    Arguments:
        feedback: the `Feedback`, or None (the true state).
        plant: the plant (its `sensors`).
        est_state: the estimator's state.
        k: the sample's index.
        x: (3N,) the true state.
        q: (N,) the true joint angles, rad.
        p_l: (N,) the true load pressures, Pa.
        dt: the control period, s.
        n_g: (N,) inverse gear ratios.

    Returns:
        (x seen (3N,), the estimator's state).
    """
    if feedback is None:
        return x, est_state
    if plant.sensors is None:
        measurement = Measurement(q=q, p_load=p_l, x=x)
    else:
        measurement = plant.sensors.measure(jax.random.fold_in(feedback.key, k), x, q, p_l)
    return feedback.estimator.step(est_state, measurement, jnp.asarray(dt, x.dtype), n_g)


def delayed(pending: tuple, u_cmd: tuple):
    """The command applied now and the commands still waiting.

    Arguments:
        pending: the commands waiting, oldest first (empty without delay).
        u_cmd: this sample's command, a tuple of N scalars.

    Returns:
        (the command applied over this period, the new pending commands).
    """
    if not pending:
        return u_cmd, pending
    return pending[0], pending[1:] + (u_cmd,)
