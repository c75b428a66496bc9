"""The benchmarks: throughput, breakdown, baselines, roofline, gradient, thunks, tuning_step, montecarlo.

Every benchmark runs the paper's setup (default arm, PISMC with boundary
layer, cycloidal motion, dt = 1 ms) with payloads drawn uniformly in [0, 10] kg,
and writes results/<name>.json as each case finishes; a rerun skips the cases
already in the file unless --fresh is given (a long run resumes).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxhydro as jh

from . import common, numpy_model

T_FINAL, DT = 3.0, 1e-3
N_STEPS = int(round(T_FINAL / DT))
MOTION = dict(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)


def setup(dtype=jnp.float64):
    ref = jh.CycloidalReference(**MOTION)
    plant = jh.default_plant()
    ctrl = jh.PISMC.design(plant, ref)
    return jh.astype(plant, dtype), jh.astype(ctrl, dtype), jh.astype(ref, dtype)


def payloads(batch, dtype=jnp.float64):
    return jnp.asarray(np.random.default_rng(0).uniform(0.0, 10.0, batch), dtype=dtype)


def batch_rollout(plant, ctrl, ref, t_final=T_FINAL, **kw):
    """payloads (B,) -> per-sample RMS errors (B, N) and statuses; only the summary is kept."""
    n_steps = int(round(t_final / DT))

    def one(xi):
        r = jh.simulate(plant.with_payload(xi), ctrl, ref, t_final, DT, save_every=n_steps, **kw)
        return r.summary.rms_error, r.status

    return jax.vmap(one)


def batch_angles(plant, ctrl, ref, t_final):
    """payloads (B,) -> joint angles (B, S, N), every sample saved (for the agreement checks)."""
    return jax.vmap(lambda xi: jh.simulate(plant.with_payload(xi), ctrl, ref, t_final, DT).q)


# --- throughput --------------------------------------------------------------
def sharded(x, n_devices):
    """x placed on the first n_devices host devices, batch axis split (a 1-D mesh)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:n_devices]), ("batch",))
    return jax.device_put(x, NamedSharding(mesh, PartitionSpec("batch")))


def throughput(batches, devices, repeats, budget_s, fresh, log):
    """jax.jit(jax.vmap(simulate)) over payload batches, the batch sharded over 1 or more devices."""
    name = "throughput"
    res = {} if fresh else common.load(name)
    res.setdefault("cases", {})
    res["machine"] = common.machine()
    res["setup"] = dict(t_final_s=T_FINAL, dt_s=DT, steps=N_STEPS, controller="PISMC boundary layer",
                        solver="RK4, 1 step per period", idiom="jax.jit(jax.vmap(lambda xi: jh.simulate(...)))",
                        sharding="jax.device_put(payloads, NamedSharding(Mesh(devices, ('batch',)), P('batch')))")  # fmt: skip
    for dtype in (jnp.float64, jnp.float32):
        plant, ctrl, ref = setup(dtype)
        for d in devices:
            for b in batches:
                if b % d or (b == 1 and d > 1):
                    continue
                key = f"{jnp.dtype(dtype).name}/{d}dev/{b}"
                if key in res["cases"]:
                    log(f"  throughput {key}: done before, kept")
                    continue
                timing, (rms, status), _ = common.time_jax(
                    batch_rollout(plant, ctrl, ref), sharded(payloads(b, dtype), d), repeats=repeats, budget_s=budget_s
                )
                t = timing["median_s"]
                case = dict(
                    dtype=jnp.dtype(dtype).name, devices=d, batch=b, **timing,
                    trajectories_per_s=b / t, sample_steps_per_s=b * N_STEPS / t,
                    finished=int(np.sum(np.asarray(status) == jh.Status.FINISHED)),
                    max_rms_error_rad=float(np.max(np.asarray(rms))),
                )  # fmt: skip
                res["cases"][key] = case
                common.save(name, res)
                log(f"  throughput {key}: {case['trajectories_per_s']:.1f} traj/s "
                    f"(trace + compile {timing['compile_s']:.1f} s)")  # fmt: skip
    res["real_loop"] = real_loop(max(devices), repeats, budget_s, log)
    common.save(name, res)
    res["six_dof"] = six_dof(max(devices), repeats, budget_s, log)
    common.save(name, res)
    return res


SIX_DOF = ("tests/data/six_dof.urdf", "base_link", "tool0")  # a UR5-like arm (the UR5's DH geometry)


def six_dof_setup():
    """The UR5-like 6-DOF arm from its URDF, default actuators and PISMC gains, a cycloid across
    the middle 40 % of each joint's range in 2 s (the paper motion's duration)."""
    import pathlib

    path, base, tip = SIX_DOF
    arm = jh.Arm.from_urdf(pathlib.Path(__file__).resolve().parents[1] / path, base, tip)
    plant = jh.Plant(arm=arm, actuators=jh.Actuators.uniform(6), gravity=np.array([0.0, 0.0, -9.81]), u_max=10.0)
    ref = jh.CycloidalReference.within_limits(arm, fraction=0.4, duration=2.0)
    return plant, jh.PISMC.design(plant, ref), ref


def six_dof(n_devices, repeats, budget_s, log, batch=1024):
    """The 6-DOF arm against the default 3-DOF arm at `batch` (float64, sharded over
    `n_devices`), compiled ahead and timed in alternation."""
    xs = sharded(payloads(batch), n_devices)
    compiled, cases = {}, {}
    for name, (plant, ctrl, ref) in (("3-DOF default arm", setup()), ("6-DOF UR5-like arm", six_dof_setup())):
        t0 = time.perf_counter()
        compiled[name] = jax.jit(batch_rollout(plant, ctrl, ref)).lower(xs).compile()
        cases[name] = dict(compile_s=time.perf_counter() - t0, n_joints=plant.n_joints)
    timings = common.time_interleaved(compiled, xs, repeats=repeats, budget_s=budget_s)
    for name, t in timings.items():
        cases[name].update(**t, trajectories_per_s=batch / t["median_s"])
        log(f"  throughput {name}: {cases[name]['trajectories_per_s']:.0f} traj/s "
            f"(compile {cases[name]['compile_s']:.1f} s)")  # fmt: skip
    ratio = timings["3-DOF default arm"]["median_s"] / timings["6-DOF UR5-like arm"]["median_s"]
    return dict(batch=batch, devices=n_devices, urdf=SIX_DOF[0], cases=cases, throughput_vs_3dof=ratio)


def real_loop_cases():
    """name -> (description, plant, simulate's keyword arguments) of the real-loop cases: the
    ideal loop, and a second-order valve at 80 Hz (zeta 0.7), one period of delay, encoders
    and pressure transducers read through a filtered difference, at one RK4 step per period
    and at the steps that resolve the valve (`jaxhydro.valve.substeps_for`)."""
    plant, _, _ = setup()
    valve = jh.SecondOrderValve(2 * np.pi * 80.0, 0.7)
    sensors = jh.Sensors(angle_resolution=2 * np.pi / 2**20, pressure_noise=2e4)
    real = eqx.tree_at(lambda p: (p.actuators.valve, p.sensors), plant, (valve, sensors), is_leaf=lambda x: x is None)
    loop = dict(delay=1, estimator=jh.FilteredDifference(400.0), key=jax.random.key(0))
    return {
        "ideal": ("the paper's loop", plant, {}),
        "real, 1 step": ("second-order valve 80 Hz, delay 1, sensors + filtered difference; 1 RK4 step per period",
                         real, dict(substeps=1, **loop)),
        "real, resolved": (f"the same, {jh.valve.substeps_for(valve, DT)} RK4 steps per period (substeps=None)",
                           real, dict(substeps=None, **loop)),
    }  # fmt: skip


def real_loop(n_devices, repeats, budget_s, log, batch=1024):
    """The real-loop cases against the ideal loop at `batch` (float64, sharded over
    `n_devices`), timed in alternation (`common.time_interleaved`)."""
    _, ctrl, ref = setup()
    xs = sharded(payloads(batch), n_devices)
    compiled, cases = {}, {}
    for name, (desc, plant, kw) in real_loop_cases().items():
        t0 = time.perf_counter()
        compiled[name] = jax.jit(batch_rollout(plant, ctrl, ref, **kw)).lower(xs).compile()
        cases[name] = dict(description=desc, compile_s=time.perf_counter() - t0)
    timings = common.time_interleaved(compiled, xs, repeats=repeats, budget_s=budget_s)
    base = timings["ideal"]["median_s"]
    for name, t in timings.items():
        _, status = compiled[name](xs)
        cases[name].update(**t, trajectories_per_s=batch / t["median_s"], time_vs_ideal=t["median_s"] / base,
                           finished=int(np.sum(np.asarray(status) == jh.Status.FINISHED)))  # fmt: skip
        log(f"  real loop {name}: {cases[name]['trajectories_per_s']:.0f} traj/s, "
            f"{cases[name]['time_vs_ideal']:.2f}x the ideal loop's time")  # fmt: skip
    return dict(batch=batch, devices=n_devices, cases=cases)


# --- breakdown of one control period -------------------------------------------
def breakdown(batch, log, periods=200):
    """Time per sample of each part of one control period at `batch` (float64), each
    part looped `periods` times in a scan under vmap, as in the rollout."""
    from jaxhydro.kernels.plant import PlantKernel
    from jaxhydro.rollout.fast import rk4_period

    plant, ctrl, ref = setup()
    xs = payloads(batch)
    x0 = ref.motor_state(0.5, ctrl.n_g)[0]
    ts = jnp.arange(N_STEPS + 1) * DT
    u0 = (jnp.asarray(0.5),) * 3

    def looped(body):
        def per_sample(xi):
            kern = PlantKernel.build(plant.with_payload(xi))
            x = tuple(x0[i] * (1 + 1e-3 * xi) for i in range(9))
            return jax.lax.scan(lambda c, k: (body(kern, c, k), None), x, jnp.arange(periods))[0]
        return jax.vmap(per_sample)

    def with_vjp(body):
        """body, then its vector-Jacobian product with respect to the state (what reverse
        mode runs per part), fed back into the carry so that neither is dead code."""
        def both(kern, x, k):
            out, pullback = jax.vjp(lambda y: body(kern, y, k), x)
            (ct,) = pullback(tuple(1e-12 * a for a in out))
            return tuple(a + 1e-12 * b for a, b in zip(out, ct))
        return both

    def rhs(kern, x, k):
        return tuple(a + 1e-9 * b for a, b in zip(x, kern.rhs(x, u0)))

    def arm_terms(kern, x, k):  # T, h, M and P_L at the sample: once per RK4 stage
        t, h, m, p = kern.terms(x)
        return tuple(a + 1e-12 * (t[i % 3] + h[i % 3] + p[i % 3]) for i, a in enumerate(x))

    state = ctrl.init(0.0, x0, ref)
    xd_tab, jd_tab = jax.vmap(lambda t: ctrl.desired(t, ref))(ts)

    def control(x, k):  # PISMC's input at sample k, a tuple per joint
        u = ctrl.step_desired(state, k * DT, jnp.stack(x), xd_tab[k], jd_tab[k])[0]
        return tuple(u[i] for i in range(len(u)))

    def controller(kern, x, k):
        u = control(x, k)
        return tuple(a + 1e-12 * u[i % 3] for i, a in enumerate(x))

    def control_period(kern, x, k):  # the controller, then RK4 over the period (four stages in one loop)
        return rk4_period(kern, x, control(x, k), jnp.asarray(DT))[0]

    def reference_table(xi):  # once per rollout: the whole horizon
        return jax.vmap(lambda t: ctrl.desired(t, ref))(ts)

    res = dict(machine=common.machine(), batch=batch, dtype="float64", parts_us_per_sample={},
               vjp_over_forward={}, vjp_over_forward_of_minima={})  # fmt: skip
    for part, body in (("rhs (one RK4 stage)", rhs), ("arm terms T, h, M, P_L", arm_terms),
                       ("controller step (PISMC)", controller),
                       ("control period (PISMC + RK4, as differentiated)", control_period)):  # fmt: skip
        t = common.time_interleaved(dict(forward=jax.jit(looped(body)), vjp=jax.jit(looped(with_vjp(body)))), xs,
                                    repeats=7)  # fmt: skip
        res["parts_us_per_sample"][part] = t["forward"]["median_s"] / periods / batch * 1e6
        res["vjp_over_forward"][part] = t["vjp"]["median_s"] / t["forward"]["median_s"]
        res["vjp_over_forward_of_minima"][part] = t["vjp"]["min_s"] / t["forward"]["min_s"]
    timing, _, _ = common.time_jax(reference_table, xs[:1], repeats=3)
    res["parts_us_per_sample"]["reference table (per rollout, per period)"] = timing["median_s"] / N_STEPS * 1e6
    tp = common.load("throughput").get("cases", {}).get(f"float64/1dev/{batch}")
    if tp:
        res["parts_us_per_sample"]["whole period (throughput, 1 device)"] = 1e6 / tp["sample_steps_per_s"]
    common.save("breakdown", res)
    for part, us in res["parts_us_per_sample"].items():
        vjp = res["vjp_over_forward"].get(part)
        vjp_min = res["vjp_over_forward_of_minima"].get(part)
        log(f"  {part}: {us:.3f} us per sample" + (f"; with its VJP {vjp:.1f}x (of minima {vjp_min:.1f}x)" if vjp else ""))
    return res


# --- baselines ---------------------------------------------------------------
class BaselineMismatch(RuntimeError):
    pass


def _check(name, a, b, tol=1e-6):
    err = float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
    if not err <= tol:
        raise BaselineMismatch(f"baseline {name} disagrees with jaxhydro by {err:.3g} rad (> {tol:g}): not timed")
    return err


def baselines(batches, repeats, budget_s, fresh, log, check_t=0.5, numpy_steps=300, ivp_steps=100, ivp_samples=2, loop_samples=16):
    """jaxhydro against NumPy (vectorised), solve_ivp (per sample) and a loop of jitted single rollouts."""
    name = "baselines"
    res = {} if fresh else common.load(name)
    res["machine"] = common.machine()
    res.setdefault("cases", {})
    plant, ctrl, ref = setup()
    # 1. agreement, before any timing
    xi = payloads(4)
    q_jax = np.asarray(batch_angles(plant, ctrl, ref, check_t)(xi))  # (B, S, N)
    q_np = np.moveaxis(numpy_model.numpy_rollout(plant, ctrl, ref, np.asarray(xi), check_t, DT), 0, 1)
    agree = dict(numpy=_check("numpy", q_np, q_jax))
    ivp_t = ivp_steps * DT
    q_ivp = numpy_model.solve_ivp_rollout(plant, ctrl, ref, float(xi[0]), ivp_t, DT, rtol=1e-8, atol=1e-8)
    agree["solve_ivp"] = _check("solve_ivp", q_ivp, q_jax[0, : ivp_steps + 1])
    single = jax.jit(lambda x: jh.simulate(plant.with_payload(x), ctrl, ref, check_t, DT).q)
    agree["loop_of_jitted"] = _check("loop", np.stack([single(x) for x in xi]), q_jax, tol=1e-12)
    res["agreement_max_abs_rad"] = agree
    common.save(name, res)
    log(f"  baselines agree with jaxhydro (max |dq| rad): {agree}")

    cases = res["cases"]
    # 2. per-trajectory times (3 s motion); NumPy and solve_ivp timed on the first control periods
    if "solve_ivp" not in cases:
        t = common.time_python(
            lambda: [numpy_model.solve_ivp_rollout(plant, ctrl, ref, float(x), ivp_t, DT, rtol=1e-8, atol=1e-8)
                     for x in payloads(ivp_samples)], repeats=1, budget_s=budget_s)  # fmt: skip
        per = t["median_s"] / ivp_samples * (N_STEPS / ivp_steps)
        cases["solve_ivp"] = dict(timing=t, samples=ivp_samples, steps_timed=ivp_steps, s_per_trajectory=per,
                                  trajectories_per_s=1 / per, tolerances="rtol = atol = 1e-8, RK45 per period")  # fmt: skip
        common.save(name, res)
    log(f"  solve_ivp: {cases['solve_ivp']['s_per_trajectory']:.3g} s per trajectory")
    if "loop_of_jitted" not in cases:
        full = jax.jit(lambda x: jh.simulate(plant.with_payload(x), ctrl, ref, T_FINAL, DT, save_every=N_STEPS).summary.rms_error)
        xs = payloads(loop_samples)
        jax.block_until_ready(full(xs[0]))
        t = common.time_python(lambda: [jax.block_until_ready(full(x)) for x in xs], repeats=repeats, budget_s=budget_s)
        per = t["median_s"] / loop_samples
        cases["loop_of_jitted"] = dict(timing=t, samples=loop_samples, s_per_trajectory=per, trajectories_per_s=1 / per)
        common.save(name, res)
    log(f"  loop of jitted single rollouts: {cases['loop_of_jitted']['trajectories_per_s']:.1f} traj/s")
    for b in batches:
        key = f"numpy/{b}"
        if key not in cases:
            xs = np.asarray(payloads(b))
            t = common.time_python(lambda: numpy_model.numpy_rollout(plant, ctrl, ref, xs, numpy_steps * DT, DT),
                                   repeats=repeats, budget_s=budget_s)  # fmt: skip
            per = t["median_s"] / b * (N_STEPS / numpy_steps)
            cases[key] = dict(timing=t, batch=b, steps_timed=numpy_steps, s_per_trajectory=per, trajectories_per_s=1 / per)
            common.save(name, res)
        log(f"  numpy batch {b}: {cases[key]['trajectories_per_s']:.2f} traj/s")
    return res


# --- roofline ----------------------------------------------------------------
def _flops(fn, *args):
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan")))


def roofline(batch, fresh, log, throughput_res=None):
    """FLOPs per sample-step from XLA's cost analysis against the measured matmul rate.

    cost_analysis counts a loop body once: the rollout's scan body once, and
    inside it diffrax's Runge-Kutta stage loop once. So the step is costed in
    parts: the plant right-hand side (x 4 RK4 stages) and the rest of a control
    period (controller, load pressure, checks, statistics), each compiled
    alone, and checked against the whole rollout's figure (which counts one stage).
    """
    name = "roofline"
    plant, ctrl, ref = setup()
    xs = payloads(batch)
    x0 = jnp.tile(ref.motor_state(0.5, ctrl.n_g)[0], (batch, 1))
    u0 = jnp.ones((batch, plant.n_joints))
    from jaxhydro.kernels.plant import PlantKernel

    kernel_rhs = lambda xi, x, u: PlantKernel.build(plant.with_payload(xi)).rhs(tuple(x), tuple(u))
    rhs = _flops(jax.vmap(kernel_rhs), xs, x0, u0) / batch
    state = jax.vmap(lambda x: ctrl.init(0.0, x, ref))(x0)

    def rest(xi, x, st):
        p = plant.with_payload(xi)
        u, info, st = ctrl.step(st, 0.5, x, ref)
        return u, info.sigma, st, p.load_pressure(x), p.joint_angles(x) - ref(0.5)[0]

    other = _flops(jax.vmap(rest), xs, x0, state) / batch
    rk4_axpy = 4 * 2 * 3 * plant.n_joints  # stage combinations, negligible
    per_step = 4 * rhs + other + rk4_axpy
    whole_once = _flops(batch_rollout(plant, ctrl, ref), xs) / batch
    tp = (throughput_res or common.load("throughput")).get("cases", {}).get(f"float64/2dev/{batch}")
    peak = common.matmul_gflops()
    achieved = per_step * tp["sample_steps_per_s"] / 1e9 if tp else float("nan")
    res = dict(
        machine=common.machine(), batch=batch,
        flops_rhs=rhs, flops_rest_of_period=other, flops_per_sample_step=per_step,
        flops_rollout_cost_analysis_loop_bodies_once=whole_once,
        flops_per_trajectory=per_step * N_STEPS,
        sample_steps_per_s=tp["sample_steps_per_s"] if tp else None,
        achieved_gflops=achieved, matmul_gflops_float64=peak, fraction_of_matmul=achieved / peak,
    )  # fmt: skip
    common.save(name, res)
    log(f"  roofline: {per_step:.0f} FLOP/sample-step (rhs {rhs:.0f} x 4 + {other:.0f}), achieved "
        f"{achieved:.2f} GFLOP/s, matmul {peak:.1f} GFLOP/s -> {100 * achieved / peak:.1f} %")  # fmt: skip
    return res


# --- gradient ----------------------------------------------------------------
# the gradient benchmarks' parameters: PISMC's (poles, log gammas, log delta) at the defaults
THETA0 = (jnp.array([[-80.0, -100.0, -120.0]] * 3), jnp.log(jnp.array([1e3, 1e5, 1e5])), jnp.log(2e4))


def gains_cost(horizon, checkpoint):
    """(theta, payloads (B,)) -> mean RMS error of the batch, PISMC designed from theta
    (`THETA0`'s form) on the nominal plant: what the gradient benchmarks differentiate."""
    plant, _, ref = setup()

    def cost(theta, xs):
        poles, log_gammas, log_delta = theta
        c = jh.PISMC.design(jh.default_plant(), ref, poles=poles, gammas=jnp.exp(log_gammas), delta=jnp.exp(log_delta))
        rms, _ = batch_rollout(plant, c, ref, t_final=horizon, checkpoint=checkpoint)(xs)
        return jnp.mean(rms)

    return cost


def gradient(horizons, batch, repeats, budget_s, fresh, log, devices=(1,), max_temp_gb=12.0):
    """d(mean RMS error of a batch)/d(poles, log gammas, log delta) through design and
    rollout, against the forward pass of the same batch; peak memory from XLA; the
    gradient's compile time in all and as its trace, lowering and XLA compile. The batch
    on one device (cases "<horizon>s/<scheme>") and split over d devices as the throughput
    benchmark places it ("<horizon>s/<scheme>/<d>dev", each device's share of the
    batch rolled out by one program: `jax.jit` partitions it)."""
    name = "gradient"
    res = {} if fresh else common.load(name)
    res["machine"] = common.machine()
    res.setdefault("cases", {})
    theta0 = THETA0

    for horizon, d, ckpt in ((h, d, c) for h in horizons for d in devices for c in (True, False)):
        key = f"{horizon:g}s/{'checkpoint' if ckpt else 'plain'}" + (f"/{d}dev" if d > 1 else "")
        if batch % d or key in res["cases"]:
            log(f"  gradient {key}: done before, kept" if key in res["cases"] else f"  gradient {key}: batch {batch} does not split")
            continue
        xs = sharded(payloads(batch), d) if d > 1 else payloads(batch)
        cost = gains_cost(horizon, ckpt)
        grad_fn = jax.grad(cost)
        t0 = time.perf_counter()  # the gradient's trace, lowering and XLA compile, timed apart
        traced = jax.jit(grad_fn).trace(theta0, xs)
        t1 = time.perf_counter()
        lowered = traced.lower()
        t2 = time.perf_counter()
        compiled = lowered.compile()
        t3 = time.perf_counter()
        grad_compile = t3 - t0
        mem = compiled.memory_analysis()
        temp_gb = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes) / 1e9
        case = dict(horizon_s=horizon, checkpoint=ckpt, batch=batch, devices=d, peak_memory_gb_xla=temp_gb,
                    gradient_compile_s=grad_compile, gradient_trace_s=t1 - t0, gradient_lower_s=t2 - t1,
                    gradient_xla_s=t3 - t2)  # fmt: skip
        if temp_gb > max_temp_gb:
            case["skipped"] = f"needs {temp_gb:.1f} GB > {max_temp_gb} GB allowed here"
        else:
            t0 = time.perf_counter()
            forward = jax.jit(cost).lower(theta0, xs).compile()
            f_compile = time.perf_counter() - t0
            t = common.time_interleaved(dict(gradient=compiled, forward=forward), theta0, xs,
                                        repeats=repeats, budget_s=budget_s)  # fmt: skip
            g_t, f_t = t["gradient"], dict(compile_s=f_compile, **t["forward"])
            case.update(gradient=g_t, forward=f_t, ratio=g_t["median_s"] / f_t["median_s"],
                        ratio_of_minima=g_t["min_s"] / f_t["min_s"])  # fmt: skip
        res["cases"][key] = case
        common.save(name, res)
        msg = case.get("skipped") or f"grad/forward {case['ratio']:.2f} (of minima {case['ratio_of_minima']:.2f})"
        log(f"  gradient {key}: {msg}, peak memory {temp_gb:.3f} GB, gradient compile {grad_compile:.1f} s (trace "
            f"{case['gradient_trace_s']:.1f}, lowering {case['gradient_lower_s']:.1f}, XLA {case['gradient_xla_s']:.1f})")
    return res


def thunks(batch, horizon, repeats, budget_s, log):
    """What one control period costs XLA, forward against gradient (the gradient benchmark's
    cost, per-step rematerialised scheme, one device): kernels and arithmetic per period in
    the optimised HLO (`hlo.per_period`), XLA's cost analysis (loop bodies counted once), and the two
    programs timed in alternation. One case, so it always reruns (no --fresh needed)."""
    from . import hlo

    xs, theta0, cost = payloads(batch), THETA0, gains_cost(horizon, checkpoint=False)
    n_steps = int(round(horizon / DT))
    res = dict(machine=common.machine(), batch=batch, horizon_s=horizon, programs={})
    compiled = {}
    for name, fn in (("forward", cost), ("gradient", jax.grad(cost))):
        lowered = jax.jit(fn).lower(theta0, xs)
        compiled[name] = lowered.compile()
        ca = compiled[name].cost_analysis()
        ca = ca[0] if isinstance(ca, list) else ca
        before, after = hlo.arithmetic(lowered.as_text(dialect="hlo")), hlo.arithmetic(compiled[name].as_text())
        res["programs"][name] = dict(
            thunks_per_period=hlo.per_period(compiled[name].as_text(), n_steps),
            cost_analysis={k: float(ca.get(k, 0.0)) for k in ("flops", "transcendentals", "bytes accessed")},
            arithmetic_ops=dict(lowered=sum(before.values()), optimised=sum(after.values())),
        )  # fmt: skip
    t = common.time_interleaved(compiled, theta0, xs, repeats=repeats, budget_s=budget_s)
    fwd, grad = res["programs"]["forward"], res["programs"]["gradient"]
    for name in compiled:
        res["programs"][name]["time"] = t[name]
    res["ratios"] = dict(
        time_of_minima=t["gradient"]["min_s"] / t["forward"]["min_s"],
        thunks=grad["thunks_per_period"]["total"] / fwd["thunks_per_period"]["total"],
        arithmetic=grad["thunks_per_period"]["arithmetic"] / fwd["thunks_per_period"]["arithmetic"],
        **{k: grad["cost_analysis"][k] / fwd["cost_analysis"][k] for k in fwd["cost_analysis"] if fwd["cost_analysis"][k]},
    )  # fmt: skip
    common.save("thunks", res)
    log(f"  thunks per period: forward {fwd['thunks_per_period']['total']}, gradient "
        f"{grad['thunks_per_period']['total']} ({res['ratios']['thunks']:.2f}x); time {res['ratios']['time_of_minima']:.2f}x; "
        f"flops {res['ratios']['flops']:.2f}x")  # fmt: skip
    log(f"  arithmetic per period (`hlo.per_period`): forward {fwd['thunks_per_period']['arithmetic']}, gradient "
        f"{grad['thunks_per_period']['arithmetic']} ({res['ratios']['arithmetic']:.2f}x)")  # fmt: skip
    for name in compiled:  # what XLA's fusion copied (`hlo.arithmetic`)
        ops = res["programs"][name]["arithmetic_ops"]
        log(f"  {name}: {ops['optimised']} multiplies/adds/subtracts in the optimised program, "
            f"{ops['lowered']} lowered ({ops['optimised'] / ops['lowered']:.2f}x)")
    return res


def tuning_step(batch, repeats, budget_s, fresh, log, t_final=T_FINAL):
    """One step of `jaxhydro tune` as it runs: `tuning.value_and_grad` of the default
    objective (PISMC's 13 fixed gains, paper's uncertainty, batch sharded over the local
    devices) against `tuning.forward` of the same batch, for each reverse-mode scheme of
    the loop: sqrt(n) segments (`checkpoint=True`) and per-step rematerialisation (what
    tuning uses while it keeps at most 1 GB, `worstcase.use_segments`); and the tail step of
    `tune(tail=16)` (per-step scheme: a forward pass over the batch, the reverse pass over
    its 16 costliest samples, `tuning.tail_value_and_grad`; at the exact CVaR of 10 % the
    same gradient for batches up to 160). The first call of each (trace + compile + run) is
    timed apart; then the programs run in alternation."""
    from jaxhydro.reproduce import PAPER_MOTION
    from jaxhydro.studies import Uncertainty, tuning

    name = "tuning_step"
    res = {} if fresh else common.load(name)
    res["machine"] = common.machine()
    res.setdefault("cases", {})
    key = f"{t_final:g}s/batch{batch}"
    if key in res["cases"]:
        log(f"  tuning step {key}: done before, kept")
        return res
    ref, plant, unc = jh.CycloidalReference(**PAPER_MOTION), jh.default_plant(), Uncertainty.paper_default()
    g0 = tuning.initial_gains("pismc", plant, ref)
    draws = tuning.evaluation_draws(unc, plant, 0, batch)
    programs, first = {}, {}
    for scheme, checkpoint in (("segments", True), ("per_step", False)):
        obj = tuning.make_objective(plant, g0, ref, unc, t_final=t_final, checkpoint=checkpoint)
        for kind, fn in (("gradient", tuning.value_and_grad), ("forward", tuning.forward)):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(obj, g0, draws))
            first[f"{scheme}/{kind}"] = time.perf_counter() - t0
            programs[f"{scheme}/{kind}"] = lambda *a, fn=fn, obj=obj: fn(obj, *a)
    tail = 16
    if batch > tail:
        step = lambda g, d, obj=obj: tuning.tail_value_and_grad(obj, g, d, tail)[:2]
        t0 = time.perf_counter()
        jax.block_until_ready(step(g0, draws))
        first["tail/gradient"] = time.perf_counter() - t0
        programs["tail/gradient"] = step
    t = common.time_interleaved(programs, g0, draws, repeats=repeats, budget_s=budget_s)
    case = dict(batch=batch, t_final_s=t_final, devices=jax.device_count(), first_call_s=first, times=t)
    for scheme in ("segments", "per_step") + (("tail",) if "tail/gradient" in t else ()):
        g, f = t[f"{scheme}/gradient"], t[f"{'per_step' if scheme == 'tail' else scheme}/forward"]
        case[f"{scheme}_ratio"] = g["median_s"] / f["median_s"]
        case[f"{scheme}_ratio_of_minima"] = g["min_s"] / f["min_s"]
        log(f"  tuning step {key} {scheme}: value+grad {g['median_s']:.3f} s (min {g['min_s']:.3f}), forward "
            f"{f['median_s']:.3f} s, ratio {case[scheme + '_ratio']:.2f} (of minima {case[scheme + '_ratio_of_minima']:.2f}), "
            f"first call {first[scheme + '/gradient']:.1f} s")  # fmt: skip
    res["cases"][key] = case
    common.save(name, res)
    return res


# --- Monte Carlo study, end to end ---------------------------------------------
def _peak_rss_gb(proc, every_s=0.05):
    """The child's peak resident memory (GB): /proc/PID/status VmHWM, polled until it exits
    (None where /proc is not there). Not wait4's ru_maxrss: a forked child counts the
    parent's resident pages at the fork, so after the gradient benchmark in the same
    process a Monte Carlo child read 4.1 GB whatever it used."""
    import os
    import pathlib

    status, peak = pathlib.Path(f"/proc/{proc.pid}/status"), None
    # WNOWAIT: an exited child stays a zombie, for the caller's wait4 to collect
    while os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None:
        try:
            hwm = next(line for line in status.read_text().splitlines() if line.startswith("VmHWM:"))
            peak = max(peak or 0.0, int(hwm.split()[1]) / 2**20)
        except (OSError, StopIteration, ValueError):
            pass
        time.sleep(every_s)
    return peak


def montecarlo(sizes, chunk, fresh, log, controllers="pismc"):
    """`jaxhydro montecarlo` (default uncertainty) as a user runs it: a fresh process per
    size, no persistent XLA cache (compilation included), peak RSS polled (`_peak_rss_gb`)."""
    import json
    import os
    import pathlib
    import subprocess
    import sys
    import tempfile

    name = "montecarlo"
    res = {} if fresh else common.load(name)
    res.setdefault("cases", {})
    res["machine"] = common.machine()
    res["setup"] = dict(command="jaxhydro montecarlo --samples N --controllers pismc --gradient-for none",
                        uncertainty="paper default", chunk=chunk, t_final_s=T_FINAL, dt_s=DT)  # fmt: skip
    for n in sizes:
        key = f"{controllers}/{n}"
        if key in res["cases"]:
            log(f"  montecarlo {key}: done before, kept")
            continue
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "jaxhydro.cli", "montecarlo", "--samples", str(n), "--chunk", str(chunk),
                   "--controllers", controllers, "--gradient-for", "none", "--quiet", "--out", tmp]  # fmt: skip
            start = time.perf_counter()
            proc = subprocess.Popen(cmd, env={**os.environ, "JAXHYDRO_XLA_CACHE": "0"}, stdout=subprocess.DEVNULL)
            peak = _peak_rss_gb(proc)
            _, status, usage = os.wait4(proc.pid, 0)
            wall = time.perf_counter() - start
            if status:
                raise RuntimeError(f"{' '.join(cmd)} failed ({status})")
            summary = json.loads((pathlib.Path(tmp) / "summary.json").read_text())
        c = summary["controllers"][controllers.split(",")[0]]
        case = dict(
            n_samples=n, study_wall_s=summary["wall_s"], process_wall_s=wall,
            trajectories_per_s=summary["trajectories_per_s"],
            peak_rss_gb=peak if peak is not None else usage.ru_maxrss / 2**20,
            devices=summary["devices"], worst_joint_max_error_rad=c["worst_joint_max_error_rad"],
            worst_joint_rms_error_rad=c["worst_joint_rms_error_rad"], n_chattering=c["n_chattering"],
            n_failed=c["n_failed"],
        )  # fmt: skip
        res["cases"][key] = case
        common.save(name, res)
        log(f"  montecarlo {key}: {case['trajectories_per_s']:.0f} traj/s over the study "
            f"({case['study_wall_s']:.1f} s, process {wall:.1f} s), peak RSS {case['peak_rss_gb']:.2f} GB")  # fmt: skip
    return res
