"""The rig's sensors: joint encoders and load-pressure transducers (issue 44).

A real rig does not see the motor state X = [thm_i, thm_i', thm_i''] of the closed loop;
it measures, at each control sample,

* the joint angles q (encoders): q_meas = r round((q + n_q) / r), n_q ~ N(0, sigma_q^2),
  r the encoder resolution (r = 0: no quantisation);
* the load pressures P_L (transducers): P_meas = P_L + n_p, n_p ~ N(0, sigma_p^2);

and an estimator (`jaxhydro.estimators`) reconstructs X from them. `Sensors` holds the
three error levels, each a scalar (every joint) or an (N,) array (one per joint); the
defaults, all 0, are ideal sensors, which return the true values bit for bit.
"""

from __future__ import annotations

from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from . import _checks
from .utils import as_float

# field: unit
SENSOR_FIELDS = {"angle_resolution": "rad", "angle_noise": "rad", "pressure_noise": "Pa"}


class Measurement(eqx.Module):
    """What the sensors report at one control sample.

    Attributes:
        q: (N,) measured joint angles, rad.
        p_load: (N,) measured load pressures P_L, Pa.
        x: (3N,) the true plant state [thm_i, thm_i', thm_i''] per joint (motor rad, rad/s,
            rad/s^2). A real rig has no such signal: only `ExactState`, the ideal loop's
            estimator, reads it; every other estimator must use `q` and `p_load` alone.
    """

    q: Float[Array, " n"]
    p_load: Float[Array, " n"]
    x: Float[Array, " 3n"]


def _float_array(x):
    """x as a JAX array of its own floating dtype (the default float for other numbers)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(float)


def _add_noise(value, std, key):
    """value + std * N(0, 1), exactly `value` where std == 0 (no rounding, no signed zero)."""
    std = jnp.asarray(std, value.dtype)
    z = jax.random.normal(key, value.shape, dtype=value.dtype)
    return jnp.where(std > 0, value + std * z, value)


def _quantise(value, resolution):
    """resolution * round(value / resolution), exactly `value` where resolution == 0."""
    resolution = jnp.asarray(resolution, value.dtype)
    on = resolution > 0
    r = jnp.where(on, resolution, 1.0)
    return jnp.where(on, r * jnp.round(value / r), value)


class Sensors(eqx.Module):
    """Joint encoders and load-pressure transducers, one of each per joint.

    Each attribute is a scalar (the same on every joint) or an (N,) array (one value per
    joint), a float leaf: sensors trace, vmap and differentiate like any parameter. The
    encoder adds its noise before quantising, q_meas = r round((q + n_q) / r).

    Gradients: with r > 0 the quantised angle is piecewise constant in q, so its gradient
    with respect to q (and to r) is 0, never NaN. Where a noise level is 0 the noise term
    is left out exactly, so the gradient with respect to that level is 0 there (elsewhere
    it is the drawn standard normal sample).

    Attributes:
        angle_resolution: r, the encoder's quantisation step, rad (>= 0; 0: none).
        angle_noise: sigma_q, the standard deviation of the angle noise, rad (>= 0).
        pressure_noise: sigma_p, the standard deviation of the pressure noise, Pa (>= 0).

    Raises:
        ValueError: a negative or non-finite value, an array of more than one dimension,
            or two per-joint arrays of different lengths (values checked when concrete).
    """

    angle_resolution: Float[Array, "*n"] = eqx.field(converter=as_float, default=0.0)
    angle_noise: Float[Array, "*n"] = eqx.field(converter=as_float, default=0.0)
    pressure_noise: Float[Array, "*n"] = eqx.field(converter=as_float, default=0.0)

    def __check_init__(self):
        lengths = {}
        for name, unit in SENSOR_FIELDS.items():
            value = getattr(self, name)
            if value.ndim > 1:
                raise ValueError(
                    f"{name} must be a scalar or an (N,) array (one per joint), got shape {value.shape}"
                )
            if value.ndim == 1:
                lengths[name] = value.shape[0]
            _checks.check_nonnegative(name, value, unit)
        if len(set(lengths.values())) > 1:
            raise ValueError(f"the per-joint sensor arrays must have the same length, got {lengths}")

    @property
    def ideal(self) -> bool:
        """True when every error level is concretely 0 (the measurement is the truth);
        False when one is not, or when any is traced (its value is then unknown)."""
        if not _checks.is_concrete(self):
            return False
        return all(not np.any(np.asarray(getattr(self, name))) for name in SENSOR_FIELDS)

    def measure(self, key: PRNGKeyArray, x, q, p_load) -> Measurement:
        """One sample of the sensors.

        Arguments:
            key: a `jax.random` key for the noise (unused by ideal sensors: their
                measurement does not depend on it).
            x: (3N,) the true plant state (motor rad, rad/s, rad/s^2), passed through.
            q: (N,) the true joint angles, rad.
            p_load: (N,) the true load pressures, Pa.

        Returns:
            A `Measurement`. With every level 0 (concretely or traced), `q` and `p_load`
            are the inputs bit for bit, for any key.

        Raises:
            ValueError: a per-joint array whose length is not q's.
        """
        q, p_load, x = _float_array(q), _float_array(p_load), _float_array(x)
        _checks.check_shape("p_load", p_load, q.shape)
        for name in SENSOR_FIELDS:
            shape = np.shape(getattr(self, name))
            if shape not in ((), q.shape):
                raise ValueError(f"{name} must be a scalar or have shape {q.shape} (as q), got {shape}")
        if self.ideal:
            return Measurement(q=q, p_load=p_load, x=x)
        k_q, k_p = jax.random.split(key)
        q_meas = _quantise(_add_noise(q, self.angle_noise, k_q), self.angle_resolution)
        return Measurement(q=q_meas, p_load=_add_noise(p_load, self.pressure_noise, k_p), x=x)

    @classmethod
    def from_dict(cls, d: Mapping) -> Sensors:
        """Sensors from their JSON form.

        Arguments:
            d: a mapping with any of the keys `angle_resolution` (rad), `angle_noise` (rad)
                and `pressure_noise` (Pa), each a number or a list of one per joint; a
                missing key is 0 (ideal).

        Returns:
            The `Sensors`.

        Raises:
            ValueError: an unknown key, or a value outside its range.
            TypeError: `d` not a mapping, or a value that is not numeric.
        """
        if not isinstance(d, Mapping):
            raise TypeError(f"sensors must be a mapping of {list(SENSOR_FIELDS)}, got {type(d).__name__}")
        unknown = sorted(set(d) - set(SENSOR_FIELDS))
        if unknown:
            raise ValueError(f"unknown sensor key(s) {unknown}; allowed: {list(SENSOR_FIELDS)}")
        values = {}
        for name, value in d.items():
            try:
                values[name] = np.asarray(value, dtype=float)
            except (TypeError, ValueError) as exc:
                raise TypeError(f"{name} must be a number or a list of numbers, got {value!r}") from exc
        return cls(**values)

    def to_dict(self) -> dict:
        """The JSON form that `from_dict` reads.

        Returns:
            {"angle_resolution": ..., "angle_noise": ..., "pressure_noise": ...}, each a
            float or a list of floats (one per joint).

        Raises:
            ValueError: traced values (they have no JSON form).
        """
        if not _checks.is_concrete(self):
            raise ValueError("traced sensors have no JSON form: call to_dict outside jit/vmap/grad")
        return {name: np.asarray(getattr(self, name), dtype=float).tolist() for name in SENSOR_FIELDS}
