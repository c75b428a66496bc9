"""The reference implementation of the rollout: arrays, `Plant.rhs` and diffrax.

`simulate_reference` runs the sampled loop (a diffrax solver, RK4 by default,
over each control period) for any `AbstractPlant`, and the continuous-time
loop (adaptive Tsit5). `jaxhydro.simulate` is the entry point; the fast
kernel (`fast.py`) is tested against this.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..plant import saturate
from ..utils import batched_like
from . import feedback as fb
from .results import Acc, SimResult, Status, bookkeep, sample_check


class RK4(diffrax.AbstractERK):
    """The classic fourth-order Runge-Kutta method as a diffrax solver (fixed steps:
    no error estimate).

    Like every diffrax Runge-Kutta solver it runs its stages in a checkpointed
    loop: reverse-mode gradients work, forward mode (jax.jvp) through a rollout
    does not. (A hand-unrolled RK4 compiles slower and runs no faster.)
    """

    tableau: ClassVar[diffrax.ButcherTableau] = diffrax.ButcherTableau(
        c=np.array([0.5, 0.5, 1.0]),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    )
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        return 4


@eqx.filter_jit
def _plant_rhs_traced_once(plant, y, u):
    """The rate of the integrated state under the held command u: `plant.rhs(x, u)`, or with a
    valve that has dynamics (y = (x, spool states)) the plant at the spool's opening and the
    spool's rate. Jitted as a function of its own: diffrax traces a vector field several
    times (shapes, the solver's state, its stages), and each call after the first finds
    this one traced (JAX's cache); XLA inlines the calls."""
    valve = plant.valve
    if not valve.n_states:
        return plant.rhs(y, u)
    x, z = y
    u = saturate(u, plant.input_limit)
    return plant.opening_rhs(x, valve.opening(z, u)), valve.rate(z, u)


def _integrate_period(plant, solver, x, u, t0, dt, substeps):
    """x(t0 + dt) under the held input u: `substeps` fixed solver steps (x: the plant's state,
    or (state, spool states) where the valve has dynamics)."""
    term = diffrax.ODETerm(lambda t, y, args: _plant_rhs_traced_once(plant, y, args))
    h = dt / substeps

    def one(i, carry):
        y, state = carry
        ta = t0 + i * h
        y, _, _, state, _ = solver.step(term, ta, ta + h, y, u, state, made_jump=False)
        return y, state

    carry = (x, solver.init(term, t0, t0 + h, x, u))
    if substeps == 1:  # no loop: lets XLA fuse the step into the control period
        return one(0, carry)[0]
    return jax.lax.fori_loop(0, substeps, one, carry)[0]


@eqx.filter_jit
def simulate_reference(plant, controller, reference, x0, max_error, feedback=None, cfg=None, spec=None) -> SimResult:
    """The rollout on arrays (`plant.rhs`, diffrax; `feedback`: the loop's
    `rollout.feedback.Feedback`, or None). In continuous mode with `spec` (the arm's
    `ArmSpec`), the plant's right-hand side is the fast kernel's (the same values)."""
    if cfg.mode == "continuous":
        return _simulate_continuous(plant, controller, reference, x0, max_error, cfg, spec)
    dtype = x0.dtype
    dt = jnp.asarray(cfg.dt, dtype)
    n_g = controller.n_g

    def observe(k, x, cstate, status, t_stop, acc):
        """Sample k: control, checks, statistics. Returns the sample's record, whether the
        run is still alive, and the updated bookkeeping."""
        t = k * dt
        cstate, est, pending = cstate
        q, q_ref, p_l = plant.joint_angles(x), reference(t)[0], plant.load_pressure(x)
        x_seen, est = fb.seen_state(feedback, plant, est, k, x, q, p_l, dt, n_g)
        u_cmd, info, cstate_new = controller.step(cstate, t, x_seen, reference)
        if pending:  # the command of `delay` periods ago is applied; this one waits its turn
            u_cmd, pending = fb.delayed(pending, tuple(u_cmd))
            u_cmd = jnp.stack(u_cmd)
        cstate_new = (cstate_new, est, pending)
        u = saturate(u_cmd, plant.input_limit)
        code = sample_check(x, q - q_ref, p_l, _stop_pressure(plant, cfg), max_error)
        alive, status, t_stop, acc = bookkeep(code, t, status, t_stop, acc, q - q_ref, u_cmd, p_l, plant.input_limit)
        return (t, x, q, q_ref, u, info.sigma, p_l), alive, cstate_new, status, t_stop, acc

    spools = plant.valve.n_states > 0  # then the integrated state is (x, the spool states)
    plant_state = (lambda y: y[0]) if spools else (lambda y: y)

    def sample(carry, k):
        """Sample k, then the plant over one period under the held input."""
        y, cstate, status, t_stop, acc = carry
        record, alive, cstate_new, status, t_stop, acc = observe(k, plant_state(y), cstate, status, t_stop, acc)
        y_next = _integrate_period(plant, cfg.solver, y, record[4], k * dt, dt, cfg.substeps)
        keep = lambda new, old: jnp.where(alive, new, old)  # freeze a failed run
        carry = (jax.tree_util.tree_map(keep, y_next, y), jax.tree_util.tree_map(keep, cstate_new, cstate),
                 status, t_stop, acc)  # fmt: skip
        return carry, record

    if cfg.checkpoint:
        sample = jax.checkpoint(sample)

    def block(carry, k0):
        carry, records = jax.lax.scan(sample, carry, k0 + jnp.arange(cfg.save_every))
        return carry, jax.tree_util.tree_map(lambda a: a[0], records)

    z = jnp.zeros((), dtype)
    p_l0 = plant.load_pressure(x0) if feedback is not None else None
    loop = fb.start(feedback, plant, x0, plant.joint_angles(x0), p_l0, dt, n_g, cfg.delay, plant.n_joints, z)
    cstate = (controller.init(z, x0, reference), *loop)
    t_final = cfg.n_steps * dt
    y0 = (x0, plant.valve.initial_state(jnp.zeros(plant.n_joints, dtype))) if spools else x0
    carry = (y0, cstate, jnp.asarray(Status.FINISHED), t_final, Acc.zeros(jnp.zeros(plant.n_joints, dtype)))
    carry = batched_like(carry, (plant, controller, reference, x0))
    n_blocks = cfg.n_steps // cfg.save_every
    carry, records = jax.lax.scan(block, carry, jnp.arange(n_blocks) * cfg.save_every)
    # the final sample at t_final: the state reached and the control it would command
    y, cstate, status, t_stop, acc = carry
    final, _, _, status, t_stop, acc = observe(cfg.n_steps, plant_state(y), cstate, status, t_stop, acc)
    ts, xs, qs, qrefs, us, sigmas, pls = (jnp.concatenate([a, b[None]]) for a, b in zip(records, final))
    return SimResult(
        t=ts, x=xs, q=qs, q_ref=qrefs, u=us, sigma=sigmas, load_pressure=pls,
        status=status, t_stop=t_stop, summary=acc.summary(plant.input_limit),
    )  # fmt: skip


def _stop_pressure(plant, cfg):
    """|P_L| beyond which a run stops: the supply pressure times `cfg.pressure_limit`."""
    return plant.supply_pressure * cfg.pressure_limit  # x 1.0 is Ps exactly


def _plant_rhs(plant, spec):
    """x, u (commanded) -> Xdot: `plant.rhs`, or the fast kernel's where spec is given."""
    if spec is None:
        return plant.rhs
    from ..kernels.plant import PlantKernel

    kern = PlantKernel.build(plant, spec)
    return lambda x, u: jnp.stack(kern.rhs(tuple(x), tuple(saturate(u, plant.u_max))))


def _law_at(t, x, xi, controller, reference):
    """The continuous loop's controller at time t (`at`), the desired state Xd(t), and the
    law's (U, info) at state x and integral state xi."""
    xd, jd = controller.desired(t, reference)
    now = controller.at(t)
    return now, xd, now.law(x, xd, jd, xi)


@eqx.filter_jit
def _closed_loop_rhs(t, y, plant, controller, reference, spec):
    """d(x, xi)/dt of the continuous loop, jitted so that diffrax's repeated traces of its
    vector field find it traced (`_plant_rhs_traced_once`)."""
    x, xi = y
    now, xd, (u, _) = _law_at(t, x, xi, controller, reference)
    return _plant_rhs(plant, spec)(x, u), now.integrand(x, xd)


def _simulate_continuous(plant, controller, reference, x0, max_error, cfg, spec=None) -> SimResult:
    dtype = x0.dtype
    n = plant.n_joints

    def control(t, x, xi):
        return _law_at(t, x, xi, controller, reference)[2]

    def rhs(t, y, args):
        return _closed_loop_rhs(t, y, plant, controller, reference, spec)

    t0 = jnp.zeros((), dtype)
    xd0, _ = controller.desired(t0, reference)
    y0 = (x0, jnp.zeros_like(controller.at(t0).integrand(x0, xd0)))
    ts = jnp.arange(cfg.n_steps + 1, dtype=dtype) * cfg.dt
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs), cfg.solver, ts[0], ts[-1], cfg.dt / 4, y0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(
            rtol=cfg.rtol, atol=cfg.atol, jump_ts=reference.breakpoints
        ),
        max_steps=cfg.max_solver_steps, throw=False,
    )  # fmt: skip
    xs, xis = sol.ys
    u_cmd, info = jax.vmap(control)(ts, xs, xis)
    q = jax.vmap(plant.joint_angles)(xs)
    q_ref = jax.vmap(lambda t: reference(t)[0])(ts)
    p_l = jax.vmap(plant.load_pressure)(xs)
    codes = jax.vmap(lambda x, e, p: sample_check(x, e, p, _stop_pressure(plant, cfg), max_error))(xs, q - q_ref, p_l)
    codes = jnp.where(sol.result == diffrax.RESULTS.successful, codes, Status.SOLVER_FAILED)
    bad = codes != Status.FINISHED
    first = jnp.argmax(bad)
    status = jnp.where(jnp.any(bad), codes[first], Status.FINISHED)
    t_stop = jnp.where(jnp.any(bad), ts[first], ts[-1])
    alive = ~bad & (jnp.arange(len(ts)) < jnp.where(jnp.any(bad), first, len(ts)))
    # freeze after a failure, as the sampled mode does
    hold = lambda a: jnp.where(alive.reshape((-1,) + (1,) * (a.ndim - 1)), a, a[jnp.maximum(first - 1, 0)])
    xs, q, u_cmd, sigma, p_l = hold(xs), hold(q), hold(u_cmd), hold(info.sigma), hold(p_l)
    acc = Acc.zeros(jnp.zeros(n, dtype))
    acc = jax.lax.fori_loop(  # the same statistics over the samples
        0, len(ts), lambda i, a: a.update(alive[i], q[i] - q_ref[i], u_cmd[i], p_l[i], plant.input_limit), acc
    )
    u = saturate(u_cmd, plant.input_limit)
    return SimResult(
        t=ts, x=xs, q=q, q_ref=q_ref, u=u, sigma=sigma, load_pressure=p_l,
        status=status, t_stop=t_stop, summary=acc.summary(plant.input_limit),
    )  # fmt: skip
