"""Cycloidal reference (41)-(42): closed-form derivatives and boundary values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh

REF = jh.CycloidalReference(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)


@pytest.mark.parametrize("t", [0.05, 0.6, 1.0, 1.37, 1.95])
def test_derivatives_match_finite_differences(t):
    h = 1e-5
    for k in range(3):
        fd = (REF(t + h)[k] - REF(t - h)[k]) / (2 * h)
        np.testing.assert_allclose(REF(t)[k + 1], fd, rtol=1e-7, atol=1e-7)
    # and autodiff in time agrees with the closed forms
    for k in range(3):
        ad = jax.jacfwd(lambda s: REF(s)[k])(jnp.asarray(t))
        np.testing.assert_allclose(REF(t)[k + 1], ad, rtol=1e-12, atol=1e-12)


def test_boundary_values_and_hold():
    q, qd, qdd, qddd = REF(0.0)
    np.testing.assert_allclose(q, REF.q_start)
    np.testing.assert_allclose(qd, 0, atol=1e-15)
    np.testing.assert_allclose(qdd, 0, atol=1e-15)
    delta = REF.q_goal - REF.q_start
    np.testing.assert_allclose(qddd, delta * (2 * np.pi) ** 2 / 2.0**3)  # right-hand limit
    for t in (2.0, 2.5, 3.0):
        q, qd, qdd, qddd = REF(t)
        np.testing.assert_allclose(q, REF.q_goal, rtol=1e-15)
        assert np.all(qd == 0) and np.all(qdd == 0) and np.all(qddd == 0)
    # the midpoint in time is the midpoint in space (odd symmetry of the cycloid)
    np.testing.assert_allclose(REF(1.0)[0], REF.midpoint, rtol=1e-14)


def test_motor_state_is_joint_state_over_gear():
    n_g = jnp.array([0.1, 0.2, 0.05])
    xd, jd = REF.motor_state(0.7, n_g)
    q, qd, qdd, qddd = REF(0.7)
    np.testing.assert_allclose(xd.reshape(3, 3) * n_g[:, None], jnp.stack([q, qd, qdd], -1), rtol=1e-14)
    np.testing.assert_allclose(jd * n_g, qddd, rtol=1e-14)


def test_bad_reference():
    with pytest.raises(ValueError, match=r"duration must be finite and in \(0, inf\) s"):
        jh.CycloidalReference(q_start=[0, 0], q_goal=[1, 1], duration=0.0)
    with pytest.raises(ValueError, match=r"q_goal must have shape \(2,\)"):
        jh.CycloidalReference(q_start=[0, 0], q_goal=[1, 1, 1], duration=1.0)
