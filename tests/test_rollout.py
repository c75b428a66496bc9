"""Closed-loop rollout: exactness on the nominal linear plant, sampled vs
continuous loop, per-run status, vmap, gradients, and bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro import design

REF = jh.CycloidalReference(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)
T_SHORT = 0.5  # one horizon for the short runs: one compiled rollout serves them all


@pytest.fixture(scope="module")
def pismc(plant0):
    return jh.PISMC.design(plant0, REF)


@pytest.fixture(scope="module")
def continuous10(plant10, pismc):
    """The continuous loop at 10 kg over T_SHORT, samples every 1 ms (shared: it compiles
    diffrax's adaptive loop)."""
    return jh.simulate(plant10, pismc, REF, T_SHORT, 1e-3, mode="continuous")


def test_continuous_loop_on_the_kernel_equals_the_reference_plant(plant10, pismc, continuous10):
    """The continuous loop evaluates the plant on the fast kernel where it applies; on
    the array implementation (kernel="reference") the adaptive solve (rtol = atol = 1e-9)
    agrees to its tolerance: the right-hand sides differ by rounding (1e-12), enough to
    flip a step-size decision, after which each solve has its own error."""
    ref = jh.simulate(plant10, pismc, REF, T_SHORT, 1e-3, mode="continuous", kernel="reference")
    for field in ("x", "u", "load_pressure"):
        a, b = getattr(continuous10, field), getattr(ref, field)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 * float(jnp.abs(b).max()), err_msg=field)
    assert float(jnp.max(jnp.abs(continuous10.u))) > 1.0  # the loop is really driven


@pytest.mark.parametrize("leakage_damping", [False, True])
def test_nominal_linear_plant_is_tracked_exactly(plant0, leakage_damping):
    """On Xdot = A_bar X + B_bar U, Omega is an exact feedforward: Z stays ~0
    (continuous loop; the sampled loop adds the error of the hold, O(dt))."""
    pismc = jh.PISMC.design(plant0, REF, leakage_damping=leakage_damping)
    a, b = pismc.nominal
    lin = jh.LinearPlant(A=a, B=b, n_g=plant0.n_g)
    cont = jh.simulate(lin, pismc, REF, mode="continuous", rtol=1e-11, atol=1e-11)
    assert int(cont.status) == jh.Status.FINISHED
    assert float(jnp.max(jnp.abs(cont.error))) < 1e-8
    assert float(jnp.max(jnp.abs(cont.sigma))) < 1e-6
    assert float(jnp.max(jnp.abs(cont.sigma[0]))) < 1e-12  # starts on the surface


def _loop_jacobian_eigs(plant, pismc, t):
    """Eigenvalues of the continuous closed loop (X, eta), linearised on the reference at t."""
    xd, jd = pismc.desired(t, REF)

    def rhs(z):
        u, _ = pismc.law(z[:9], xd, jd, z[9:])
        return jnp.concatenate([plant.rhs(z[:9], u), pismc.integrand(z[:9], xd)])

    z0 = jnp.concatenate([xd, jnp.zeros(3)])
    assert float(jnp.max(jnp.abs(rhs(z0)))) < 1e-6  # rest on the goal is an equilibrium
    return np.linalg.eigvals(np.asarray(jax.jacfwd(rhs)(z0)))


def test_boundary_layer_needs_the_damped_nominal_on_a_linear_plant(plant0):
    """A finding, kept as a property: inside the boundary layer (37) is a finite
    gain rho/delta, which cannot hold the plain nominal's nearly undamped modes
    (zeta 0.003) at rest; with the leakage-damping refinement it can. The
    hydraulic plant itself is damped (see the other tests: it tracks and settles)."""
    plain = jh.PISMC.design(plant0, REF)
    refined = jh.PISMC.design(plant0, REF, leakage_damping=True)
    lin = lambda c: jh.LinearPlant(*c.nominal, n_g=plant0.n_g)
    assert _loop_jacobian_eigs(lin(plain), plain, 3.0).real.max() > 0
    assert _loop_jacobian_eigs(lin(refined), refined, 3.0).real.max() < 0


def test_default_pismc_tracks_and_sigma_starts_at_zero(plant10, pismc):
    res = jh.simulate(plant10, pismc, REF)
    assert int(res.status) == jh.Status.FINISHED
    np.testing.assert_array_equal(res.sigma[0], 0.0)
    np.testing.assert_array_equal(res.error[0], 0.0)
    assert res.t.shape == (3001,) and res.x.shape == (3001, 9)
    # the running summary equals the statistics of the saved samples
    np.testing.assert_allclose(res.summary.rms_error, jnp.sqrt(jnp.mean(res.error**2, 0)), rtol=1e-12)
    np.testing.assert_allclose(res.summary.max_error, jnp.max(jnp.abs(res.error), 0), rtol=1e-12)
    np.testing.assert_allclose(res.summary.u_total_variation, jnp.sum(jnp.abs(jnp.diff(res.u, axis=0)), 0), rtol=1e-10)
    assert np.all(np.asarray(res.summary.max_error) < 1e-3)
    # save_every decimates the output, not the loop; its program compiled ahead (on a thread
    # of its own, jh.compile_ahead), the call then compiles nothing
    jh.compile_ahead([(plant10, pismc, REF, dict(save_every=10))])
    compiles = []

    def listen(event, secs, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(secs)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        dec = jh.simulate(plant10, pismc, REF, save_every=10)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiles == []
    np.testing.assert_allclose(dec.q, res.q[::10], rtol=0, atol=1e-14)
    np.testing.assert_allclose(dec.summary.rms_error, res.summary.rms_error, rtol=1e-12)
    # the final sample is observed in the loop (save_every 1 and 10) or after it (save_every
    # near n_steps): the two ways agree
    ends = jh.simulate(plant10, pismc, REF, save_every=3000)
    np.testing.assert_allclose(ends.q, res.q[::3000], rtol=0, atol=1e-14)
    for name in ("rms_error", "max_error", "u_total_variation", "peak_load_pressure"):
        np.testing.assert_allclose(getattr(ends.summary, name), getattr(res.summary, name), rtol=1e-12)


def test_plant_steps_are_converged(plant10, pismc):
    one = jh.simulate(plant10, pismc, REF, t_final=T_SHORT)
    four = jh.simulate(plant10, pismc, REF, t_final=T_SHORT, substeps=4)
    assert float(jnp.max(jnp.abs(one.q - four.q))) < 1e-6


def test_sampled_loop_converges_to_continuous_loop(plant0, plant10, pismc, continuous10):
    """Sampled (ZOH, 1 kHz) vs continuous control, boundary layer: the gap is the
    hold itself, first order in dt."""
    t_final, cont = T_SHORT, continuous10
    gaps = []
    for dt, stride in ((1e-3, 1), (5e-4, 2)):
        s = jh.simulate(plant10, pismc, REF, t_final, dt, save_every=stride)
        gaps.append(float(jnp.max(jnp.abs(s.q - cont.q))))
    assert 1.7 < gaps[0] / gaps[1] < 2.3, gaps
    cont0 = jh.simulate(plant0, pismc, REF, t_final, 1e-3, mode="continuous")
    s0 = jh.simulate(plant0, pismc, REF, t_final, 1e-3)
    assert float(jnp.max(jnp.abs(s0.q - cont0.q))) < 1e-5


def test_rollout_vmaps_over_payloads(plant0, pismc):
    payloads = jnp.array([0.0, 4.0, 10.0])
    run = lambda xi: jh.simulate(plant0.with_payload(xi), pismc, REF, t_final=T_SHORT)
    batch = jax.vmap(run)(payloads)
    assert batch.q.shape == (3, 501, 3)
    for i, xi in enumerate(payloads):
        single = run(xi)
        np.testing.assert_allclose(batch.q[i], single.q, rtol=0, atol=1e-13)
    assert not np.allclose(batch.error[0], batch.error[2])


def test_gradient_matches_central_differences(plant10):
    """d(sum of RMS errors)/d(poles, gammas) through design + rollout, boundary layer:
    reverse mode through the sqrt(n)-checkpointed loop against central differences (the
    per-step rematerialised loop of checkpoint=False is held to them in test_tuning),
    and forward mode (jvp, which the RK4 written out allows) against both."""

    def loss(poles, log_gammas):
        c = jh.PISMC.design(jh.default_plant(), REF, poles=poles, gammas=jnp.exp(log_gammas))
        r = jh.simulate(plant10, c, REF, t_final=0.3, checkpoint=True)
        return jnp.sum(r.summary.rms_error) * 1e4

    poles = jnp.array([[-80.0, -100.0, -120.0]] * 3)
    lg = jnp.log(jnp.array([1e3, 1e5, 1e5]))
    vg = eqx.filter_jit(jax.value_and_grad(loss, argnums=(0, 1)))
    _, (gp, gg) = vg(poles, lg)
    assert np.all(np.isfinite(gp)) and np.all(np.isfinite(gg))
    f = lambda p, g: vg(p, g)[0]  # the same compiled function gives the values
    for (i, j), h in (((0, 0), 1e-3), ((2, 1), 1e-3)):
        e = jnp.zeros_like(poles).at[i, j].set(h)
        fd = (f(poles + e, lg) - f(poles - e, lg)) / (2 * h)
        np.testing.assert_allclose(gp[i, j], fd, rtol=1e-4)
    for k in (1, 2):
        e = jnp.zeros(3).at[k].set(1e-4)
        fd = (f(poles, lg + e) - f(poles, lg - e)) / 2e-4
        np.testing.assert_allclose(gg[k], fd, rtol=1e-4)
    vp, vgam = jnp.linspace(-1.0, 1.0, 9).reshape(3, 3), jnp.array([0.3, -1.0, 0.5])
    _, directional = eqx.filter_jit(lambda p, g: jax.jvp(loss, (p, g), (vp, vgam)))(poles, lg)
    np.testing.assert_allclose(directional, jnp.sum(gp * vp) + gg @ vgam, rtol=1e-8)


def test_shared_gains_cotangents_are_summed_over_the_batch_after_the_loop(plant0, pismc):
    """Reverse mode through a vmapped rollout of gains shared by the batch: each sample's
    cotangent of the gains is accumulated in the time loop and the batch's sum is taken after
    it (`rollout.fast._batched_tangents`), so no backward loop sums over the batch: with the
    batch split over devices, such a sum would be an all-reduce per step."""
    from jaxhydro._compat import dce_jaxpr  # what XLA keeps

    if dce_jaxpr(jax.make_jaxpr(jnp.sin)(1.0).jaxpr) is None:
        pytest.skip("this JAX has no dead-code elimination of jaxprs")
    batch = 7  # no other axis of the program has 7 entries
    xs = jnp.linspace(0.0, 10.0, batch)

    def cost(ctrl, checkpoint):
        run = lambda xi: jh.simulate(plant0.with_payload(xi), ctrl, REF, 0.02, checkpoint=checkpoint)
        return jnp.sum(jax.vmap(run)(xs).summary.rms_error)

    def batch_sums(jaxpr, backward=False):  # the reduce_sums over the batch in reverse scans
        for e in jaxpr.eqns:
            if backward and e.primitive.name == "reduce_sum":
                yield from (a for a in e.params["axes"] if e.invars[0].aval.shape[a] == batch)
            inner = backward or (e.primitive.name == "scan" and e.params["reverse"])
            for sub in jax.extend.core.jaxprs_in_params(e.params):
                yield from batch_sums(sub, inner)

    for checkpoint in (False, True):
        jaxpr = jax.make_jaxpr(eqx.filter_grad(lambda c: cost(c, checkpoint)))(pismc).jaxpr
        sums = list(batch_sums(dce_jaxpr(jaxpr)))
        assert not sums, f"checkpoint={checkpoint}: {len(sums)} sums over the batch in the backward loops"


def test_failed_runs_stop_and_say_why(pismc):
    # pressure beyond supply: a low supply cannot hold the 10 kg arm up
    weak = jh.default_plant(payload=10.0, Ps=3e6)
    with pytest.raises(ValueError, match=r"joint 2 needs .* N m .*x what its actuator gives"):
        jh.simulate(weak, pismc, REF, t_final=T_SHORT)  # refused before it runs (jaxhydro.capacity)
    r = jh.simulate(weak, pismc, REF, t_final=T_SHORT, check_capacity=False)
    assert int(r.status) == jh.Status.OVERPRESSURE
    assert float(r.t_stop) < T_SHORT
    assert all(np.all(np.isfinite(np.asarray(a))) for a in (r.x, r.u, r.q, r.load_pressure))
    # divergence: a surface of the wrong sign pushes the error away
    bad = jh.PISMC.design(jh.default_plant(), REF, c3=-1.0)
    r = jh.simulate(jh.default_plant(U_max=jnp.inf, Ps=1e12), bad, REF, t_final=T_SHORT, max_error=0.05)
    assert int(r.status) == jh.Status.DIVERGED
    k = int(np.searchsorted(np.asarray(r.t), float(r.t_stop)))
    assert 0 < k < len(r.t) - 1 and np.abs(r.error[k]).max() > 0.05 >= np.abs(r.error[k - 1]).max()
    assert np.all(r.x[k:] == r.x[k])  # frozen from the failing sample on
    assert np.all(np.isfinite(np.asarray(r.x)))
    # non-finite start
    x0 = REF.motor_state(0.0, pismc.n_g)[0].at[0].set(jnp.nan)
    r = jh.simulate(jh.default_plant(), pismc, REF, t_final=T_SHORT, x0=x0)
    assert int(r.status) == jh.Status.NONFINITE and float(r.t_stop) == 0.0
    # no sample counted: no statistics, never a zero error
    assert np.all(np.isnan(r.summary.rms_error)) and np.all(np.isnan(r.summary.max_error))
    assert not np.any(r.summary.chattering)
    # batched: statuses are per sample, not averaged
    runs = jax.vmap(lambda ps: jh.simulate(jh.default_plant(payload=10.0, Ps=ps), pismc, REF, t_final=T_SHORT))(
        jnp.array([14e6, 3e6])
    )
    np.testing.assert_array_equal(runs.status, [jh.Status.FINISHED, jh.Status.OVERPRESSURE])


def test_hitting_condition_rate_matches_finite_differences(plant10, pismc, continuous10):
    """sigma' from the plant (used for (34)) against d/dt of sigma along a continuous run
    (central differences over 2 ms: 0.3 % of max |sigma'| is their own error)."""
    dt, r = 1e-3, continuous10
    k = np.arange(20, 500, 40)
    fd = (r.sigma[k + 1] - r.sigma[k - 1]) / (2 * dt)
    @jax.jit
    def rate_at(t, x, u):
        xd, jd = pismc.desired(t, REF)
        xs = xd.reshape(3, 3)
        xd_dot = jnp.stack([xs[:, 1], xs[:, 2], jd], -1).reshape(-1)
        return pismc.sigma_rate(x, plant10.rhs(x, u), xd, xd_dot)

    for kk, f in zip(k, fd):
        rate = rate_at(r.t[kk], r.x[kk], r.u[kk])
        np.testing.assert_allclose(rate, f, rtol=0, atol=1e-2 * float(jnp.max(jnp.abs(f))))
    rep = design.hitting_report(plant10, pismc, REF, r)
    assert 0 <= float(rep.fraction_held) <= 1 and int(rep.n_samples) == len(r.t)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(dt=0.0), "dt must be a positive finite"),
        (dict(dt=-1e-3), "dt must be a positive finite"),
        (dict(t_final=0.0), "t_final must be a positive finite"),
        (dict(t_final=5e-4), r"t_final \(0.0005 s\) must be at least dt"),
        (dict(t_final=1.0005), "whole number of control periods"),
        (dict(substeps=0), "substeps must be an integer >= 1"),
        (dict(save_every=7), "save_every must be an integer >= 1 that divides"),
        (dict(mode="exact"), "mode must be"),
        (dict(x0=jnp.zeros(6)), r"x0 must have shape \(9,\)"),
    ],
)
def test_bad_rollout_settings(plant0, pismc, kw, match):
    with pytest.raises(ValueError, match=match):
        jh.simulate(plant0, pismc, REF, **kw)


def test_reference_of_wrong_length(plant0, pismc):
    short = jh.CycloidalReference(q_start=[0.0, 0.0], q_goal=[1.0, 1.0], duration=1.0)
    with pytest.raises(ValueError, match="reference has 2 joints, the plant 3"):
        jh.simulate(plant0, pismc, short)


def test_entry_point_checks_argument_kinds_and_accepts_0d_times(plant0, pismc):
    with pytest.raises(TypeError, match="plant must be a jaxhydro.AbstractPlant, got CycloidalReference"):
        jh.simulate(REF, pismc, plant0)
    with pytest.raises(TypeError, match="controller must be a jaxhydro.AbstractController, got Plant"):
        jh.simulate(plant0, plant0, REF)
    with pytest.raises(ValueError, match="t_final must be a positive finite number of seconds"):
        jh.simulate(plant0, pismc, REF, t_final=jnp.array([0.5, 1.0]))
    with pytest.raises(ValueError, match="kernel must be one of"):
        jh.simulate(plant0, pismc, REF, kernel="gpu")
    a = jh.simulate(plant0, pismc, REF, t_final=jnp.array(T_SHORT), dt=np.float64(1e-3))
    b = jh.simulate(plant0, pismc, REF, t_final=T_SHORT)
    np.testing.assert_array_equal(a.q, b.q)


def test_bounds_over_all_sign_patterns_contain_the_closed_loop_ones(plant0, pismc):
    """docs/model.md 5: the closed loop's sgn(U) is one of the 2^N patterns, so the worst
    pattern gives alpha, beta at least and mu at most those of the closed loop."""
    kw = dict(payloads=[0.0, 10.0], t_final=T_SHORT, n_times=11)
    closed = design.uncertainty_bounds(plant0, pismc, REF, **kw)
    every = design.uncertainty_bounds(plant0, pismc, REF, signs="all", **kw)
    assert np.all(every.alpha_per_payload >= closed.alpha_per_payload - 1e-15)
    assert np.all(every.beta_per_payload >= closed.beta_per_payload - 1e-15)
    assert np.all(every.mu_per_payload <= closed.mu_per_payload + 1e-15)
    assert np.all(every.mu_per_payload < closed.mu_per_payload)  # mu depends on sgn(U) (P_L in B_r)
    assert float(closed.mu_per_payload[1]) < float(closed.mu_per_payload[0])  # designed at 0 kg: 10 kg erodes mu


def test_gc_paused_restores_the_collector_state_even_on_error():
    """`utils.gc_paused` (around tracing in `start_compiling`): the collector is off inside
    and as it was after, also when the block raises or it was off before."""
    import gc

    from jaxhydro.utils import gc_paused

    was = gc.isenabled()
    try:
        for before in (True, False):
            (gc.enable if before else gc.disable)()
            with pytest.raises(RuntimeError):
                with gc_paused():
                    assert not gc.isenabled()
                    raise RuntimeError
            assert gc.isenabled() == before
    finally:
        (gc.enable if was else gc.disable)()


def test_staging_tells_a_traced_program_from_eager_transformations():
    """`utils.staging` (which `simulate` reads to inline its loop into a user's program, or
    to call its jitted loop under an eager vmap or grad): True under jit, also inside vmap or
    grad there; False eagerly, also under vmap, grad and jvp alone."""
    from jaxhydro.utils import staging

    seen = []

    def probe(x):
        seen.append(staging())
        return x * 2.0

    x = jnp.ones(3)
    for f in (jax.jit(probe), jax.jit(jax.vmap(probe)), jax.jit(jax.grad(lambda v: probe(v).sum()))):
        f(x)
    assert seen == [True, True, True]
    seen.clear()
    probe(x), jax.vmap(probe)(x), jax.grad(lambda v: probe(v).sum())(x), jax.jvp(probe, (x,), (x,))
    assert seen == [False, False, False, False]


def test_batched_like_changes_neither_values_nor_derivatives():
    """`utils.batched_like` adds a zero that depends on the inputs (so that a scan's carry
    starts batched, and with batched tangents, under vmap inside jvp): the tree's values and
    their derivatives are those of the tree alone, also where inputs are inf, NaN or sum to
    more than the largest float."""
    from jaxhydro.utils import batched_like

    def f(gain, load):
        tree = (gain * 2.0, jnp.asarray(3.0), load**2)
        return batched_like(tree, (gain, jnp.stack([load, jnp.inf, jnp.nan, 1e308, 1e308])))

    loads = jnp.array([0.5, -1.0, 2.0])
    out, tangent = jax.jvp(jax.vmap(f, in_axes=(None, 0)), (0.7, loads), (1.0, jnp.ones(3)))
    np.testing.assert_array_equal(out[0], np.full(3, 1.4))
    np.testing.assert_array_equal(out[1], np.full(3, 3.0))
    np.testing.assert_array_equal(out[2], loads**2)
    np.testing.assert_array_equal(tangent[0], np.full(3, 2.0))
    np.testing.assert_array_equal(tangent[1], np.zeros(3))
    np.testing.assert_array_equal(tangent[2], 2 * loads)


def test_a_motion_beyond_the_actuators_is_refused_by_joint(pismc):
    """A 200 kg payload on the default actuators: gravity alone needs several times
    D_m P_s / n_g; the rollout says which joints and by how much before it runs, and
    with the check off it stops at t = 0 with NaN statistics, not a zero error."""
    heavy = jh.default_plant(payload=200.0)
    cap = jh.capacity.capacity(heavy, REF, T_SHORT)
    act = heavy.actuators
    np.testing.assert_allclose(cap.joint_capacity, np.asarray(act.Dm * act.Ps / act.n_g), rtol=1e-12)
    # at rest at t = 0 the need is gravity's torque and the shaft spring's, at the joint
    q0 = np.asarray(REF(0.0)[0])
    thm0, g, gn, ng = q0 / np.asarray(act.n_g), np.asarray(act.G), np.asarray(act.Gn), np.asarray(act.n_g)
    static = np.abs(np.asarray(jh.gravity(heavy, q0)) + (g * thm0 + g * gn * thm0**3) / ng)
    assert np.all(cap.joint_torque >= static * (1 - 1e-9)) and cap.ratio.max() > 2
    with pytest.raises(ValueError) as exc:
        jh.simulate(heavy, pismc, REF, t_final=T_SHORT)
    msg = str(exc.value)
    assert "\n" not in msg and "D_m P_s / n_g" in msg and "check_capacity=False" in msg
    for i in np.flatnonzero(cap.ratio > 1):
        assert f"joint {i + 1} needs {cap.joint_torque[i]:,.0f} N m" in msg and f"{cap.ratio[i]:.2f}x" in msg
    r = jh.simulate(heavy, pismc, REF, t_final=T_SHORT, check_capacity=False)
    assert int(r.status) == jh.Status.OVERPRESSURE and float(r.t_stop) == 0.0
    assert np.all(np.isnan(r.summary.rms_error))


def test_a_study_warns_at_its_largest_payload(plant0):
    """A study whose payload range reaches beyond the actuators: a warning naming the
    payload and the joints; a nominal plant beyond them: an error."""
    from jaxhydro.studies import batch

    with pytest.warns(UserWarning, match=r"largest payload \(60 kg\) joint 1 needs .*; joint 2 needs"):
        batch.check_study_capacity(plant0, REF, jh.Uncertainty(payload=jh.Uniform(0.0, 60.0)), 3.0)
    with pytest.raises(ValueError, match="study: the reference asks more"):
        batch.check_study_capacity(jh.default_plant(payload=200.0), REF, jh.Uncertainty.paper_default(), T_SHORT)


class CoulombPlant(jh.Plant):
    """A plant whose motor shafts see Coulomb friction: motor_jerk overridden."""

    def motor_jerk(self, x, u):
        _, thm_d, _ = self.split(x)
        return super().motor_jerk(x, u) - 2e4 * jnp.tanh(thm_d / 1e-2)


def test_overridden_dynamics_never_run_on_the_fast_kernel(plant10, pismc):
    """The fast kernel reimplements Plant's dynamics: a subclass that overrides them runs
    on the reference path (a warning says why), giving the subclass's dynamics;
    kernel='fast' refuses it."""
    friction = CoulombPlant(plant10.arm, plant10.actuators, plant10.gravity, plant10.u_max)
    with pytest.warns(UserWarning, match=r"reference rollout: CoulombPlant.motor_jerk overridden"):
        auto = jh.simulate(friction, pismc, REF, t_final=T_SHORT)
    ref = jh.simulate(friction, pismc, REF, t_final=T_SHORT, kernel="reference")
    plain = jh.simulate(plant10, pismc, REF, t_final=T_SHORT)
    np.testing.assert_array_equal(auto.x, ref.x)
    assert np.abs(np.asarray(auto.x - plain.x)).max() > 1e-6 * np.abs(np.asarray(plain.x)).max()
    with pytest.raises(ValueError, match="kernel='fast' cannot run this rollout: CoulombPlant.motor_jerk"):
        jh.simulate(friction, pismc, REF, t_final=T_SHORT, kernel="fast")
    assert jh.capacity.capacity(friction, REF, T_SHORT).ratio.shape == (3,)  # the check calls its own P_L
    # the same friction from a mixin: found wherever in the class's MRO it comes from
    mixed = type("MixedPlant", (_CoulombMixin, jh.Plant), {})(plant10.arm, plant10.actuators, plant10.gravity,
                                                               plant10.u_max)  # fmt: skip
    from jaxhydro.kernels.plant import overridden_dynamics

    assert overridden_dynamics(mixed) == ["_CoulombMixin.motor_jerk"] and overridden_dynamics(plant10) == []
    from jaxhydro.studies.batch import SampleRollout

    with pytest.warns(UserWarning, match=r"the study uses the reference rollout: _CoulombMixin.motor_jerk"):
        study = SampleRollout.build(mixed, pismc, REF, jh.Uncertainty.paper_default(), T_SHORT)
    assert study.spec is None


class _CoulombMixin:
    def motor_jerk(self, x, u):
        return super().motor_jerk(x, u) - 2e4 * jnp.tanh(self.split(x)[1] / 1e-2)


def test_a_batch_warns_of_its_plants_beyond_the_actuators(pismc):
    """simulate_batch reports, not refuses: a warning names how many plants and the worst,
    and those samples stop with pressure beyond supply."""
    plants = jax.vmap(lambda xi: jh.default_plant(payload=xi))(jnp.array([0.0, 200.0]))
    with pytest.warns(UserWarning, match=r"simulate_batch: 1 of 2 plants need more .* \(the worst, sample 1, "):
        runs = jh.simulate_batch(plants, pismc, REF, t_final=T_SHORT, save_every=100)
    np.testing.assert_array_equal(runs.status, [jh.Status.FINISHED, jh.Status.OVERPRESSURE])


def test_a_delayed_loop_applies_the_command_of_delay_periods_ago(plant10, pismc):
    """delay=d: the command applied over [t_k, t_k+1) is the one computed at t_(k-d), zero
    before. The fast kernel and the NumPy baseline (an independent implementation of the
    same loop) agree; delay=0 is the undelayed loop exactly."""
    from benchmarks import numpy_model

    t = T_SHORT  # the horizon of the file's other short runs: their programs serve here too
    plain, none = (jh.simulate(plant10, pismc, REF, t_final=t, **kw) for kw in ({}, dict(delay=0)))
    np.testing.assert_array_equal(plain.x, none.x)
    fast = jh.simulate(plant10, pismc, REF, t_final=t, delay=2)  # the reference path: tests/test_real_loop.py
    np.testing.assert_array_equal(fast.u[:2], 0.0)  # nothing computed yet reaches the valve
    # the NumPy loop is slow: its first 0.1 s (two periods' delay drives joint 1's load pressure
    # to the supply within 0.2 s, where the rollout stops and freezes the run)
    q = numpy_model.numpy_rollout(jh.default_plant(), pismc, REF, np.array([10.0]), t_final=0.1, delay=2)[:, 0]
    assert float(fast.t_stop) > 0.1
    np.testing.assert_allclose(fast.q[: len(q)], q, rtol=0, atol=1e-10)
    assert np.abs(np.asarray(fast.q - plain.q)).max() > 1e-7  # the delay changes the motion
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="delay must be a whole number of control periods >= 0"):
            jh.simulate(plant10, pismc, REF, t_final=t, delay=bad)
    with pytest.raises(ValueError, match="delay=1 needs mode='sampled'"):
        jh.simulate(plant10, pismc, REF, t_final=t, delay=1, mode="continuous")
