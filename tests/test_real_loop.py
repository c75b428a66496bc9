"""The real loop (docs/model.md 9): valve dynamics, shaft friction, sensors with
estimators and a delay. The fast kernel and the reference path agree on a loop with all
of them, the paper's ideal loop is unchanged, the spool and friction models are the
physics they claim, gradients and noise keys behave, bad input is refused by name before
anything compiles, and a study's parameters reach the parts they name.

The file is compile-bound (each new rollout configuration costs seconds of XLA): its
rollouts share four configurations, each compiled once and run by several tests."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro.kernels.arm import ArmSpec
from jaxhydro.kernels.plant import PlantKernel
from jaxhydro.studies import parameters
from jaxhydro.valve import MAX_STEP_PHASE, substeps_for

REF = jh.CycloidalReference(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)
DT = 2e-4  # s: a 90 Hz spool is resolved by one RK4 step a period (omega_v DT <= 0.125)
T_SHORT = 0.05  # s, 250 periods
OMEGA_1 = 2 * np.pi * 90.0  # rad/s, the first-order spool's bandwidth
SPEC = ArmSpec.from_arm(jh.default_plant().arm, jh.default_plant().gravity)  # the arm's geometry, for the kernel
FRICTION = jh.Friction(coulomb=[0.4, 0.6, 0.3], viscous=2e-3, stribeck=0.3, stribeck_speed=0.5, speed_scale=0.05)


@pytest.fixture(scope="module")
def pismc(plant0):
    return jh.PISMC.design(plant0, REF)


def first_order_plant(omega=OMEGA_1):
    return jh.default_plant(10.0, valve=jh.FirstOrderValve(omega))


def real_plant():
    """A second-order spool per joint, shaft friction with a Stribeck term, noisy sensors."""
    valve = jh.SecondOrderValve(omega_v=jnp.array([400.0, 500.0, 600.0]), zeta_v=jnp.array([0.5, 0.7, 0.9]))
    sensors = jh.Sensors(angle_noise=2e-6, pressure_noise=1e4)
    return jh.default_plant(10.0, valve=valve, friction=FRICTION, sensors=sensors)


ESTIMATOR = jh.FilteredDifference(250.0)  # Hz


def _max(a):
    """max |a| (on the host: eager JAX would compile a program per shape)."""
    return float(np.max(np.abs(np.asarray(a))))


def _gap(a, b):
    """max |a - b|."""
    return _max(np.asarray(a) - np.asarray(b))


def _assert_paths_agree(fast, ref):
    """q to 1e-10 rad, P_L to 1e-10 of its peak, the commands to 1e-10 V (measured: q
    equal, P_L to 3e-15 of its peak, U to 3e-17 V)."""
    for field, atol in (("q", 1e-10), ("load_pressure", 1e-10 * _max(ref.load_pressure)), ("u", 1e-10)):
        np.testing.assert_allclose(getattr(fast, field), getattr(ref, field), rtol=0, atol=atol, err_msg=field)
    assert int(fast.status) == int(ref.status) == jh.Status.FINISHED


# --- 1. the fast kernel and the reference path ------------------------------------------
# one configuration with every part of the real loop at once (each reference program costs
# seconds of compile time): the spool states of two per joint (whose per-joint parameters
# and interleaved states are what the two paths lay out differently), friction, noisy
# sensors through an estimator, and a delay
REAL_LOOP = dict(estimator=ESTIMATOR, key=jax.random.key(7), delay=1)


@pytest.fixture(scope="module")
def real_runs(pismc):
    """(fast, reference) runs of `real_plant` over T_SHORT."""
    kw = dict(check_capacity=False, **REAL_LOOP)
    return tuple(jh.simulate(real_plant(), pismc, REF, T_SHORT, DT, kernel=k, **kw) for k in ("fast", "reference"))


def test_fast_kernel_and_reference_path_agree_on_the_real_loop(real_runs):
    """The scalar kernel (spool states in the state tuple, per-joint valve parameters picked
    joint by joint) and the array path (`Plant.opening_rhs` and the spools as a second
    state under diffrax's RK4), each with its own sensors-estimator-delay bookkeeping, over
    250 periods (the noise makes the commands rough: the summary flags chattering)."""
    fast, ref = real_runs
    _assert_paths_agree(fast, ref)
    assert _max(ref.u) > 0.1  # the valves are really driven
    np.testing.assert_array_equal(fast.u[0], 0.0)  # nothing computed yet reaches the valve
    assert _max(fast.u[1]) > 0


def test_each_part_of_the_real_loop_moves_it(real_runs, pismc):
    """What the agreement is worth: a study's change to the spool or the friction (applied
    as a study applies it, `parameters.apply`, in the same compiled program: slower spools
    keep the default substeps at 1) moves the run by far more than the two paths differ."""
    base = real_runs[0]
    for change in ({"omega_v": [300.0, 350.0, 450.0]}, {"zeta_v": [0.9, 1.0, 1.2]}, {"coulomb": [0.8, 1.2, 0.6]}):
        plant = parameters.apply(real_plant(), {k: jnp.asarray(v) for k, v in change.items()})
        run = jh.simulate(plant, pismc, REF, T_SHORT, DT, check_capacity=False, **REAL_LOOP)
        assert _gap(run.q, base.q) > 1e-7, change


# --- 2. the ideal defaults -----------------------------------------------------------------
# both tests of the ideal loop run one configuration: a control period of 0.1 us, so that
# its one RK4 step resolves a 1e7 rad/s spool (omega_v h = 1), for 1 ms, from off the
# reference (motor rad), so that the loop acts at once
THM_START = np.asarray(REF.q_start) / np.asarray(jh.default_plant().n_g)
X0_OFF = np.stack([THM_START, np.zeros(3), np.zeros(3)], -1).reshape(-1)  # Xd(0): at rest at q_start
X0_OFF += [0.05, 0, 0, -0.05, 0, 0, 0.03, 0, 0]
FINE = dict(t_final=1e-3, dt=1e-7, substeps=1, save_every=100, x0=X0_OFF, check_capacity=False)


@pytest.fixture(scope="module")
def ideal_fine(pismc):
    return jh.simulate(jh.default_plant(10.0), pismc, REF, **FINE)


def test_the_ideal_valve_is_the_default_bit_for_bit(pismc, ideal_fine):
    """The paper's loop with every real-loop option given as its default (the static valve,
    the exact state, no delay) is the default loop, bit for bit."""
    explicit = jh.default_plant(10.0, valve=jh.IdealValve(), friction=None, sensors=None)
    assert jax.tree_util.tree_structure(explicit) == jax.tree_util.tree_structure(jh.default_plant(10.0))
    run = jh.simulate(explicit, pismc, REF, **FINE, delay=0, estimator=jh.ExactState(), key=jax.random.key(3))
    for field in ("x", "u", "load_pressure", "sigma"):
        np.testing.assert_array_equal(getattr(run, field), getattr(ideal_fine, field), err_msg=field)
    assert int(run.status) == jh.Status.FINISHED and _max(run.u) > 0.05


def test_a_fast_first_order_spool_converges_to_the_ideal_valve(pismc, ideal_fine):
    """omega_v -> inf: the motion's gap to the ideal valve's falls like 1 / omega_v (both
    loops take the same RK4 steps, so the gap is the spool's alone). Measured at 1e7 rad/s:
    3.9e-11 rad and 4.9e-6 of the peak load pressure."""
    gaps = []
    for omega in (1e5, 1e6, 1e7):
        r = jh.simulate(first_order_plant(omega), pismc, REF, **FINE)
        gaps.append((_gap(r.q, ideal_fine.q), _gap(r.load_pressure, ideal_fine.load_pressure)))
    (q5, p5), (q6, p6), (q7, p7) = gaps
    assert q7 < 2e-10 and p7 < 2e-5 * _max(ideal_fine.load_pressure), gaps
    for coarse, fine in ((q5, q6), (q6, q7), (p5, p6), (p6, p7)):
        assert 8 < coarse / fine < 12, gaps  # first order in 1 / omega_v


# --- 3. friction -----------------------------------------------------------------------------
def kernel_rhs(plant, x, u):
    """Xdot of (16) on the fast kernel, the right-hand side the rollout integrates (held to
    `Plant.rhs` with this friction by the rollouts' agreement above, to 1e-10)."""
    return jnp.stack(PlantKernel.build(plant, SPEC).rhs(tuple(x), tuple(u)))


def kernel_load_pressure(plant, x):
    return jnp.stack(PlantKernel.build(plant, SPEC).terms(tuple(x))[3])


OPEN_LOOP_U = np.array([-0.2, 0.2, 0.3])  # V: reverses the first two shafts
OPEN_LOOP_TS = np.linspace(0.0, 0.02, 6)


def friction_plant():
    return jh.default_plant(10.0, friction=FRICTION)


def open_loop_start(plant):
    thm0 = np.array([-0.8, -1.5, -0.5]) / np.asarray(plant.n_g)
    return np.stack([thm0, [1.0, -1.0, 1.0], [-50.0, 50.0, 0.0]], -1).reshape(-1)


@eqx.filter_jit
def _open_loop_rates(t, s, plant):
    return plant.physical_rhs(s[0], OPEN_LOOP_U), kernel_rhs(plant, s[1], OPEN_LOOP_U)


@eqx.filter_jit
def _open_loop(plant, x0):
    """Both forms from the third-order state x0 under the fixed input: (physical states,
    third-order states, the P_L recovered from the latter, the friction torque as a
    pressure), each at OPEN_LOOP_TS, per joint."""
    n = plant.n_joints
    p_load = lambda x: kernel_load_pressure(plant, x)
    y0 = jnp.stack([x0[0::3], x0[1::3], p_load(x0)], -1).reshape(-1)  # the same state, in P_L
    ts = jnp.asarray(OPEN_LOOP_TS)
    ys, xs = diffrax.diffeqsolve(
        diffrax.ODETerm(_open_loop_rates), diffrax.Tsit5(), ts[0], ts[-1], 1e-6, (y0, x0), args=plant,
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-11),
        max_steps=100_000,
    ).ys  # fmt: skip
    friction_pa = jax.vmap(plant.actuators.friction.torque)(ys[:, 1::3]) / plant.actuators.Dm
    return ys.reshape(len(ts), n, 3), xs.reshape(len(ts), n, 3), jax.vmap(p_load)(xs), friction_pa


def test_friction_in_the_third_order_and_the_physical_forms_agree():
    """Open loop under a fixed input for 20 ms, from the same state: the third-order form
    (16) (states thm, thm', thm'') and `Plant.physical_rhs` (thm, thm', P_L), with
    friction, in one adaptive solve (Tsit5, rtol = atol = 1e-11). The input reverses two
    shafts, so their speeds pass through zero, where the smoothed Coulomb and the
    Stribeck torques change fastest."""
    plant = friction_plant()
    ys, xs, p_rec, friction_pa = _open_loop(plant, open_loop_start(plant))
    # measured: 9e-14 rad, 5e-12 and 4e-11 of the peaks (the solves' own errors)
    np.testing.assert_allclose(xs[:, :, 0], ys[:, :, 0], rtol=0, atol=1e-10)  # motor rad
    np.testing.assert_allclose(xs[:, :, 1], ys[:, :, 1], rtol=0, atol=1e-10 * _max(ys[:, :, 1]))
    np.testing.assert_allclose(p_rec, ys[:, :, 2], rtol=0, atol=1e-9 * _max(ys[:, :, 2]))
    assert _max(ys[:, :, 2]) < float(plant.actuators.Ps[0])  # within the supply throughout
    reversed_ = np.sign(np.asarray(ys[0, :, 1])) != np.sign(np.asarray(ys[-1, :, 1]))
    np.testing.assert_array_equal(reversed_, [True, True, False])
    assert _max(friction_pa) > 1e6 * 1e-9 * _max(ys[:, :, 2])  # friction's share of P_L: far beyond the agreement


@eqx.filter_jit
def _friction_checks(friction, speeds, plants, xs, us):
    """F(-v) and F(v); and Xdot and P_L on the kernel of each plant at each (x, u)."""
    torques = jax.vmap(friction.torque)(-speeds), jax.vmap(friction.torque)(speeds)

    def rows(p, x, u):
        kern = PlantKernel.build(p, SPEC)
        terms = kern.terms(tuple(x))
        return jnp.stack(kern.xdot(tuple(x), tuple(u), terms)), jnp.stack(terms[3])

    return torques, [jax.vmap(lambda x, u: rows(p, x, u))(xs, us) for p in plants]


def test_friction_torque_is_odd_and_viscous_friction_is_motor_damping():
    """F(-v) = -F(v), opposing the motion, the Stribeck excess fading with speed; and
    Coulomb 0, viscous b is the motors' damping Bm + b, in the rates and in P_L."""
    rng = np.random.default_rng(3)
    speeds = np.linspace(0.0, 3.0, 31)[:, None] * np.ones(3)
    xs, us = rng.normal(size=(8, 9)) * np.tile([5.0, 2.0, 50.0], 3), rng.uniform(-3, 3, size=(8, 3))
    results = []
    for b in (3e-3, 6e-3):
        plants = (jh.default_plant(10.0, friction=jh.Friction(viscous=b)),
                  jh.default_plant(10.0, Bm=jh.actuator.DEFAULT_ACTUATOR["Bm"] + b))  # fmt: skip
        (backward, forward), ((rate, p_l), (rate_bm, p_l_bm)) = _friction_checks(FRICTION, speeds, plants, xs, us)
        np.testing.assert_allclose(rate, rate_bm, rtol=1e-12, atol=1e-12 * _max(rate_bm))
        np.testing.assert_allclose(p_l, p_l_bm, rtol=1e-12, atol=1e-12 * _max(p_l_bm))
        results.append(rate)
    assert _gap(results[1], results[0]) > 1e-6 * _max(results[0])  # b matters
    np.testing.assert_allclose(backward, -forward, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(forward[0], 0.0)
    assert np.all(np.asarray(forward[1:]) > 0)  # it opposes the motion
    # the Stribeck excess: at 0.2 rad/s, above the Coulomb level plus its viscous part; at 3 rad/s, gone
    level = np.asarray(forward) - FRICTION.viscous * speeds
    coulomb = np.asarray(FRICTION.coulomb)
    assert np.all(level[2] > coulomb + 0.5 * np.asarray(FRICTION.stribeck))
    np.testing.assert_allclose(level[-1], coulomb, rtol=1e-6)


# --- 4. the valve models -----------------------------------------------------------------------
@eqx.filter_jit
def _spool_response(valve, u, h, n_steps):
    """u_v at t = 0, h, ..., n h under the held command u: RK4 on `valve.rate` alone."""

    def step(z, _):
        def rate(z):
            return valve.rate(z, u)

        k1 = rate(z)
        k2 = rate(tuple(a + 0.5 * h * b for a, b in zip(z, k1)))
        k3 = rate(tuple(a + 0.5 * h * b for a, b in zip(z, k2)))
        k4 = rate(tuple(a + h * b for a, b in zip(z, k3)))
        z = tuple(a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(z, k1, k2, k3, k4))
        return z, valve.opening(z, u)

    z0 = valve.initial_state(u)
    _, out = jax.lax.scan(step, z0, None, length=n_steps)
    return jnp.concatenate([valve.opening(z0, u)[None], out])


def test_a_first_order_spool_follows_the_exponential():
    omega, u = np.array([300.0, 1000.0, 2000.0]), np.array([2.0, -1.0, 0.5])
    h, n = 5e-6, 600
    t = np.arange(n + 1)[:, None] * h
    got = _spool_response(jh.FirstOrderValve(omega), u, h, n)
    np.testing.assert_allclose(got, u * (1 - np.exp(-omega * t)), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(got[0], 0.0)  # closed at rest


def test_a_second_order_spool_overshoots_only_when_underdamped():
    omega, u = np.array([300.0, 600.0, 900.0]), np.array([2.0, -1.5, 0.7])
    h, n = 1e-5, 3000  # 30 ms: more than 8 time constants of the slowest
    t = np.arange(n + 1)[:, None] * h
    response = lambda zeta: np.asarray(_spool_response(jh.SecondOrderValve(omega, np.array(zeta)), u, h, n))
    for zeta in ([1.0, 1.0, 1.0], [1.0, 1.5, 3.0]):
        got = response(zeta) / u  # in units of U
        assert got.max() <= 1 + 1e-12  # never past the command
        assert np.diff(got, axis=0).min() >= -1e-12  # monotone
        assert got[-1].min() > 0.75  # and on its way there
    critical = response([1.0, 1.0, 1.0])
    np.testing.assert_allclose(critical, u * (1 - (1 + omega * t) * np.exp(-omega * t)), rtol=0, atol=1e-9)
    under = response([0.3, 0.3, 0.3]) / u
    overshoot = float(np.exp(-np.pi * 0.3 / np.sqrt(1 - 0.3**2)))  # 37 %
    np.testing.assert_allclose(under.max(axis=0), 1 + overshoot, rtol=1e-4)


def test_substeps_resolve_the_spool():
    dt = 1e-3
    assert substeps_for(jh.IdealValve(), dt) == 1
    counts = []
    for omega in (10.0, 125.0, 126.0, 1e3, 1e4, 1e5):
        s = substeps_for(jh.FirstOrderValve(omega), dt)
        assert omega * dt / s <= MAX_STEP_PHASE and (s == 1 or omega * dt / (s - 1) > MAX_STEP_PHASE)
        counts.append(s)
    assert counts == sorted(counts) and counts[0] == counts[1] == 1 and counts[2] == 2 and counts[-1] == 800
    # the fastest joint sets the count, and half the period halves it
    assert substeps_for(jh.SecondOrderValve(jnp.array([100.0, 4e3, 2e3]), 0.7), dt) == 32
    assert substeps_for(jh.SecondOrderValve(4e3), dt / 2) == 16
    with pytest.raises(ValueError, match="substeps"):
        jax.jit(lambda w: substeps_for(jh.FirstOrderValve(w), dt))(300.0)


def test_a_traced_valve_needs_substeps_given(pismc):
    def run(w):
        return jh.simulate(first_order_plant(w), pismc, REF, T_SHORT, DT, check_capacity=False).q

    with pytest.raises(ValueError, match="substeps"):
        jax.jit(run)(OMEGA_1)


# --- 5. gradients ----------------------------------------------------------------------------------
def _tracking_loss(log_omega, coulomb, log_gamma, pismc):
    """The mean squared tracking error over 0.1 s (x 1e8) through a first-order spool,
    friction and a one-period delay, as a function of log omega_v, the Coulomb torque
    and log gamma_2."""
    friction = eqx.tree_at(lambda f: f.coulomb, FRICTION, jnp.broadcast_to(coulomb, (3,)))
    plant = jh.default_plant(10.0, valve=jh.FirstOrderValve(jnp.exp(log_omega)), friction=friction)
    ctrl = eqx.tree_at(lambda c: c.gammas, pismc, pismc.gammas.at[1].set(jnp.exp(log_gamma)))
    r = jh.simulate(plant, ctrl, REF, 0.1, DT, substeps=1, delay=1, check_capacity=False)
    return jnp.mean(r.error**2) * 1e8


LOSS_AND_GRAD = eqx.filter_jit(jax.value_and_grad(_tracking_loss, argnums=(0, 1, 2)))
GRAD_AT = (np.log(OMEGA_1), 0.5, np.log(1e5))


def test_gradients_through_valve_friction_and_delay_match_central_differences(pismc):
    """Reverse mode on the fast kernel, against central differences of the same compiled
    function (measured: 4e-7, 2e-11 and 5e-9 relative)."""
    x = tuple(jnp.asarray(a) for a in GRAD_AT)
    value, grads = LOSS_AND_GRAD(*x, pismc)
    assert np.isfinite(float(value)) and float(value) > 0
    for i, step in enumerate((1e-4, 1e-4, 1e-4)):
        shift = lambda s: [a + (s if j == i else 0.0) for j, a in enumerate(x)]
        fd = (LOSS_AND_GRAD(*shift(step), pismc)[0] - LOSS_AND_GRAD(*shift(-step), pismc)[0]) / (2 * step)
        assert abs(float(fd)) > 1e-6 * float(value), i  # the parameter matters
        np.testing.assert_allclose(grads[i], fd, rtol=1e-5, err_msg=f"argument {i}")


# --- 6. noise keys ------------------------------------------------------------------------------------
def test_the_noise_key_decides_the_run_and_vmaps(real_runs, pismc):
    plant = real_plant()
    kw = dict(REAL_LOOP, check_capacity=False)
    run = lambda k: jh.simulate(plant, pismc, REF, T_SHORT, DT, **dict(kw, key=k))
    same = real_runs[0]  # key(7), fast kernel
    again = run(jax.random.key(7))
    np.testing.assert_array_equal(again.x, same.x)
    keys = jax.random.split(jax.random.key(11), 3)
    singles = [run(k).q for k in keys]
    for a, b in zip(singles, singles[1:] + [same.q]):
        assert _gap(a, b) > 1e-7  # another key, another run (measured: 8e-6 rad and more)
    batch = jax.vmap(lambda k: run(k).q)(keys)
    assert batch.shape == (3,) + same.q.shape
    for i, single in enumerate(singles):
        np.testing.assert_allclose(batch[i], single, rtol=0, atol=1e-13)


# --- 7. bad input ---------------------------------------------------------------------------------------
@pytest.fixture
def compiles():
    """The XLA compilations made inside the test."""
    seen = []

    def listen(event, secs, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            seen.append(secs)

    jax.monitoring.register_event_duration_secs_listener(listen)
    yield seen
    jax.monitoring.unregister_event_duration_listener(listen)


def test_bad_real_loop_input_is_refused_by_name_before_compiling(pismc, compiles):
    cases = [
        (lambda: jh.FirstOrderValve(-10.0), ValueError, "omega_v"),
        (lambda: jh.FirstOrderValve(np.nan), ValueError, "omega_v"),
        (lambda: jh.SecondOrderValve(-10.0, 0.7), ValueError, "omega_v"),
        (lambda: jh.SecondOrderValve(300.0, -0.1), ValueError, "zeta_v"),
        (lambda: jh.SecondOrderValve(300.0, np.nan), ValueError, "zeta_v"),
        (lambda: jh.default_plant(valve=jh.FirstOrderValve([300.0, 400.0])), ValueError, r"omega_v .*\(3,\)"),
        (lambda: jh.default_plant(valve="fast"), TypeError, "valve must be a jaxhydro valve model"),
        (lambda: jh.default_plant(friction="coulomb"), TypeError, "friction must be"),
        (lambda: jh.Friction(coulomb=-1.0), ValueError, "coulomb"),
        (lambda: jh.Friction(speed_scale=0.0), ValueError, "speed_scale"),
        (lambda: jh.Sensors(angle_noise=-1e-6), ValueError, "angle_noise"),
        (lambda: jh.Sensors(pressure_noise=-1.0), ValueError, "pressure_noise"),
        (lambda: jh.Sensors(angle_resolution=-1e-3), ValueError, "angle_resolution"),
    ]
    plant = first_order_plant()
    sim = lambda **kw: (lambda: jh.simulate(plant, pismc, REF, T_SHORT, DT, **kw))
    for bad in (1.5, -1, True):
        cases.append((sim(delay=bad), ValueError, "delay must be a whole number"))
    cases.append((sim(mode="continuous"), ValueError, r"valve with dynamics \(FirstOrderValve\) needs mode='sampled'"))
    ideal, controllers = jh.default_plant(), {"pismc": pismc}
    for nominal, name in ((ideal, "omega_v"), (plant, "zeta_v"), (ideal, "coulomb"), (ideal, "angle_noise")):
        unc = jh.Uncertainty(**{name: jh.Uniform(0.9, 1.1, relative=True)})
        study = lambda p=nominal, u=unc: jh.monte_carlo(p, controllers, REF, u, 4, t_final=T_SHORT, progress=False)
        cases.append((study, ValueError, f"uncertainty on '{name}'.* has no {name}"))
    for make, kind, match in cases:
        with pytest.raises(kind, match=match):
            make()
    assert compiles == []


@pytest.mark.parametrize("estimator", ["levant", jh.Sensors()])
def test_an_estimator_that_is_not_one_is_refused_by_name(pismc, estimator):
    with pytest.raises(TypeError, match=r"estimator must be a jaxhydro estimator"):
        jh.simulate(first_order_plant(), pismc, REF, T_SHORT, DT, estimator=estimator, check_capacity=False)


def test_an_estimator_that_is_not_one_is_refused_before_the_capacity_check(pismc, monkeypatch):
    """The capacity check (`jaxhydro.capacity.check`) compiles a program per plant
    structure, so a setting refused after it is refused after compiling."""
    reached = []
    monkeypatch.setattr(jh.capacity, "check", lambda *args, **kw: reached.append(args))
    with pytest.raises(TypeError, match="estimator"):
        jh.simulate(first_order_plant(), pismc, REF, T_SHORT, DT, estimator="levant")
    assert reached == []


# --- 8. a study's parameters -------------------------------------------------------------------------------
def test_study_parameters_reach_the_valve_friction_and_sensors():
    plant = jh.default_plant(10.0, valve=jh.SecondOrderValve(500.0, 0.7), friction=FRICTION,
                             sensors=jh.Sensors(pressure_noise=1e4))  # fmt: skip
    np.testing.assert_array_equal(parameters.nominal(plant, "omega_v"), np.full(3, 500.0))
    np.testing.assert_array_equal(parameters.nominal(plant, "coulomb"), [0.4, 0.6, 0.3])
    np.testing.assert_array_equal(parameters.nominal(plant, "angle_noise"), np.zeros(3))
    new_values = {
        "omega_v": jnp.array([300.0, 400.0, 450.0]), "zeta_v": 0.9, "coulomb": jnp.array([0.1, 0.2, 0.3]),
        "pressure_noise": 2e4, "angle_noise": jnp.array([1e-6, 2e-6, 3e-6]),
    }  # fmt: skip
    new = parameters.apply(plant, new_values)
    for name, value in new_values.items():
        np.testing.assert_allclose(parameters.nominal(new, name), jnp.broadcast_to(value, (3,)), rtol=1e-15)
    assert type(new.actuators.valve) is jh.SecondOrderValve
    np.testing.assert_array_equal(new.actuators.valve.omega_v, new_values["omega_v"])
    np.testing.assert_array_equal(new.sensors.pressure_noise, np.full(3, 2e4))
    # the others as they were, on the new plant and the old
    np.testing.assert_array_equal(parameters.nominal(new, "viscous"), np.full(3, 2e-3))
    np.testing.assert_array_equal(parameters.nominal(new, "angle_resolution"), np.zeros(3))
    np.testing.assert_array_equal(parameters.nominal(plant, "omega_v"), np.full(3, 500.0))
    # the parts compute with the new values: the friction torque, the spool's rate
    v = jnp.full(3, 1.0)
    np.testing.assert_allclose(
        new.actuators.friction.torque(v) - plant.actuators.friction.torque(v),
        (new_values["coulomb"] - jnp.array([0.4, 0.6, 0.3])) * jnp.tanh(1.0 / 0.05),
        rtol=1e-12,
    )
    rate = new.actuators.valve.rate((jnp.zeros(3), jnp.zeros(3)), jnp.ones(3))[1]
    np.testing.assert_allclose(rate, new_values["omega_v"] ** 2, rtol=1e-15)
    # under vmap: a batch of plants, one value each
    batch = jax.vmap(lambda w: parameters.apply(plant, {"omega_v": w}))(jnp.array([200.0, 300.0]))
    np.testing.assert_array_equal(batch.actuators.valve.omega_v, [[200.0] * 3, [300.0] * 3])
