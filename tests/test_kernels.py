"""The fast kernel (jaxhydro.kernels, rollout/fast.py) against the reference
implementation it stands beside: the same dynamics to 1e-12 on the default arm,
a user-defined planar arm and a 6-joint arm with skew axes, the same closed
loop, and the fallback when the geometry is traced."""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro import arm as arm_lib
from jaxhydro.kernels import arm as karm
from jaxhydro.kernels import symbolic
from jaxhydro.kernels.plant import PlantKernel

REF = jh.CycloidalReference(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)


def planar_arm():
    y = [0.0, 1.0, 0.0]
    return jh.Arm(
        joint_origin=[[0, 0, 0], [0.7, 0, 0]], joint_rotation=[np.eye(3)] * 2, joint_axis=[y, y],
        link_mass=[3.0, 2.0], link_com=[[0.35, 0, 0], [0.25, 0, 0]],
        link_inertia=[np.diag([0, 0.1, 0.1]), np.diag([0, 0.05, 0.05])], tool=[0.5, 0, 0], payload=1.5,
    )  # fmt: skip


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def skew_arm(n=6, seed=3):
    """n joints, axes not parallel, fixed rotations, full inertia tensors, offsets in every direction."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes[0] = [0, 0, 1]
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    inertia = []
    for _ in range(n):
        a = rng.normal(size=(3, 3)) * 0.1
        inertia.append(a @ a.T + 0.01 * np.eye(3))
    return jh.Arm(
        joint_origin=rng.uniform(-0.3, 0.3, (n, 3)),
        joint_rotation=[_rot(rng.normal(size=3), rng.uniform(-1, 1)) for _ in range(n)],
        joint_axis=axes, link_mass=rng.uniform(0.5, 5, n), link_com=rng.uniform(-0.2, 0.2, (n, 3)),
        link_inertia=inertia, tool=[0.1, -0.05, 0.2], payload=2.0,
    )  # fmt: skip


ARMS = {
    "default": lambda: jh.default_plant(payload=7.0).arm,
    "planar_2dof": planar_arm,
    "skew_4dof": lambda: skew_arm(n=4),
}
GRAVITY = jnp.array([0.0, 0.0, -9.81])


def _assert_dynamics_equal(arm, terms_fn, rng, samples=5):
    """terms_fn(arm, q, qd, qdd) -> (T, h, M) as tuples, against the array Newton-Euler."""
    n = arm.n_joints
    fast = jax.jit(lambda a, q, qd, qdd: jax.tree_util.tree_map(jnp.asarray, terms_fn(a, q, qd, qdd)))
    ref = jax.jit(lambda a, q, qd, qdd: arm_lib.torque_and_rate_terms(a, q, qd, qdd, GRAVITY))
    for _ in range(samples):
        q, qd, qdd = (jnp.asarray(rng.normal(size=n)) for _ in range(3))
        (t, h, m), (t0, h0, m0) = fast(arm, q, qd, qdd), ref(arm, q, qd, qdd)
        scale = lambda a: 1e-12 * max(1.0, float(np.abs(a).max()))
        np.testing.assert_allclose(jnp.stack(t), t0, rtol=0, atol=scale(t0))
        np.testing.assert_allclose(jnp.stack(h), h0, rtol=0, atol=scale(h0))
        np.testing.assert_allclose(jnp.array(m), m0, rtol=0, atol=scale(m0))


def _recursion(spec):
    def terms(arm, q, qd, qdd):
        p = karm.ArmScalars.from_arm(spec, arm, GRAVITY)
        return karm.torque_terms(spec, p, tuple(q), tuple(qd), tuple(qdd))

    return terms


def _closed(spec, fn):
    def terms(arm, q, qd, qdd):
        p = karm.ArmScalars.from_arm(spec, arm, GRAVITY)
        return fn.torque_terms(p, tuple(q), tuple(qd), tuple(qdd))

    return terms


@pytest.mark.parametrize("name", ARMS)
def test_kernel_dynamics_equal_reference(name, rng):
    """T, h of (15) and M from the folded scalar recursion = the array Newton-Euler."""
    arm = ARMS[name]()
    _assert_dynamics_equal(arm, _recursion(karm.ArmSpec.from_arm(arm, GRAVITY)), rng)


def test_shipped_closed_form_equals_reference(rng):
    """The default arm's generated closed form (shipped) = the array Newton-Euler, at
    random payloads and link parameters (they stay symbols in the closed form)."""
    spec = karm.ArmSpec.from_arm(jh.default_plant().arm, GRAVITY)
    fn = symbolic.load(spec)
    assert fn is not None, "the default arm's closed form must ship with the package"
    for m2, l2, xi in ((12.0, 0.6, 0.0), (14.5, 0.55, 7.5)):
        arm = jh.default_plant(payload=xi, m2=m2, l2=l2).arm
        assert karm.ArmSpec.from_arm(arm, GRAVITY) == spec
        _assert_dynamics_equal(arm, _closed(spec, fn), rng, samples=3)
    # structural zeros of the default geometry come out exactly: M12 = M13 = 0
    p = karm.ArmScalars.from_arm(spec, jh.default_plant().arm, GRAVITY)
    m = fn.torque_terms(p, *((jnp.asarray(v),) * 3 for v in (0.3, 0.1, 0.2)))[2]
    assert m[0][1] == 0 and m[0][2] == 0


def _shipped_closed_form():
    spec = karm.ArmSpec.from_arm(jh.default_plant().arm, GRAVITY)
    return spec, symbolic.SHIPPED / f"arm_{symbolic.spec_key(spec)}.py"


def test_shipped_closed_form_comes_from_the_current_generator(tmp_path, monkeypatch):
    """The shipped module names the digest of the generator's sources as they are
    (regenerate it with `python -m jaxhydro.kernels.symbolic` after changing them); a
    cached closed form from another generator is passed over."""
    spec, shipped = _shipped_closed_form()
    assert symbolic.digest_of(shipped) == symbolic.generator_digest()
    monkeypatch.setenv("JAXHYDRO_CACHE", str(tmp_path))
    other = karm.ArmSpec.from_arm(jh.default_plant().arm, jnp.array([0.0, -9.81, 0.0]))  # another geometry key
    assert symbolic.spec_key(other) != symbolic.spec_key(spec)
    cached = symbolic.cache_dir() / f"arm_{symbolic.spec_key(other)}.py"
    cached.parent.mkdir(parents=True)
    text = shipped.read_text()
    monkeypatch.setattr(symbolic, "_LOADED", {})
    cached.write_text(text.replace(symbolic.generator_digest(), "0" * 16))
    assert symbolic.load(other) is None  # stale: the recursion serves
    monkeypatch.setattr(symbolic, "_LOADED", {})
    cached.write_text(text)
    assert symbolic.load(other) is not None


@pytest.mark.slow
def test_shipped_closed_form_is_what_the_generator_writes():
    """The shipped module is the generator's current output (~10 s of sympy; the digest
    test above is the suite's check)."""
    spec, shipped = _shipped_closed_form()
    assert symbolic.source(spec) == shipped.read_text()


def test_sincos_equals_sin_and_cos_with_their_derivatives():
    """kernels.scalar.sincos (one range reduction, polynomials) = jnp.sin, jnp.cos within
    2 ulp over joint angles and far beyond, NaN for NaN and inf, exact at 0, derivatives
    (cos, -sin) by its JVP rule, and float32 inputs stay float32."""
    from jaxhydro.kernels.scalar import sincos

    fn = jax.jit(jax.vmap(sincos))
    x = np.concatenate([np.linspace(-7.0, 7.0, 20001), np.random.default_rng(0).uniform(-1e5, 1e5, 20000),
                        np.arange(-64, 65) * np.pi / 4])  # fmt: skip
    s, c = map(np.asarray, fn(jnp.asarray(x)))
    np.testing.assert_allclose(s, np.sin(x), rtol=0, atol=4.5e-16)
    np.testing.assert_allclose(c, np.cos(x), rtol=0, atol=4.5e-16)
    special = np.asarray(fn(jnp.array([np.nan, np.inf, -np.inf])))
    assert np.all(np.isnan(special))
    assert [float(v) for v in sincos(jnp.asarray(0.0))] == [0.0, 1.0]
    for x0 in (0.3, 2.0, -4.0):
        ds = jax.grad(lambda a: sincos(a)[0])(x0)
        dc = jax.grad(lambda a: sincos(a)[1])(x0)
        assert abs(ds - np.cos(x0)) < 1e-15 and abs(dc + np.sin(x0)) < 1e-15
    s32, c32 = sincos(jnp.float32(1.0))
    assert s32.dtype == jnp.float32 and c32.dtype == jnp.float32
    assert abs(float(s32) - np.sin(1.0)) < 2e-7 and abs(float(c32) - np.cos(1.0)) < 2e-7


def test_materialize_forms_are_the_identity_and_differentiate_alike(monkeypatch):
    """kernels.scalar.materialize, in both its forms (the identity product; the sum with
    zeros that the small-loop XLA flags call for, `jaxhydro._xla.small_loops`), returns
    its values unchanged unbatched, under vmap (batched or not) and jit, and passes
    tangents and cotangents through unchanged; the form follows the flags (a dot in the
    program or none), and under vmap the stack is (k, B), the batch last."""
    from jaxhydro import _xla
    from jaxhydro.kernels import scalar

    w = (1.0, 2.0, 3.0)
    f = lambda a, b, c: sum(v * wi for v, wi in zip(scalar.materialize((a, b, c)), w))
    for flags in ("", " ".join(_xla.SMALL_LOOP_FLAGS)):
        assert _xla.small_loops_in(flags) == bool(flags)
        monkeypatch.setattr(_xla, "small_loops", lambda flags=flags: _xla.small_loops_in(flags))
        for batch in (1, 16):
            x = jnp.asarray(np.random.default_rng(batch).normal(size=(3, batch)))
            fn = jax.vmap(lambda a, b, c: scalar.materialize((a, b, c)))
            out = jax.jit(fn)(*x)
            np.testing.assert_array_equal(np.stack(out), np.asarray(x))
            dots = str(jax.make_jaxpr(fn)(*x)).count("dot_general")
            assert dots == (0 if flags else 1), (flags, batch)
            if batch > 3:  # the stack (k, B) = (3, batch), never (batch, 3)
                text = str(jax.make_jaxpr(fn)(*x))
                assert f"[3,{batch}]" in text and f"[{batch},3]" not in text
            mixed = jax.vmap(lambda a, b, c: scalar.materialize((a, b, c)), in_axes=(0, None, 0))(x[0], x[1, 0], x[2])
            np.testing.assert_array_equal(np.stack(mixed), np.stack([x[0], np.full(batch, x[1, 0]), x[2]]))
            grads = jax.vmap(jax.grad(f, argnums=(0, 1, 2)))(*x)
            np.testing.assert_array_equal(np.stack(grads), np.broadcast_to(np.array(w)[:, None], (3, batch)))
            grad_of_mean = jax.grad(lambda x: jnp.mean(jax.vmap(f)(*x)))(x)
            np.testing.assert_allclose(grad_of_mean, np.broadcast_to(np.array(w)[:, None], (3, batch)) / batch, rtol=1e-15)
            _, tangent = jax.jvp(jax.vmap(f), tuple(x), tuple(jnp.ones_like(x)))
            np.testing.assert_array_equal(tangent, np.full(batch, sum(w)))
        scalars = tuple(jnp.asarray(v) for v in (0.5, -1.0, 2.0))
        assert [float(v) for v in scalar.materialize(scalars)] == [0.5, -1.0, 2.0]
        assert float(jax.grad(f)(*scalars)) == w[0]


def test_materialize_in_gradient_stacks_only_where_differentiated(monkeypatch):
    """kernels.scalar.materialize_in_gradient: the identity, with its derivatives; a (k, B)
    stack (batch last) in the program only where the values are differentiated (grad,
    jvp), none in the plain forward program; Python numbers pass through as they are."""
    from jaxhydro import _xla
    from jaxhydro.kernels import scalar

    monkeypatch.setattr(_xla, "small_loops", lambda: True)  # the sum form: no dot to count
    w, batch = (1.0, 2.0, 3.0), 16
    x = jnp.asarray(np.random.default_rng(0).normal(size=(3, batch)))

    def f(a, b, c):
        out = scalar.materialize_in_gradient((a, 0.0, b, c))
        assert out[1] == 0.0 and isinstance(out[1], float)  # a folded constant stays one
        return sum(v * wi for v, wi in zip(out[:1] + out[2:], w))

    stacked = lambda fn, *args: f"[3,{batch}]" in str(jax.make_jaxpr(fn)(*args))
    forward = jax.vmap(f)
    np.testing.assert_allclose(forward(*x), np.asarray(w) @ np.asarray(x), rtol=1e-15)
    assert not stacked(forward, *x)
    grad = jax.vmap(jax.grad(f, argnums=(0, 1, 2)))
    np.testing.assert_array_equal(np.stack(grad(*x)), np.broadcast_to(np.array(w)[:, None], (3, batch)))
    mean_grad = jax.grad(lambda x: jnp.mean(forward(*x)))
    np.testing.assert_allclose(mean_grad(x), np.broadcast_to(np.array(w)[:, None], (3, batch)) / batch, rtol=1e-15)
    assert stacked(mean_grad, x) and f"[{batch},3]" not in str(jax.make_jaxpr(mean_grad)(x))
    jvp = lambda x: jax.jvp(forward, tuple(x), tuple(jnp.ones_like(x)))
    primal, tangent = jvp(x)
    np.testing.assert_allclose(primal, forward(*x), rtol=1e-15)
    np.testing.assert_array_equal(tangent, np.full(batch, sum(w)))
    assert stacked(jvp, x)


def test_generated_closed_form_for_a_new_arm(tmp_path, rng, monkeypatch):
    """generate() for a user's arm writes a module that equals the recursion and is found by load()."""
    monkeypatch.setenv("JAXHYDRO_CACHE", str(tmp_path))
    arm = planar_arm()
    spec = karm.ArmSpec.from_arm(arm, GRAVITY)
    monkeypatch.setitem(symbolic._LOADED, symbolic.spec_key(spec), None)
    path = symbolic.generate(spec)
    assert path.parent == tmp_path / "closed_forms" and path.exists()
    symbolic._LOADED.pop(symbolic.spec_key(spec))
    fn = symbolic.load(spec)
    assert fn is not None
    _assert_dynamics_equal(arm, _closed(spec, fn), rng)


@pytest.mark.parametrize("name", ARMS)
def test_kernel_plant_rhs_equals_reference(name, rng):
    arm = ARMS[name]()
    n = arm.n_joints
    plant = jh.Plant(arm=arm, actuators=jh.Actuators.uniform(n, Kt=3e-12), gravity=[0, 0, -9.81], u_max=10.0)

    spec = karm.ArmSpec.from_arm(plant.arm, plant.gravity)

    @jax.jit
    def fast(plant, x, u):  # the plant traced, its geometry (spec) static
        kern, x, u = PlantKernel.build(plant, spec), tuple(x), tuple(u)
        terms = kern.terms(x)  # once: the 4-joint arm's program compiles in half the time
        f_r, b_r = kern.drift_and_input_matrix(x, u, terms)
        return jnp.stack(kern.xdot(x, u, terms)), jnp.stack(terms[3]), jnp.stack(f_r), jnp.array(b_r)

    reference = jax.jit(lambda p, x, u: (p.rhs(x, u), p.load_pressure(x)) + p.drift_and_input_matrix(x, u))
    for _ in range(4):
        x = jnp.asarray(rng.normal(size=3 * n)) * jnp.tile(jnp.array([3.0, 2.0, 50.0]), n)
        u = jnp.asarray(rng.uniform(-4, 4, n)).at[0].set(0.0)  # a closed-valve sign too
        for a, b in zip(fast(plant, x, u), reference(plant, x, u)):  # Xdot, P_L, f_r, B_r
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * float(jnp.abs(b).max()))


def test_fast_rollout_equals_reference_rollout(plant10):
    pismc = jh.PISMC.design(jh.default_plant(), REF)
    fast = jh.simulate(plant10, pismc, REF, t_final=0.5, kernel="fast")
    ref = jh.simulate(plant10, pismc, REF, t_final=0.5, kernel="reference")
    for field in ("q", "u", "sigma", "load_pressure", "x"):
        a, b = getattr(fast, field), getattr(ref, field)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-11 * float(jnp.abs(b).max()), err_msg=field)
    np.testing.assert_allclose(fast.summary.rms_error, ref.summary.rms_error, rtol=1e-9)
    # a failing run stops at the same sample on both paths
    weak = jh.default_plant(payload=10.0, Ps=3e6)
    a, b = (jh.simulate(weak, pismc, REF, t_final=0.5, kernel=k, check_capacity=False) for k in ("fast", "reference"))
    assert int(a.status) == int(b.status) == jh.Status.OVERPRESSURE
    assert float(a.t_stop) == float(b.t_stop)


def test_the_fast_loops_differentiated_form_equals_its_run_form():
    """`simulate_fast` runs the first RK4 stage peeled off the stage loop and, where it is
    differentiated (its custom_jvp rule), all four stages in one loop taking the sample's
    P_L from the first: the two forms agree to rounding, with substeps and on a run that
    fails (the same status at the same sample)."""
    from jaxhydro.rollout import _prepare, fast

    pismc = jh.PISMC.design(jh.default_plant(), REF)
    plants = [jh.default_plant(payload=10.0), jh.default_plant(payload=10.0, Ps=3e6)]
    cfg, spec, x0, max_error = _prepare(plants[0], pismc, REF, 0.5, 1e-3, substeps=2, save_every=5)
    batch = jax.tree.map(lambda *a: jnp.stack(a), *plants)

    def run(one_loop):
        loop = lambda p: fast._rollout(p, pismc, REF, x0, max_error, None, cfg=cfg, spec=spec, one_loop=one_loop)
        return jax.jit(jax.vmap(loop))(batch)

    a, b = run(False), run(True)
    assert [int(s) for s in a.status] == [int(s) for s in b.status] == [jh.Status.FINISHED, jh.Status.OVERPRESSURE]
    np.testing.assert_array_equal(a.t_stop, b.t_stop)
    for field in ("x", "u", "sigma", "load_pressure"):
        x, y = getattr(a, field), getattr(b, field)
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12 * float(jnp.abs(y).max()), err_msg=field)
    for x, y in zip(jax.tree.leaves(a.summary), jax.tree.leaves(b.summary)):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-300)


def test_fast_rollout_on_a_user_arm_equals_reference():
    """Any arm the package accepts: the user-defined planar arm (horizontal: gravity
    along its joint axes), IJC moving it."""
    arm = planar_arm()
    plant = jh.Plant(arm=arm, actuators=jh.Actuators.uniform(2), gravity=[0, -9.81, 0], u_max=10.0)
    ref2 = jh.CycloidalReference(q_start=[0.2, -0.4], q_goal=[0.3, -0.3], duration=0.25)
    ijc = jh.IJC.design(plant, ref2)
    a, b = (jh.simulate(plant, ijc, ref2, t_final=0.25, kernel=k) for k in ("fast", "reference"))
    assert int(a.status) == int(b.status) == jh.Status.FINISHED
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-11 * float(jnp.abs(b.x).max()))


def test_traced_geometry_falls_back_to_reference_with_a_warning(plant0):
    """Geometry that is traced cannot be folded: simulate says so and takes the reference path."""
    from jaxhydro.rollout import _fast_spec

    def decide(axis):
        arm = eqx.tree_at(lambda a: a.joint_axis, plant0.arm, axis)
        return _fast_spec(eqx.tree_at(lambda p: p.arm, plant0, arm), "sampled", None, "auto")

    with pytest.warns(UserWarning, match="joint_axis and joint_rotation are traced"):
        jax.eval_shape(lambda a: (decide(a), a)[1], plant0.arm.joint_axis)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert decide(plant0.arm.joint_axis) is not None
    lin = jh.LinearPlant(*jh.PISMC.design(plant0, REF).nominal, n_g=plant0.n_g)
    with pytest.raises(ValueError, match="kernel='fast' cannot run this rollout: the plant is a LinearPlant"):
        jh.simulate(lin, jh.PISMC.design(plant0, REF), REF, t_final=0.1, kernel="fast")


def test_simulate_batch_equals_vmap_and_shards(plant0):
    pismc = jh.PISMC.design(plant0, REF)
    xs = jnp.array([0.0, 3.0, 10.0])
    make = lambda xi: jh.default_plant(payload=xi, beta_e=1e9 * (1 + 0.02 * xi))
    batch = jh.simulate_batch(jax.vmap(make)(xs), pismc, REF, t_final=0.1, save_every=50)
    ref = jax.vmap(lambda xi: jh.simulate(make(xi), pismc, REF, t_final=0.1, save_every=50))(xs)
    assert batch.q.shape == (3, 3, 3)
    np.testing.assert_allclose(batch.q, ref.q, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(batch.status, ref.status)
    with pytest.raises(TypeError, match="plants must be a batched jaxhydro.Plant"):
        jh.simulate_batch(jh.LinearPlant(*pismc.nominal, n_g=plant0.n_g), pismc, REF)


def test_a_large_vmapped_batch_runs_in_tiles_with_the_same_results(plant0, monkeypatch):
    """Under `jax.vmap` a batch of n tiles (`TILE_PER_DEVICE` samples per device, made 1
    here) runs one tile after another (a scan of length n over tiles that hold samples i,
    i + n, ...): every sample's result equals the untiled batch's (smaller batches), on
    one device and sharded over all of them."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from jaxhydro.rollout import fast

    monkeypatch.setattr(fast, "TILE_PER_DEVICE", 1)
    pismc, d = jh.PISMC.design(plant0, REF), jax.local_device_count()
    xs = jnp.linspace(0.0, 10.0, 4 * d)  # 4 tiles; batches of d stay whole (1 tile)
    run = jax.vmap(lambda xi: jh.simulate(plant0.with_payload(xi), pismc, REF, t_final=0.04, save_every=8))

    def scans(jaxpr):  # the lengths of every scan in the program
        for e in jaxpr.eqns:
            if e.primitive.name == "scan":
                yield e.params["length"]
            for sub in jax.extend.core.jaxprs_in_params(e.params):
                yield from scans(sub)

    assert 4 in scans(jax.make_jaxpr(run)(xs).jaxpr) and 4 not in scans(jax.make_jaxpr(run)(xs[:d]).jaxpr)
    tiled = jax.jit(run)(xs)
    whole = [jax.jit(run)(xs[k : k + d]) for k in range(0, 4 * d, d)]
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    sharded = jax.jit(run)(jax.device_put(xs, NamedSharding(mesh, PartitionSpec("batch"))))
    for field in ("q", "u", "sigma", "load_pressure", "status", "t_stop"):
        expected = np.concatenate([getattr(w, field) for w in whole])
        np.testing.assert_allclose(getattr(tiled, field), expected, rtol=1e-14, atol=0, err_msg=field)
        np.testing.assert_allclose(getattr(sharded, field), expected, rtol=1e-14, atol=0, err_msg=field)
    rms = np.concatenate([w.summary.rms_error for w in whole])
    np.testing.assert_allclose(tiled.summary.rms_error, rms, rtol=1e-14)


def test_a_plant_built_inside_jit_keeps_the_fast_kernel_and_its_closed_form():
    """default_plant(...) inside a jitted or vmapped function: parameters given as host
    values stay concrete (NumPy), so the geometry and structural zeros fold as outside,
    the default arm's closed form is found, and no fallback warning is raised; a traced
    dimension (m2) is a traced leaf and the kernel still applies."""
    outside = jh.default_plant()
    key = symbolic.spec_key(karm.ArmSpec.from_arm(outside.arm, outside.gravity))
    seen = {}

    def build(xi, m2=12.0):
        p = jh.default_plant(payload=xi, m2=m2)
        seen[type(m2).__name__] = symbolic.spec_key(karm.ArmSpec.from_arm(p.arm, p.gravity))
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no "using the reference rollout"
            return jh.simulate(p, jh.PISMC.design(outside, REF), REF, t_final=0.01).summary.rms_error

    jax.make_jaxpr(build)(10.0)  # traced as under jit, not compiled
    assert seen.pop("float") == key and symbolic.load(karm.ArmSpec.from_arm(outside.arm, outside.gravity))
    jax.make_jaxpr(jax.vmap(build))(jnp.ones(2), jnp.full(2, 12.0))  # m2 traced: still the fast kernel
    assert list(seen.values()) != [key]  # (m2's leaf is traced, so it is not folded as a constant)
