"""The integrated plant (docs/model.md 2-4): two forms agree, the valve law is safe,
every parameter is a differentiable leaf, and the nominal model is the plant's
exact linearisation where the dropped terms vanish."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxhydro as jh
from jaxhydro.kernels.arm import ArmSpec
from jaxhydro.kernels.plant import PlantKernel
from jaxhydro.nominal import nominal_input_rows

Q0 = jnp.array([-0.8, -1.5, -0.5])
_PLANT = jh.default_plant()
_SPEC = ArmSpec.from_arm(_PLANT.arm, _PLANT.gravity)


def kernel_rhs(plant, x, u):
    """Xdot of (16) from the fast kernel the rollout integrates (held to plant_rhs elsewhere)."""
    return jnp.stack(PlantKernel.build(plant, _SPEC).rhs(tuple(x), tuple(u)))


# one compiled gradient of the plant with respect to every parameter, shared by the tests
# (the kernel's: it is what the rollout differentiates, and it compiles in seconds)
GRAD_PARAMS = eqx.filter_jit(eqx.filter_grad(lambda p, x, u: jnp.sum(kernel_rhs(p, x, u) ** 2)))
# the reference right-hand side, compiled once for the file (eagerly, op by op, each call took a second)
RHS = jax.jit(jh.plant_rhs)


def rest_state(plant, q):
    thm = q / plant.n_g
    return jnp.stack([thm, jnp.zeros(3), jnp.zeros(3)], -1).reshape(-1)


def input_signal(t):
    return jnp.array([0.8 * jnp.sin(2 * jnp.pi * t), -0.5 * jnp.cos(3 * t), 0.3 + 0.4 * jnp.sin(5 * t)])


def _solve(rhs, y0, ts):
    # rhs jitted: diffrax traces its vector field several times, and each trace after the
    # first finds this one traced (JAX's cache: the test's tracing ~8 s -> ~4 s)
    return diffrax.diffeqsolve(
        diffrax.ODETerm(jax.jit(rhs)), diffrax.Dopri8(), ts[0], ts[-1], 1e-4, y0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12),
        max_steps=200_000,
    ).ys  # fmt: skip


def test_physical_and_integrated_forms_agree(plant10):
    """(thm, thm', P_L) physical ODEs vs the third-order form (16), same input, 1 s."""
    plant = plant10
    n = 3
    thm0 = Q0 / plant.n_g
    thm_d0 = jnp.array([1.0, -2.0, 3.0])
    p0 = jnp.array([0.5e6, 2.0e6, 1.0e6])  # Pa
    y0 = jnp.stack([thm0, thm_d0, p0], -1).reshape(-1)
    # consistent initial motor acceleration of the integrated form
    thm_dd0 = plant.physical_rhs(y0, input_signal(0.0)).reshape(n, 3)[:, 1]
    x0 = jnp.stack([thm0, thm_d0, thm_dd0], -1).reshape(-1)
    ts = jnp.linspace(0.0, 1.0, 101)
    # both forms in one solve (one compiled solver), each with its own state; the integrated
    # form on the kernel (equal to Plant.rhs to 1e-12, test_kernels; it compiles faster)
    both = lambda t, yx, a: (plant.physical_rhs(yx[0], input_signal(t)), kernel_rhs(plant, yx[1], input_signal(t)))
    ys, xs = (z.reshape(-1, n, 3) for z in _solve(both, (y0, x0), ts))
    for k in (0, 1):  # motor angle, velocity
        scale = np.abs(ys[:, :, k]).max(axis=0)
        np.testing.assert_allclose(xs[:, :, k] / scale, ys[:, :, k] / scale, atol=1e-8)
    # the load pressure recovered from the integrated state equals the physical P_L
    p_rec = jax.vmap(plant.load_pressure)(xs.reshape(len(ts), -1))
    scale = np.abs(ys[:, :, 2]).max(axis=0)
    np.testing.assert_allclose(p_rec / scale, ys[:, :, 2] / scale, atol=1e-8)
    assert np.abs(ys[-1, :, 0] - thm0).max() > 1.0  # the arm really moved


def test_valve_law_never_nan(plant0):
    x = rest_state(plant0, Q0)
    p_l = plant0.load_pressure(x)
    # drive every joint's load pressure to +-2 Ps through the motor acceleration state
    dm, jm = plant0.actuators.Dm, plant0.actuators.Jm
    rhs = RHS
    # the Jacobian of the right-hand side the rollout differentiates (the kernel's; the
    # reference valve law's derivative is checked at the end)
    jac = jax.jit(jax.jacfwd(kernel_rhs, argnums=(1, 2)))
    for target in (2.0, -2.0, 1.0, 0.999999):
        thm_dd = (target * plant0.actuators.Ps - p_l) * dm / jm
        xs = x.reshape(3, 3).at[:, 2].set(thm_dd).reshape(-1)
        p_new = plant0.load_pressure(xs)
        assert np.all(np.abs(p_new) >= 0.99 * plant0.actuators.Ps) or abs(target) < 1.5
        for u in (jnp.zeros(3), jnp.array([1.0, -1.0, 5.0]), jnp.array([-20.0, 0.0, 20.0])):
            assert np.all(np.isfinite(rhs(plant0, xs, u)))
            gx, gu = jac(plant0, xs, u)
            assert np.all(np.isfinite(gx)) and np.all(np.isfinite(gu))
            gp = GRAD_PARAMS(plant0, xs, u)
            assert all(np.all(np.isfinite(ell)) for ell in jax.tree_util.tree_leaves(gp))
    # beyond supply, opening the valve towards the high side gives zero flow
    act = plant0.actuators
    p_hi = 1.5 * act.Ps
    assert np.all(act.flow_gain(p_hi, jnp.ones(3)) == 0)
    assert np.all(act.flow_gain(p_hi, -jnp.ones(3)) > 0)
    assert np.all(jax.grad(lambda p: act.flow_gain(p, 1.0).sum())(p_hi) == 0)


def test_flow_gain_is_the_orifice_law(plant0):
    act = plant0.actuators
    p, u = jnp.array([3e6, -4e6, 1e6]), jnp.array([2.0, 2.0, -3.0])
    want = act.Cd * act.w * jnp.sqrt((act.Ps - p * jnp.sign(u)) / act.rho)
    np.testing.assert_allclose(act.flow_gain(p, u), want, rtol=1e-14)
    # and the valve limit: inputs beyond U_max act as U_max
    x = rest_state(plant0, Q0)
    np.testing.assert_allclose(
        RHS(plant0, x, jnp.array([50.0, -50.0, 3.0])), RHS(plant0, x, jnp.array([10.0, -10.0, 3.0])), rtol=1e-14
    )
    unlimited = jh.default_plant(U_max=jnp.inf)
    assert not np.allclose(RHS(unlimited, x, jnp.array([50.0, 0, 0])), RHS(unlimited, x, jnp.array([10.0, 0, 0])))


def test_vmap_over_payloads_and_grad_wrt_every_parameter(plant0):
    x = rest_state(plant0, Q0).at[1::3].set(jnp.array([2.0, -1.0, 0.5]))
    u = jnp.array([1.0, -0.5, 2.0])
    payloads = jnp.linspace(0.0, 10.0, 5)
    xdots = jax.jit(jax.vmap(lambda xi: jh.plant_rhs(plant0.with_payload(xi), x, u)))(payloads)
    assert xdots.shape == (5, 9) and np.all(np.isfinite(xdots))
    for xi, xd in zip(payloads, xdots):  # same as one at a time
        np.testing.assert_allclose(xd, RHS(jh.default_plant(payload=float(xi)), x, u), rtol=1e-12)
    assert not np.allclose(xdots[0], xdots[-1])  # payload matters
    grads = GRAD_PARAMS(plant0, x, u)
    leaves = jax.tree_util.tree_leaves_with_path(grads)
    assert len(leaves) >= 20
    for path, g in leaves:
        assert np.all(np.isfinite(g)), path
    # a gradient against central differences, for the bulk modulus of joint 2
    f = jax.jit(lambda b: jnp.sum(kernel_rhs(jh.default_plant(beta_e=jnp.array([1e9, b, 1e9])), x, u)))
    g = jax.jit(jax.grad(f))(1e9)
    fd = (f(1e9 * (1 + 1e-6)) - f(1e9 * (1 - 1e-6))) / (2e3)
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_nominal_model_is_exact_linearisation_where_dropped_terms_vanish():
    """With gravity, leakage and spring nonlinearity off, (A_bar_r, B_bar_r) is the
    Jacobian of the motor jerk at rest (T = h = nu = 0 there)."""
    plant = jh.default_plant(payload=4.0, g=0.0, Kt=0.0, Gn=0.0)
    q_bar = jnp.array([0.1, -0.65, 0.35])
    x = rest_state(plant, q_bar)
    # the motor jerk's Jacobian on the kernel (equal to Plant.motor_jerk to 1e-12, test_kernels;
    # eagerly through the array recursion it took 11 s)
    jx, ju = jax.jit(jax.jacfwd(lambda x, u: kernel_rhs(plant, x, u)[2::3], argnums=(0, 1)))(x, jnp.zeros(3))
    a_r, b_r = nominal_input_rows(plant, q_bar, payload=4.0)
    np.testing.assert_allclose(jx, a_r, rtol=1e-10, atol=1e-10 * np.abs(a_r).max())
    np.testing.assert_allclose(ju, b_r, rtol=1e-10, atol=1e-10 * np.abs(b_r).max())
    a_bar, b_bar = jh.nominal_model(plant, q_bar, 4.0)
    assert a_bar.shape == (9, 9) and b_bar.shape == (9, 3)
    np.testing.assert_allclose(a_bar[0, 1], 1.0)
    np.testing.assert_allclose(a_bar[2::3], a_r)
    # the fastest nominal mode of the default plant is the hydraulic one, ~350 rad/s
    a0, _ = jh.nominal_model(jh.default_plant(), (Q0 + jnp.array([1.0, 0.2, 1.2])) / 2, 0.0)
    assert 300 < np.abs(np.linalg.eigvals(np.asarray(a0))).max() < 400


def test_load_pressure_balances_gravity_at_rest(plant10):
    """At rest, Dm P_L = G thm + G Gn thm^3 + n_g g(q): the motor holds the arm."""
    x = rest_state(plant10, Q0)
    act = plant10.actuators
    thm = Q0 / act.n_g
    want = (act.G * thm + act.G * act.Gn * thm**3 + act.n_g * jh.gravity(plant10, Q0)) / act.Dm
    np.testing.assert_allclose(jh.load_pressure(plant10, x), want, rtol=1e-12)
