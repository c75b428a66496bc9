"""PressureObserver (issue 44): the motor accelerations from the measured load pressure
through a model of the plant. Along a true closed-loop trajectory it is exact with the
true model, errs by the model's torque error with another, passes pressure noise as the
linear map J_tot^-1 Dm predicts, differentiates and batches."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro.estimators import (
    PRESSURE_OBSERVER_VELOCITY_CUTOFF,
    ExactState,
    FilteredDifference,
    LevantDifferentiator,
    PressureObserver,
)
from jaxhydro.sensors import Measurement

DT = 1e-3


@pytest.fixture(scope="module")
def plant():
    return jh.default_plant(10.0)


@pytest.fixture(scope="module")
def trajectory(plant):
    """A true closed-loop run of 0.3 s: states x (T, 9), angles q and load pressures (T, 3)."""
    ref = jh.CycloidalReference(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)
    r = jh.simulate(plant, jh.PISMC.design(jh.default_plant(), ref), ref, 0.3, dt=DT)
    assert int(r.status) == 0
    return r.x, r.q, r.load_pressure


def _motor(x):
    """(..., T, 3N) -> (..., T, N, 3): thm, thm', thm'' per joint."""
    return np.asarray(x).reshape(*np.shape(x)[:-1], -1, 3)


@eqx.filter_jit
def _observe(observer, xs, qs, ps, n_g):
    """Run an estimator along the samples (T, .) in a lax.scan; returns x_hat (T, 3N)."""

    def body(state, m):
        x_hat, state = observer.step(state, Measurement(q=m[0], p_load=m[1], x=m[2]), DT, n_g)
        return state, x_hat

    state = observer.init(xs[0], Measurement(q=qs[0], p_load=ps[0], x=xs[0]), DT, n_g)
    return jax.lax.scan(body, state, (qs, ps, xs))[1]


@eqx.filter_jit
def _model_terms(model, xs):
    """J_tot^-1 (T, N, N) and the inverse dynamics T(q, q', q'') (T, N) of `model` along xs."""
    ng = model.n_g

    def one(x):
        thm, thm_d, thm_dd = x.reshape(-1, 3).T
        q = ng * thm
        j_tot = jnp.diag(model.actuators.Jm) + ng[:, None] * jh.mass_matrix(model, q) * ng[None, :]
        return jnp.linalg.inv(j_tot), jh.inverse_dynamics(model, q, ng * thm_d, ng * thm_dd)

    return jax.vmap(one)(xs)


def test_exact_with_the_true_model(plant, trajectory):
    xs, qs, ps = trajectory
    acc = _motor(xs)[:, :, 2]
    # the exact thm and thm': thm'' from the pressure is the true thm'' to rounding
    x_hat = _observe(PressureObserver(plant, velocity=ExactState()), xs, qs, ps, plant.n_g)
    np.testing.assert_array_equal(_motor(x_hat)[:, :, :2], _motor(xs)[:, :, :2])
    err = np.abs(_motor(x_hat)[:, :, 2] - acc).max(axis=0)
    assert np.all(err <= 1e-9 * np.abs(acc).max(axis=0)), err
    # the default velocity estimator, a filtered difference of the angles: its own thm''
    # is off by its lag, the observer's only by the velocity error through Bm and c(q, q')
    fd = FilteredDifference(PRESSURE_OBSERVER_VELOCITY_CUTOFF)
    default = PressureObserver(plant)
    assert eqx.tree_equal(default.velocity, fd) and np.isinf(default.cutoff)
    x_obs = _observe(default, xs, qs, ps, plant.n_g)
    x_fd = _observe(fd, xs, qs, ps, plant.n_g)
    np.testing.assert_allclose(x_obs[0], xs[0], rtol=1e-12, atol=1e-12)  # the first is x0
    np.testing.assert_array_equal(_motor(x_obs)[:, :, :2], _motor(x_fd)[:, :, :2])
    err_obs = np.abs(_motor(x_obs)[:, :, 2] - acc).max(axis=0)
    err_fd = np.abs(_motor(x_fd)[:, :, 2] - acc).max(axis=0)
    assert np.all(err_obs < 0.05 * err_fd), (err_obs, err_fd)


def test_model_payload_error(plant, trajectory):
    """Another payload errs by J_tot,m^-1 Ng (T - T_m), T and T_m the true and the model's
    inverse dynamics at the true state: bounded, shrinking with the mismatch."""
    xs, qs, ps = trajectory
    ng = np.asarray(plant.n_g)
    _, torque = _model_terms(plant, xs)
    worst = []
    for payload in (0.0, 5.0, 7.5, 9.0):
        model = plant.with_payload(payload)
        x_hat = _observe(PressureObserver(model, velocity=ExactState()), xs, qs, ps, plant.n_g)
        err = _motor(x_hat)[:, :, 2] - _motor(xs)[:, :, 2]
        j_inv, torque_m = _model_terms(model, xs)
        predicted = np.einsum("kij,kj->ki", j_inv, ng * (torque - torque_m))
        np.testing.assert_allclose(err, predicted, rtol=1e-7, atol=1e-9 * np.abs(predicted).max())
        worst.append(np.abs(err).max(axis=0))
    worst = np.array(worst)  # (payload, joint), rad/s^2
    assert np.all(np.isfinite(worst)) and np.all(worst[0] > 1.0)
    assert np.all(np.diff(worst, axis=0) < 0)  # shrinks with the mismatch: 10, 5, 2.5, 1 kg
    ratio = worst[2] / worst[1]  # 2.5 kg against 5 kg of mismatch: about half
    assert np.all((ratio > 0.35) & (ratio < 0.65)), ratio


def test_pressure_noise_propagates_linearly(plant, trajectory):
    """sigma_p on P_L gives thm'' errors of covariance J_tot^-1 diag(Dm sigma_p)^2 J_tot^-T,
    and a first-order filter scales their variance by alpha / (2 - alpha)."""
    xs, qs, ps = trajectory
    sigma_p = 2e4
    j_inv, _ = _model_terms(plant, xs)
    dm = np.asarray(plant.actuators.Dm)
    predicted = np.sqrt(np.sum((j_inv * dm * sigma_p) ** 2, axis=-1))  # (T, N) rad/s^2
    assert np.all((predicted > 1.0) & (predicted < 20.0))
    keys = jax.random.split(jax.random.key(1), 4)
    noisy = [ps + sigma_p * jax.random.normal(k, ps.shape, dtype=ps.dtype) for k in keys]
    for cutoff in (float("inf"), 100.0):
        obs = PressureObserver(plant, velocity=ExactState(), cutoff=cutoff)
        alpha = float(obs.alpha(DT))
        start = 0 if alpha == 1 else 50  # past the filter's settling (5 time constants)
        clean = _motor(_observe(obs, xs, qs, ps, plant.n_g))[:, :, 2]  # the filter's lag aside
        z = []
        for p in noisy:
            err = _motor(_observe(obs, xs, qs, p, plant.n_g))[:, :, 2] - clean
            z.append(err[start:] / predicted[start:])
        z = np.concatenate(z) / np.sqrt(alpha / (2 - alpha))  # unit normal if linear
        assert np.all(np.abs(z.std(axis=0) - 1) < 0.08), z.std(axis=0)
        assert np.all(np.abs(z.mean(axis=0)) < 0.15), z.mean(axis=0)


def test_gradient_and_vmap_over_the_model(plant, trajectory):
    """vmap over model payloads matches each run; jax.grad through the scan is finite and
    matches a central difference."""
    xs, qs, ps = trajectory

    def loss(payload, cutoff):
        obs = PressureObserver(plant.with_payload(payload), cutoff=cutoff)
        return jnp.mean(_observe(obs, xs, qs, ps, plant.n_g) ** 2)

    h = 1e-4
    payloads = jnp.array([5.0, 5.0 - h, 5.0 + h, 9.0])
    cutoffs = jnp.array([jnp.inf, jnp.inf, jnp.inf, 300.0])
    batched = jax.jit(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1))))
    values, (g_payload, g_cutoff) = batched(payloads, cutoffs)
    for p, c, v in zip(payloads, cutoffs, values):
        obs = PressureObserver(plant.with_payload(float(p)), cutoff=float(c))
        np.testing.assert_allclose(
            v, jnp.mean(_observe(obs, xs, qs, ps, plant.n_g) ** 2), rtol=1e-12
        )
    assert np.all(np.isfinite(g_payload)) and np.all(np.isfinite(g_cutoff))
    np.testing.assert_allclose(g_payload[0], (values[2] - values[1]) / (2 * h), rtol=1e-5)
    assert g_payload[0] != 0 and g_cutoff[0] == 0 and g_cutoff[3] != 0  # no filter: no gradient


def test_bad_parameters(plant):
    with pytest.raises(TypeError, match="^model must be a jaxhydro.Plant"):
        PressureObserver(jh.LinearPlant(A=np.zeros((3, 3)), B=np.ones((3, 1)), n_g=[0.1]))
    with pytest.raises(TypeError, match="^velocity must be a jaxhydro estimator"):
        PressureObserver(plant, velocity=200.0)
    for value in (0.0, -1.0, float("nan"), [100.0, 0.0, 100.0]):
        with pytest.raises(ValueError, match=r"^cutoff must be in \(0, inf\] Hz"):
            PressureObserver(plant, cutoff=value)
    with pytest.raises(ValueError, match="^cutoff must be a scalar or an"):
        PressureObserver(plant, cutoff=np.ones((3, 3)))
    obs = PressureObserver(plant, velocity=LevantDifferentiator(1e4), cutoff=[50.0, 100.0, np.inf])
    x0, m = jnp.zeros(9), Measurement(q=jnp.zeros(3), p_load=jnp.zeros(3), x=jnp.zeros(9))
    with pytest.raises(ValueError, match=r"^n_g must have shape \(3,\)"):
        obs.init(x0, m, DT, jnp.full(2, 0.1))
