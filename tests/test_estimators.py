"""Sensors and state estimators (issue 44): ideal sensors are exact, noise has the stated
statistics, quantisation the stated resolution; each estimator reaches the accuracy its
method predicts on known signals, stays finite under noise, differentiates and batches."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxhydro.estimators import (
    LEVANT_GAINS,
    ExactState,
    FilteredDifference,
    LevantDifferentiator,
    signed_power,
)
from jaxhydro.sensors import Measurement, Sensors

DT = 1e-3
N_G = jnp.array([0.1, 0.2])
P_LOAD = jnp.array([2.0e6, -1.0e6])
# thm_i(t) = A_i sin(W_i t): motor rad, rad/s
A = jnp.array([1.0, 0.5])
W = jnp.array([2 * np.pi, 4 * np.pi])
JERK = np.asarray(A * W**3)  # max |thm'''|, rad/s^3


def _sine(a, w, n):
    t = jnp.arange(n) * DT
    s, c = jnp.sin(w * t[:, None]), jnp.cos(w * t[:, None])
    return jnp.stack([a * s, a * w * c, -a * w**2 * s], axis=-1).reshape(n, -1)


def _quadratic(c, n):
    """thm = c0 + c1 t + c2 t^2 / 2 per joint (thm''' = 0); c: (N, 3)."""
    t = jnp.arange(n)[:, None] * DT
    x = jnp.stack([c[:, 0] + c[:, 1] * t + 0.5 * c[:, 2] * t**2, c[:, 1] + c[:, 2] * t,
                   jnp.broadcast_to(c[:, 2], t.shape[:1] + c.shape[:1])], axis=-1)  # fmt: skip
    return x.reshape(n, -1)


@eqx.filter_jit
def _track(estimator, xs, x0, sensors=Sensors(), key=jax.random.key(0)):
    """Run an estimator along the true states xs (T, 3N) sampled every DT; returns (T, 3N)."""
    thm = xs.reshape(xs.shape[0], -1, 3)[:, :, 0]

    def measure(k):
        return sensors.measure(jax.random.fold_in(key, k), xs[k], N_G * thm[k], P_LOAD)

    def body(state, k):
        x_hat, state = estimator.step(state, measure(k), DT, N_G)
        return state, x_hat

    state = estimator.init(x0, measure(0), DT, N_G)
    return jax.lax.scan(body, state, jnp.arange(xs.shape[0]))[1]


def _errors(x_hat, xs, start=0):
    """max |x_hat - x| per joint and derivative from sample `start` on: (N, 3)."""
    e = np.abs(np.asarray(x_hat) - np.asarray(xs))[start:]
    return e.reshape(e.shape[0], -1, 3).max(axis=0)


# --- sensors ---------------------------------------------------------------------------
def test_ideal_sensors_are_exact_for_any_key():
    x = jnp.array([0.3, -0.0, 1.0, -2.0, 0.5, 0.0])
    q = jnp.array([-0.0, 0.1 + 1e-17])
    for sensors in (Sensors(), Sensors(angle_noise=[0.0, 0.0])):
        assert sensors.ideal
        for seed in (0, 1):
            m = sensors.measure(jax.random.key(seed), x, q, P_LOAD)
            for got, want in ((m.q, q), (m.p_load, P_LOAD), (m.x, x)):
                assert np.asarray(got).tobytes() == np.asarray(want).tobytes()  # bit for bit
    # traced levels (unknown to be 0): still exact, and the key is not needed
    traced = eqx.filter_jit(lambda s, k: s.measure(k, x, q, P_LOAD))
    m = traced(Sensors(), jax.random.key(3))
    assert np.asarray(m.q).tobytes() == np.asarray(q).tobytes()
    assert np.asarray(m.p_load).tobytes() == np.asarray(P_LOAD).tobytes()
    assert not eqx.filter_jit(lambda s: jnp.asarray(s.ideal))(Sensors())
    assert not Sensors(pressure_noise=1.0).ideal


def test_noise_statistics_per_joint_and_key():
    sensors = Sensors(angle_noise=[1e-3, 0.0, 2e-3], pressure_noise=5e4)
    q, p = jnp.array([0.1, 0.2, 0.3]), jnp.array([1e6, 2e6, 3e6])
    draw = jax.jit(jax.vmap(lambda k: sensors.measure(k, jnp.zeros(9), q, p)))
    m = draw(jax.random.split(jax.random.key(0), 8000))
    dq, dp = np.asarray(m.q - q), np.asarray(m.p_load - p)
    np.testing.assert_allclose(dq.std(axis=0)[[0, 2]], [1e-3, 2e-3], rtol=0.04)
    np.testing.assert_allclose(dp.std(axis=0), 5e4, rtol=0.04)
    assert np.all(dq[:, 1] == 0)  # the noiseless joint is exact
    assert np.all(np.abs(dq.mean(axis=0)) <= 4 * np.array([1e-3, 1e-9, 2e-3]) / np.sqrt(8000))
    # the same key draws the same noise; different keys, different noise
    a, b = (sensors.measure(jax.random.key(k), jnp.zeros(9), q, p) for k in (7, 7))
    c = sensors.measure(jax.random.key(8), jnp.zeros(9), q, p)
    assert np.array_equal(a.q, b.q) and np.array_equal(a.p_load, b.p_load)
    assert not np.any(np.asarray(a.q - c.q)[[0, 2]] == 0) and not np.any(a.p_load == c.p_load)


def test_quantisation():
    res = np.array([1e-3, 0.0, 2.5e-2])
    q = jnp.asarray(np.random.default_rng(0).uniform(-2, 2, (500, 3)))
    sensors = Sensors(angle_resolution=res)
    got = np.asarray(jax.vmap(lambda qi: sensors.measure(jax.random.key(0), jnp.zeros(9), qi, qi).q)(q))
    steps = got[:, [0, 2]] / res[[0, 2]]
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)  # multiples of r
    assert np.all(np.abs(got - np.asarray(q)) <= res / 2 * (1 + 1e-9))
    assert np.array_equal(got[:, 1], np.asarray(q[:, 1]))  # r = 0: no quantisation
    # noisy then quantised: still on the grid; gradients finite (0 through round)
    noisy = Sensors(angle_resolution=1e-2, angle_noise=3e-3)
    meas = lambda s, qi: s.measure(jax.random.key(1), jnp.zeros(9), qi, qi).q
    steps = np.asarray(meas(noisy, q[0])) / 1e-2
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    g_q = jax.grad(lambda qi: jnp.sum(meas(noisy, qi)))(q[0])
    g_s = jax.grad(lambda s: jnp.sum(meas(s, q[0])))(noisy)
    assert np.all(np.asarray(g_q) == 0)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(g_s))


@pytest.mark.parametrize("name", ["angle_resolution", "angle_noise", "pressure_noise"])
@pytest.mark.parametrize("value", [-1e-3, float("nan"), [0.1, -0.2]])
def test_bad_sensor_values(name, value):
    with pytest.raises(ValueError, match=rf"^{name} must be finite and in \[0, inf\)") as info:
        Sensors(**{name: value})
    assert "\n" not in str(info.value)


def test_bad_sensor_shapes():
    with pytest.raises(ValueError, match="angle_noise must be a scalar or an"):
        Sensors(angle_noise=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="same length"):
        Sensors(angle_noise=[0.1, 0.2], pressure_noise=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"angle_noise must be a scalar or have shape \(2,\)"):
        Sensors(angle_noise=[0.1, 0.2, 0.3]).measure(jax.random.key(0), jnp.zeros(6), N_G, P_LOAD)


def test_sensor_dict_round_trip():
    for d in ({"angle_resolution": 1e-4, "angle_noise": [1e-5, 2e-5], "pressure_noise": 1e4},
              {"angle_noise": 0.5}):  # fmt: skip
        s = Sensors.from_dict(d)
        back = s.to_dict()
        assert set(back) == {"angle_resolution", "angle_noise", "pressure_noise"}
        assert Sensors.from_dict(back).to_dict() == back
        for k, v in d.items():
            assert back[k] == v
    assert Sensors.from_dict({}).ideal
    with pytest.raises(ValueError, match=r"unknown sensor key\(s\) \['noise'\]; allowed: .*angle_noise"):
        Sensors.from_dict({"noise": 1.0})
    with pytest.raises(ValueError, match="pressure_noise must be finite"):
        Sensors.from_dict({"pressure_noise": -1.0})


# --- estimators ------------------------------------------------------------------------
def test_exact_state_and_first_estimates():
    xs = _sine(A, W, 4) + jnp.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])  # moving, accelerating
    assert np.array_equal(_track(ExactState(), xs, xs[0]), xs)
    # with an exact measurement, every estimator's first estimate is x0
    for est in (FilteredDifference([30.0, 80.0]), LevantDifferentiator(100.0)):
        np.testing.assert_allclose(_track(est, xs, xs[0])[0], xs[0], rtol=1e-12, atol=1e-10)


def test_bad_estimator_parameters():
    for value in (0.0, -5.0, float("nan"), [10.0, 0.0]):
        with pytest.raises(ValueError, match=r"^cutoff must be finite and in \(0, inf\) Hz"):
            FilteredDifference(value)
        with pytest.raises(ValueError, match=r"^lipschitz must be finite and in \(0, inf\) rad/s\^3"):
            LevantDifferentiator(value)
    with pytest.raises(ValueError, match=r"^gains must be finite and in \(0, inf\)"):
        LevantDifferentiator(1.0, gains=(2.0, -1.5, 1.1))
    with pytest.raises(ValueError, match=r"gains must have shape \(3,\)"):
        LevantDifferentiator(1.0, gains=(2.0, 1.5))
    with pytest.raises(ValueError, match=r"^smoothing must be finite and in \[0, inf\) \(units of L dt\^3\)"):
        LevantDifferentiator(1.0, smoothing=-1e-9)
    with pytest.raises(ValueError, match="cutoff must be a scalar or an"):
        FilteredDifference(np.ones((2, 2)))


def test_filtered_difference_on_a_sinusoid():
    n, fc = 1000, 50.0
    est = FilteredDifference(fc)
    xs = _sine(A, W, n)
    x_hat = np.asarray(_track(est, xs, xs[0])).reshape(n, 2, 3)
    alpha, lag = float(est.alpha(DT)), float(est.lag(DT))
    assert abs(lag - 1 / (2 * np.pi * fc)) < DT / 20
    # after the transient (1 - alpha)^k, the exact discrete frequency response
    k = np.arange(n)[:, None]
    z = np.exp(1j * np.asarray(W) * DT)
    h1 = alpha / (1 - (1 - alpha) / z) * (1 - 1 / z) / DT  # backward difference, then the filter
    for i, h in ((1, h1), (2, h1**2)):
        want = np.imag(h * np.asarray(A) * z**k)
        np.testing.assert_allclose(x_hat[200:, :, i], want[200:], atol=1e-9 * np.abs(want).max())
    # the lag T on thm' and 2 T on thm'': errors about T max|thm''| and 2 T max|thm'''|
    err = _errors(x_hat.reshape(n, -1), xs, 200)
    for i, bound in ((1, lag * np.asarray(A * W**2)), (2, 2 * lag * JERK)):
        assert np.all(err[:, i] <= bound) and np.all(err[:, i] >= 0.95 * bound)
    assert np.all(err[:, 0] == 0)  # the angle is the measurement
    # a constant acceleration is exact in steady state, thm' lags it by T
    c = jnp.array([[0.5, 2.0, 30.0], [-1.0, 0.0, -8.0]])
    xq = _quadratic(c, 400)
    err = np.asarray(_track(est, xq, jnp.zeros(6)) - xq).reshape(400, 2, 3)[-1]
    np.testing.assert_allclose(err[:, 2], 0.0, atol=1e-6 * 30)
    np.testing.assert_allclose(err[:, 1], -lag * np.asarray(c[:, 2]), rtol=1e-6)


def _levant_scale(lipschitz):
    """L tau^(3-i), the sampled differentiator's accuracy scale: (N, 3)."""
    return np.asarray(lipschitz)[:, None] * DT ** (3 - np.arange(3))


def test_levant_on_a_sinusoid():
    xs = _sine(A, W, 1000)
    mu = {}
    for factor in (1.5, 3.0):
        lipschitz = factor * JERK
        for smoothing in (0.0, 3.0):
            est = LevantDifferentiator(lipschitz, smoothing=smoothing)
            # from the true state: within mu L tau^(3-i) all along, mu of a few units
            mu[factor, smoothing] = _errors(_track(est, xs, xs[0]), xs) / _levant_scale(lipschitz)
            assert np.all(mu[factor, smoothing] <= 10), mu
    assert np.all(mu[3.0, 3.0] < 0.5 * mu[3.0, 0.0])  # the smoothed form is the more accurate
    # from a wrong initial state (thm' off by A W): converged within 0.5 s
    for smoothing in (0.0, 3.0):
        est = LevantDifferentiator(3 * JERK, smoothing=smoothing)
        err = _errors(_track(est, xs, jnp.zeros(6)), xs, 500)
        assert np.all(err <= 10 * _levant_scale(3 * JERK))


def test_levant_on_the_paper_motion():
    # a cycloid of 1.8 rad in 2 s (joint) then at rest, n_g = 0.1: max |thm'''| = 89 rad/s^3
    tau, delta, n = 2.0, np.array([1.8, -1.7]), 3000
    t = np.arange(n)[:, None] * DT
    s = 2 * np.pi * np.clip(t, 0, tau) / tau
    moving = t < tau
    q = np.stack([delta / (2 * np.pi) * (s - np.sin(s)), np.where(moving, delta / tau * (1 - np.cos(s)), 0),
                  np.where(moving, delta * 2 * np.pi / tau**2 * np.sin(s), 0)], axis=-1)  # fmt: skip
    xs = jnp.asarray(q / np.asarray(N_G)[:, None]).reshape(n, -1)
    jerk = np.abs(delta) * (2 * np.pi) ** 2 / tau**3 / np.asarray(N_G)
    assert 88 < jerk[0] < 89
    lipschitz = 2 * jerk
    err = _errors(_track(LevantDifferentiator(lipschitz), xs, xs[0]), xs)
    assert np.all(err <= 10 * _levant_scale(lipschitz))
    # about 2% of the peak thm'' (28 rad/s^2 on joint 1)
    assert err[0, 2] < 0.025 * np.abs(q[:, 0, 2]).max() / 0.1


def test_levant_on_a_quadratic():
    c = jnp.array([[0.5, 2.0, 30.0], [-1.0, 0.0, -8.0]])
    xq = _quadratic(c, 600)
    lipschitz = jnp.array([200.0, 100.0])
    # from the true state: a fixed point of the discrete form (the Taylor term); smoothed, it
    # stays one in floating point, discontinuous, rounding starts a chattering of order L tau
    err = _errors(_track(LevantDifferentiator(lipschitz), xq, xq[0]), xq)
    assert np.all(err <= 1e-9 * np.abs(np.asarray(xq)).max())
    err = _errors(_track(LevantDifferentiator(lipschitz, smoothing=0.0), xq, xq[0]), xq)
    assert np.all(err <= 10 * _levant_scale(lipschitz))
    # from thm' = thm'' = 0: thm'' converges to c2 up to the discretisation's L tau
    x0 = xq[0] * jnp.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    for smoothing in (0.0, 3.0):
        err = _errors(_track(LevantDifferentiator(lipschitz, smoothing=smoothing), xq, x0), xq, 400)
        assert np.all(err <= 10 * _levant_scale(lipschitz))


def test_estimators_with_noisy_samples_stay_bounded():
    xs = _sine(A, W, 1000)
    lipschitz = 1.5 * JERK
    for sigma in (1e-5, 1e-4):  # joint-angle noise, rad; on thm, sigma / n_g
        sensors = Sensors(angle_noise=sigma)
        eps = 4 * sigma / np.asarray(N_G)
        # Levant: errors of order L^(i/3) eps^((3-i)/3)
        err = _errors(_track(LevantDifferentiator(lipschitz), xs, xs[0], sensors), xs)
        scale = np.stack([eps, lipschitz ** (1 / 3) * eps ** (2 / 3), lipschitz ** (2 / 3) * eps ** (1 / 3)], 1)
        assert np.all(err <= 5 * scale), err / scale
        # the filter: the lag's error plus white noise sigma_thm through the backward difference
        # and the filter, of standard deviation sigma_thm alpha / dt sqrt(2 / (2 - alpha))
        est = FilteredDifference(20.0)
        err = _errors(_track(est, xs, xs[0], sensors), xs, 200)
        alpha, sigma_thm = float(est.alpha(DT)), sigma / np.asarray(N_G)
        noise = sigma_thm * alpha / DT * np.sqrt(2 / (2 - alpha))
        assert np.all(np.isfinite(err))
        assert np.all(err[:, 1] <= float(est.lag(DT)) * np.asarray(A * W**2) + 5 * noise)


@eqx.filter_jit
def _gradients(estimator, a, sensors=Sensors(), n=200):
    """d sum(x_hat^2) / d (estimator, a) along thm = a sin(W t), and d sum(x^2) / d a."""

    def loss(estimator, a):
        xs = _sine(a, W, n)
        return jnp.sum(_track(estimator, xs, xs[0], sensors) ** 2)

    truth = jax.grad(lambda a: jnp.sum(_sine(a, W, n) ** 2))(a)
    return eqx.filter_grad(loss)(estimator, a), jax.grad(loss, argnums=1)(estimator, a), truth


def test_gradients():
    sensors = Sensors(angle_resolution=1e-5, angle_noise=1e-5)
    cases = [(ExactState(), Sensors()), (FilteredDifference(40.0), Sensors()),
             (FilteredDifference(40.0), sensors)]  # fmt: skip
    cases += [(LevantDifferentiator(3 * JERK, smoothing=c), s) for c in (0.0, 3.0) for s in (Sensors(), sensors)]
    for est, sens in cases:
        g_est, g_a, truth = _gradients(est, A, sens)
        assert np.all(np.isfinite(g_a)) and np.any(g_a != 0)
        assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(g_est))
        if isinstance(est, ExactState):
            np.testing.assert_allclose(g_a, truth, rtol=1e-12)
        if isinstance(est, LevantDifferentiator) and sens.ideal:
            if est.smoothing > 0:  # the smoothed form's response is the signal's
                np.testing.assert_allclose(g_a, truth, rtol=0.05)
            else:  # sign() has zero gradient: the sliding mode's response is missed
                assert np.all(np.abs(g_a) < 0.1 * np.abs(truth))
    # the guarded powers: finite (zero) gradients at e = 0
    for p in (0.0, 1 / 3, 2 / 3):
        assert jax.grad(lambda e: signed_power(e, p))(0.0) == 0
        np.testing.assert_allclose(jax.grad(lambda e: signed_power(e, p, 1e-3))(0.0), 1e-3 ** (p - 1))
        np.testing.assert_allclose(signed_power(jnp.array([-8.0, 8.0]), p), np.array([-1, 1]) * 8.0**p)


def test_vmap_over_signals_matches_each():
    amplitudes = jnp.array([[1.0, 0.5], [0.2, 2.0], [0.7, 0.1]])
    run = lambda est, a: _track(est, _sine(a, W, 300), _sine(a, W, 1)[0])
    for est in (FilteredDifference([30.0, 60.0]), LevantDifferentiator(3 * JERK)):
        batched = eqx.filter_vmap(run, in_axes=(None, 0))(est, amplitudes)
        for a, got in zip(amplitudes, batched):
            np.testing.assert_allclose(got, run(est, a), rtol=1e-9, atol=1e-9)
    # and over estimator parameters: a batch of cutoffs is a batch of filters
    cutoffs = jnp.array([20.0, 50.0])
    batched = jax.vmap(lambda fc: run(FilteredDifference(fc), A))(cutoffs)
    for fc, got in zip(cutoffs, batched):
        np.testing.assert_allclose(got, run(FilteredDifference(float(fc)), A), rtol=1e-12, atol=1e-12)


def test_default_gains_and_measurement_fields():
    assert np.array_equal(LevantDifferentiator(1.0).gains, LEVANT_GAINS)
    m = Measurement(q=N_G, p_load=P_LOAD, x=jnp.zeros(6))
    assert m.q.shape == (2,) and m.x.shape == (6,)
