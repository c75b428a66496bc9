"""PISMC and IJC design (docs/model.md 5-6): exact pole placement, exact feedforward,
switching functions, uncertainty bounds, gain schedules, and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro import design
from jaxhydro.nominal import chain

REF = jh.CycloidalReference(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)


def _sorted_eigs(a):
    e = np.linalg.eigvals(np.asarray(a))
    return np.sort_complex(np.round(e, 9))


@pytest.mark.parametrize(
    "poles",
    [[[-80, -100, -120]] * 3, [[-50, -60, -70], [-80 + 30j, -80 - 30j, -90], [-20, -200, -400]]],
)
def test_pole_placement_is_exact(plant0, poles):
    pismc = jh.PISMC.design(plant0, REF, poles=poles)
    a, b = pismc.nominal
    want = np.sort_complex(np.asarray(poles, dtype=complex).ravel())
    got = np.linalg.eigvals(np.asarray(a + b @ pismc.k))
    np.testing.assert_allclose(np.sort_complex(got), want, rtol=1e-8)
    ijc = jh.IJC.design(plant0, REF, poles=poles)
    a, b = chain(ijc.a_r, ijc.b_r)
    got = np.linalg.eigvals(np.asarray(a + b @ ijc.k))
    np.testing.assert_allclose(np.sort_complex(got), want, rtol=1e-8)
    assert np.allclose(ijc.b_r, np.diag(np.diag(ijc.b_r)))  # decoupled


def test_omega_solves_29(plant0):
    pismc = jh.PISMC.design(plant0, REF)
    a, b = pismc.nominal
    for t in (0.0, 0.3, 1.1, 1.99, 2.5):
        xd, jd = pismc.desired(t, REF)
        xs = xd.reshape(3, 3)
        xd_dot = jnp.stack([xs[:, 1], xs[:, 2], jd], -1).reshape(-1)
        resid = xd_dot - (a @ xd + b @ pismc.omega(xd, jd))
        scale = np.abs(np.asarray(a @ xd)).max() + np.abs(np.asarray(xd_dot)).max()
        assert np.abs(np.asarray(resid)).max() <= 1e-9 * scale


def test_default_surface_and_integral_gain(plant0):
    pismc = jh.PISMC.design(plant0, REF)
    cb = np.asarray(pismc.cb)
    d = np.diag(np.asarray(pismc.b_bar_r))
    np.testing.assert_allclose(np.diag(cb), np.sqrt(d[0] / d) * d, rtol=1e-12)
    # eta' = C (A_bar + B_bar K) Z = diag(c3) A_des Z: joint i's row sees only joint i,
    # with minus the coefficients of (s + 80)(s + 100)(s + 120)
    gain = np.asarray(pismc.integral_gain).reshape(3, 3, 3)  # (row, joint, state)
    c3 = np.sqrt(d[0] / d)
    coeffs = -np.array([80 * 100 * 120, 80 * 100 + 80 * 120 + 100 * 120, 300.0])
    for i in range(3):
        for j in range(3):
            want = c3[i] * coeffs if i == j else np.zeros(3)
            np.testing.assert_allclose(gain[i, j], want, rtol=1e-9, atol=1e-6 * abs(coeffs).max())


def test_switching_functions():
    sigma = jnp.array([3.0, -4.0, 0.0])
    np.testing.assert_allclose(jh.UnitVector()(sigma), sigma / 5.0)
    np.testing.assert_allclose(jh.BoundaryLayer(2.0)(sigma), sigma / 7.0)
    np.testing.assert_allclose(jh.Tanh(2.0)(sigma), np.tanh(np.asarray(sigma) / 2.0))
    # the boundary layer tends to the unit vector as delta -> 0
    np.testing.assert_allclose(jh.BoundaryLayer(1e-9)(sigma), sigma / 5.0, rtol=1e-9)
    # finite (zero-safe) values and gradients at sigma = 0
    for s in (jh.UnitVector(), jh.BoundaryLayer(2.0), jh.Tanh(2.0)):
        assert np.all(s(jnp.zeros(3)) == 0)
        g = jax.jacfwd(s)(jnp.zeros(3))
        assert np.all(np.isfinite(g))
    np.testing.assert_allclose(jax.jacfwd(jh.BoundaryLayer(2.0))(jnp.zeros(3)), np.eye(3) / 2.0)


def test_pismc_law_on_the_surface_is_feedforward(plant0):
    """On the reference (Z = 0, eta = 0) sigma = 0, so U = Omega exactly (37)."""
    pismc = jh.PISMC.design(plant0, REF)
    xd, jd = pismc.desired(0.7, REF)
    u, info = pismc.law(xd, xd, jd, jnp.zeros(3))
    np.testing.assert_allclose(u, pismc.omega(xd, jd), rtol=1e-14)
    assert np.all(info.sigma == 0)


def test_uncertainty_vanishes_where_plant_is_nominal():
    """With gravity, leakage and the spring off, at rest at q_bar and payload xi_bar
    (so P_L = 0), the plant is its nominal model: H X = 0, E = 0, mu = 1."""
    plant = jh.default_plant(payload=0.0, g=0.0, Kt=0.0, G=0.0, Gn=0.0)
    pismc = jh.PISMC.design(plant, REF)
    x = jnp.stack([REF.midpoint / plant.n_g, jnp.zeros(3), jnp.zeros(3)], -1).reshape(-1)
    hx, e, mu = design._pointwise(plant, pismc, x, jnp.array([1.0, -1.0, 1.0]))
    assert float(hx) < 1e-12 and float(e) < 1e-12
    np.testing.assert_allclose(mu, 1.0, rtol=1e-12)
    # a heavier payload raises the reflected inertia, so the real input gain falls:
    # I + E = B_bar^-1 B_r is similar to J_bar J_10^-1, with eigenvalues in (0, 1)
    _, b_r = plant.with_payload(10.0).drift_and_input_matrix(x, jnp.ones(3))
    eig = np.linalg.eigvals(np.asarray(jnp.linalg.solve(pismc.b_bar_r, b_r)))
    assert np.all(np.abs(eig.imag) < 1e-12) and np.all((eig.real > 0) & (eig.real < 1))
    assert eig.real.min() < 0.9


def test_certified_gammas_formula(plant0):
    pismc = jh.PISMC.design(plant0, REF)
    b = design.UncertaintyBounds(
        payloads=jnp.array([0.0]), alpha_per_payload=jnp.array([0.2]), beta_per_payload=jnp.array([3.0]),
        mu_per_payload=jnp.array([0.5]), kappa=jnp.array(1.0),
    )  # fmt: skip
    ncb = np.linalg.norm(np.asarray(pismc.cb), 2)
    ncbk = np.linalg.norm(np.asarray(pismc.cb @ pismc.k), 2)
    np.testing.assert_allclose(
        design.certified_gammas(pismc, b), [(0.2 * ncb + ncbk) / 0.5, 0.2 * ncb / 0.5, 3 * ncb / 0.5], rtol=1e-12
    )
    np.testing.assert_allclose(design.certified_gammas(pismc, b, paper=True)[2], 3 * ncb / 4, rtol=1e-12)
    neg = design.UncertaintyBounds(b.payloads, b.alpha_per_payload, b.beta_per_payload, jnp.array([-0.1]), b.kappa)
    assert np.all(np.isinf(design.certified_gammas(pismc, neg)))


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(poles=[-80, -100, 5]), "negative real part"),
        (dict(poles=[-80, -100, 0]), "negative real part"),
        (dict(poles=[-80 + 5j, -80 + 5j, -100]), "complex conjugates"),
        (dict(poles=[[-80, -100]] * 3), r"poles must have shape \(3, 3\) .* got shape \(3, 2\)"),
        (dict(poles=[-80, -100]), r"or \(3,\) .* got shape \(2,\)"),  # the shape the user passed
        (dict(payload_bar=-1.0), r"payload_bar must be finite and in \[0, inf\) kg"),
        (dict(gammas=[1e3, 0, 1e5]), r"gammas must be finite and in \(0, inf\)"),
        (dict(gammas=[1e3, 1e5]), r"gammas must have shape \(3,\)"),
        (dict(delta=-1.0), r"delta must be finite and in \(0, inf\)"),
        (dict(c3=[1.0, 0.0, 1.0]), "C B_bar must be nonsingular"),
        (dict(switching="sign"), "switching must be one of"),
    ],
)
def test_bad_pismc_design(plant0, kw, match):
    with pytest.raises(ValueError, match=match):
        jh.PISMC.design(plant0, REF, **kw)


def test_bad_ijc_design_and_reference_length(plant0):
    with pytest.raises(ValueError, match="negative real part"):
        jh.IJC.design(plant0, REF, poles=[-70, 87.5, -105])
    short = jh.CycloidalReference(q_start=[0.0, 0.0], q_goal=[1.0, 1.0], duration=1.0)
    with pytest.raises(ValueError, match="reference has 2 joints, the plant 3"):
        jh.PISMC.design(plant0, short)
    with pytest.raises(ValueError, match="reference has 2 joints, the plant 3"):
        jh.IJC.design(plant0, short)


def test_a_gain_schedule_interpolates_its_designs_in_time(plant10):
    """Scheduled: the knots' designs at the knots, their linear blend between, the end
    designs outside; a rollout follows the design in force (up to the switch it is the
    first design's rollout, then it is not), and a constant schedule is the controller."""
    from jaxhydro.schedule import Scheduled

    ref = REF
    a = jh.PISMC.design(plant10, ref)
    b = jh.PISMC.design(plant10, ref, poles=(-60.0, -90.0, -130.0), gammas=(2e3, 8e4, 1.2e5), delta=2.5e4)
    s = Scheduled.stack([0.0, 1.0], [a, b])
    for t, w in ((0.0, 0.0), (0.25, 0.25), (1.0, 1.0), (-1.0, 0.0), (7.0, 1.0)):
        at = s.at(t)
        for x, y0, y1 in zip(*(jax.tree_util.tree_leaves(c) for c in (at, a, b))):
            np.testing.assert_allclose(x, (1 - w) * y0 + w * y1, rtol=1e-14, atol=1e-14 * float(np.max(np.abs(y1))))
    # A until 0.1 s, B from 0.1 + 1 ms: the rollouts agree on the first 101 samples, then part
    switch = Scheduled.stack([0.0, 0.1, 0.101, 0.2], [a, a, b, b])
    ra, rs = (jh.simulate(plant10, c, ref, t_final=0.2) for c in (a, switch))
    np.testing.assert_allclose(rs.x[:101], ra.x[:101], rtol=1e-9, atol=1e-12)  # (1 - w) a + w a rounds
    assert float(jnp.max(jnp.abs(rs.u[110:] - ra.u[110:]))) > 1e-3
    # a constant schedule is the controller (up to the rounding of (1 - w) a + w a)
    const = Scheduled.stack(switch.knots, [a] * 4)  # the same shapes: the same compiled rollout
    np.testing.assert_allclose(jh.simulate(plant10, const, ref, t_final=0.2).x, ra.x, rtol=1e-9, atol=1e-12)
    ts = jnp.linspace(0.0, 3.0, 31)
    np.testing.assert_allclose(design.sampled_loop_margin(plant10, const, ref, ts),
                               design.sampled_loop_margin(plant10, a, ref, ts), rtol=1e-12)  # fmt: skip
    with pytest.raises(ValueError, match="strictly increasing"):
        Scheduled.stack([0.0, 0.0], [a, b])
    with pytest.raises(ValueError, match="one controller per knot"):
        Scheduled.stack([0.0, 1.0, 2.0], [a, b])
    with pytest.raises(TypeError, match="depends on time"):
        s.law(ra.x[0], ra.x[0], jnp.zeros(3), jnp.zeros(3))


def test_matvec_and_its_custom_derivative_equal_the_matrix_product():
    """`controller.matvec` (elementwise forward, broadcast tangent): value, JVP and VJP equal
    those of m @ v, also under vmap inside a differentiated scan (where the primal of the
    JVP rule must batch like the function's)."""
    from jaxhydro.controller import matvec

    rng = np.random.default_rng(0)
    m, v, dm, dv = (jnp.asarray(rng.normal(size=s)) for s in ((3, 9), (9,), (3, 9), (9,)))
    np.testing.assert_allclose(matvec(m, v), m @ v, rtol=1e-14)
    (out, tan), (ref, ref_tan) = jax.jvp(matvec, (m, v), (dm, dv)), jax.jvp(jnp.matmul, (m, v), (dm, dv))
    np.testing.assert_allclose(out, ref, rtol=1e-14)
    np.testing.assert_allclose(tan, ref_tan, rtol=1e-13)

    def rollout(mv, scale, x0):
        body = lambda x, _: (jnp.tanh(mv(scale * m[:, :3], x)), None)
        return jnp.sum(jax.lax.scan(body, x0, None, length=4)[0])

    x0 = jnp.asarray(rng.normal(size=(5, 3)))
    grad = lambda mv: jax.grad(lambda s: jnp.sum(jax.vmap(lambda x: rollout(mv, s, x))(x0)))(0.7)
    np.testing.assert_allclose(grad(matvec), grad(jnp.matmul), rtol=1e-12)
