"""Rigid-arm dynamics (docs/model.md 1): closed forms, invariants and energy balance."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import jaxhydro as jh
from jaxhydro import arm as arm_lib

D1, IZZ1, M2, L2, LC2, M3, L3, LC3 = 0.5, 0.6, 12.0, 0.6, 0.3, 8.0, 0.5, 0.25


def closed_form_mass(q, xi):
    """docs/model.md 1's closed form for the default arm."""
    i2, i3 = M2 * L2**2 / 12, M3 * L3**2 / 12
    q2, q3 = q[1], q[2]
    q23 = q2 + q3
    r3 = L2 * jnp.cos(q2) + LC3 * jnp.cos(q23)
    rt = L2 * jnp.cos(q2) + L3 * jnp.cos(q23)
    m11 = IZZ1 + (M2 * LC2**2 + i2) * jnp.cos(q2) ** 2 + M3 * r3**2 + i3 * jnp.cos(q23) ** 2
    m11 = m11 + xi * rt**2
    m22 = M2 * LC2**2 + i2 + M3 * (L2**2 + LC3**2 + 2 * L2 * LC3 * jnp.cos(q3)) + i3
    m22 = m22 + xi * (L2**2 + L3**2 + 2 * L2 * L3 * jnp.cos(q3))
    m23 = M3 * (LC3**2 + L2 * LC3 * jnp.cos(q3)) + i3 + xi * (L3**2 + L2 * L3 * jnp.cos(q3))
    m33 = M3 * LC3**2 + i3 + xi * L3**2
    z = jnp.zeros_like(m11)
    return jnp.array([[m11, z, z], [z, m22, m23], [z, m23, m33]])


def closed_form_potential(q, xi):
    q2, q23 = q[1], q[1] + q[2]
    return 9.81 * (
        M2 * (D1 + LC2 * jnp.sin(q2))
        + M3 * (D1 + L2 * jnp.sin(q2) + LC3 * jnp.sin(q23))
        + xi * (D1 + L2 * jnp.sin(q2) + L3 * jnp.sin(q23))
    )


def test_mass_matrix_matches_closed_form(rng):
    # at 20 random states and payloads, one compiled program (vmapped): eager, op by op, it took 10 s
    q = jnp.asarray(rng.uniform(-np.pi, np.pi, (20, 3)))
    xi = jnp.asarray(rng.uniform(0, 10, 20))
    m = jax.jit(jax.vmap(lambda q, xi: jh.mass_matrix(jh.default_plant(payload=xi), q)))(q, xi)
    ref = jax.vmap(closed_form_mass)(q, xi)
    np.testing.assert_allclose(m, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_gravity_is_gradient_of_closed_form_potential(rng):
    q = jnp.asarray(rng.uniform(-np.pi, np.pi, (10, 3)))
    xi = jnp.asarray(rng.uniform(0, 10, 10))
    g = jax.jit(jax.vmap(lambda q, xi: jh.gravity(jh.default_plant(payload=xi), q)))(q, xi)
    ref = jax.vmap(jax.grad(closed_form_potential))(q, xi)
    np.testing.assert_allclose(g, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_mass_matrix_spd_and_skew_symmetry(rng, plant10):
    arm = plant10.arm

    @jax.jit
    def quantities(q, qd):
        m = arm_lib.mass_matrix(arm, q)
        mdot = jax.jvp(lambda q_: arm_lib.mass_matrix(arm, q_), (q,), (qd,))[1]
        c = arm_lib.coriolis_matrix(arm, q, qd)
        # D = C q' is the Lagrangian one: d/dt dL/dqd - dL/dq without gravity
        lagrange = jax.jvp(lambda q_: arm_lib.mass_matrix(arm, q_) @ qd, (q,), (qd,))[1] - jax.grad(
            lambda q_: arm_lib.kinetic_energy(arm, q_, qd)
        )(q)
        return m, mdot, c, lagrange

    for _ in range(10):
        q = jnp.asarray(rng.uniform(-np.pi, np.pi, 3))
        qd = jnp.asarray(rng.normal(size=3))
        m, mdot, c, lagrange = quantities(q, qd)
        assert np.allclose(m, m.T, rtol=0, atol=1e-14)
        assert np.linalg.eigvalsh(np.asarray(m)).min() > 0
        s = mdot - 2 * c
        np.testing.assert_allclose(s, -s.T, atol=1e-12 * np.abs(mdot).max())
        np.testing.assert_allclose(c @ qd, lagrange, rtol=1e-12, atol=1e-12)


def test_newton_euler_equals_lagrangian_construction(rng, plant10):
    """Two ways to the same dynamics: the recursion (hot path) against the
    kinetic/potential-energy construction of docs/model.md 1."""
    arm, grav = plant10.arm, plant10.gravity

    @jax.jit
    @jax.vmap
    def both(q, qd, qdd):
        m_e = arm_lib.mass_matrix_from_energy(arm, q)
        c_e = arm_lib.coriolis_matrix(arm, q, qd) @ qd
        g_e = jax.grad(arm_lib.potential_energy, argnums=1)(arm, q, grav)
        recursion = (arm_lib.mass_matrix(arm, q), arm_lib.coriolis(arm, q, qd), arm_lib.gravity_torque(arm, q, grav),
                     arm_lib.inverse_dynamics(arm, q, qd, qdd, grav))  # fmt: skip
        return recursion, (m_e, c_e, g_e, m_e @ qdd + c_e + g_e)

    # 10 random states, one compiled program
    (m, c, g, t), (m_e, c_e, g_e, t_e) = both(*(jnp.asarray(rng.normal(size=(10, 3))) for _ in range(3)))
    np.testing.assert_allclose(m, m_e, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(c, c_e, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(g, g_e, rtol=1e-12, atol=1e-11)
    np.testing.assert_allclose(t, t_e, rtol=1e-11, atol=1e-11)


def _arm_forward_dynamics(plant, torque_fn):
    arm, g = plant.arm, plant.gravity
    n = arm.n_joints

    def rhs(t, y, args):
        q, qd = y[:n], y[n : 2 * n]
        tau = torque_fn(t)
        m = arm_lib.mass_matrix(arm, q)
        bias = arm_lib.coriolis(arm, q, qd) + arm_lib.gravity_torque(arm, q, g)
        qdd = jnp.linalg.solve(m, tau - bias)
        return jnp.concatenate([qd, qdd, (qd @ tau)[None]])  # last: work done

    return rhs


def test_power_balance_along_simulated_motion(plant10):
    """E(t) - E(0) = integral of q' . T dt for the arm alone (energy + work)."""
    arm, g = plant10.arm, plant10.gravity
    torque_fn = lambda t: jnp.array([3.0 * jnp.sin(2 * t), 60 + 20 * jnp.cos(3 * t), 10 * jnp.sin(t)])
    y0 = jnp.array([-0.8, -1.5, -0.5, 0.5, 0.2, -0.3, 0.0])
    ts = jnp.linspace(0, 1.0, 11)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(jax.jit(_arm_forward_dynamics(plant10, torque_fn))),  # traced once (test_plant._solve)
        diffrax.Tsit5(), 0.0, 1.0, 1e-3, y0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12),
        max_steps=100_000,
    )  # fmt: skip
    ys = sol.ys
    energy = jax.vmap(
        lambda y: arm_lib.kinetic_energy(arm, y[:3], y[3:6]) + arm_lib.potential_energy(arm, y[:3], g)
    )(ys)
    work = ys[:, -1]
    scale = np.abs(np.asarray(work)).max()
    assert scale > 1.0  # a real exchange of energy happened
    np.testing.assert_allclose(energy - energy[0], work, atol=1e-9 * scale)
    # and pointwise: dE/dt = q' . T
    y = ys[5]
    qdd = _arm_forward_dynamics(plant10, torque_fn)(ts[5], y, None)[3:6]
    e_fn = lambda q, qd: arm_lib.kinetic_energy(arm, q, qd) + arm_lib.potential_energy(arm, q, g)
    edot = jax.jvp(e_fn, (y[:3], y[3:6]), (y[3:6], qdd))[1]
    np.testing.assert_allclose(edot, y[3:6] @ torque_fn(ts[5]), rtol=1e-12)


def test_torque_rate_matches_time_derivative(plant10):
    """Tdot = M q''' + h (15) against d/dt T(q(t)) by autodiff in time and by FD."""
    arm, g = plant10.arm, plant10.gravity
    amp = jnp.array([0.7, 0.4, 0.9])
    om = jnp.array([1.3, 2.1, 3.0])
    traj = lambda t: jnp.array([-0.3, 0.2, 0.5]) + amp * jnp.sin(om * t)
    d = lambda f: (lambda t: jax.jvp(f, (t,), (1.0,))[1])
    q, qd, qdd, qddd = traj, d(traj), d(d(traj)), d(d(d(traj)))
    torque = lambda t: arm_lib.inverse_dynamics(arm, q(t), qd(t), qdd(t), g)
    eps = 1e-5

    @jax.vmap  # eagerly: compiling the third derivative costs more than it saves
    def rates(t):
        tdot = arm_lib.torque_rate(arm, q(t), qd(t), qdd(t), qddd(t), g)
        return tdot, d(torque)(t), (torque(t + eps) - torque(t - eps)) / (2 * eps)

    tdot, by_autodiff, fd = rates(jnp.array([0.1, 0.7, 1.9]))
    np.testing.assert_allclose(tdot, by_autodiff, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(tdot, fd, rtol=1e-7, atol=1e-7)


def test_user_defined_planar_two_link_arm():
    """A 2-DOF planar arm in a few lines, against the textbook mass matrix."""
    m1, m2, l1, lc1, lc2, i1, i2 = 3.0, 2.0, 0.7, 0.35, 0.25, 0.1, 0.05
    y_axis = jnp.array([0.0, 1.0, 0.0])
    arm = jh.Arm(
        joint_origin=[[0, 0, 0], [l1, 0, 0]],
        joint_rotation=[np.eye(3)] * 2,
        joint_axis=[y_axis, y_axis],
        link_mass=[m1, m2],
        link_com=[[lc1, 0, 0], [lc2, 0, 0]],
        link_inertia=[np.diag([0, i1, i1]), np.diag([0, i2, i2])],
        tool=[0.5, 0, 0],
        payload=0.0,
    )
    q = jnp.array([0.4, -1.1])
    c2 = np.cos(q[1])
    m11 = m1 * lc1**2 + i1 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i2
    m12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
    m22 = m2 * lc2**2 + i2
    np.testing.assert_allclose(
        arm_lib.mass_matrix(arm, q), [[m11, m12], [m12, m22]], rtol=1e-12
    )
    plant = jh.Plant(
        arm=arm, actuators=jh.Actuators.uniform(2), gravity=[0, 0, -9.81], u_max=10.0
    )
    x = jnp.array([4.0, 0.1, 0.0, -11.0, 0.0, 0.2])
    xdot = jh.plant_rhs(plant, x, jnp.array([0.5, -0.5]))
    assert xdot.shape == (6,) and np.all(np.isfinite(xdot))


def test_mass_matrix_vmaps_over_payloads(plant0):
    q = jnp.array([0.1, 0.2, 0.3])
    payloads = jnp.linspace(0, 10, 7)
    ms = jax.vmap(lambda xi: jh.mass_matrix(plant0.with_payload(xi), q))(payloads)
    for xi, m in zip(payloads, ms):
        np.testing.assert_allclose(m, closed_form_mass(q, xi), rtol=1e-12, atol=1e-12)
    # dM/dxi is the payload's own contribution J_tool^T J_tool
    dm = jax.jacfwd(lambda xi: jh.mass_matrix(plant0.with_payload(xi), q))(2.0)
    np.testing.assert_allclose(dm, closed_form_mass(q, 1.0) - closed_form_mass(q, 0.0), atol=1e-12)
