"""Closed-loop rollout: plant + controller + reference -> `SimResult`.

Two modes:

* ``"sampled"`` (default): the loop a real controller runs. The control is
  computed every `dt` seconds and held (zero-order hold) while the plant is
  integrated over the period by `substeps` fixed steps of a diffrax solver
  (classic RK4 by default), all inside `lax.scan`.
* ``"continuous"``: the control law evaluated continuously and the controller's
  integral state integrated with the plant by an adaptive diffrax solver
  (Tsit5); meant for smooth switching functions, to check the sampled loop.

The rollout is a pure function of pytrees: it jit-compiles, vmaps over plants
(payloads, parameters) and controllers, and differentiates end to end
(`checkpoint=True` rematerialises each control period in the backward pass).

A run that goes wrong stops being integrated: from the first sample where the
state is non-finite, the tracking error exceeds `max_error`, or |P_L| exceeds
the supply pressure, the state is frozen and `status` says why (`Status`);
`t_stop` is the time of that first failing sample (t_final for a run that
finished). Arrays therefore stay finite.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .controller import AbstractController
from .plant import AbstractPlant, saturate


class RK4(diffrax.AbstractERK):
    """The classic fourth-order Runge-Kutta method as a diffrax solver (fixed steps:
    no error estimate).

    Like every diffrax Runge-Kutta solver it runs its stages in a checkpointed
    loop: reverse-mode gradients work, forward mode (jax.jvp) through a rollout
    does not. (A hand-unrolled RK4 was tried: 2x the compile time, no faster.)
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


class Status:
    """Per-run outcome codes of `SimResult.status`."""

    FINISHED = 0  # ran to t_final
    NONFINITE = 1  # NaN or inf in the state
    DIVERGED = 2  # tracking error beyond max_error
    OVERPRESSURE = 3  # |P_L| beyond the supply pressure
    SOLVER_FAILED = 4  # continuous mode: the adaptive solver gave up
    NAMES: ClassVar = {0: "finished", 1: "non-finite", 2: "diverged", 3: "pressure beyond supply", 4: "solver failed"}

    @classmethod
    def name(cls, code) -> str:
        return cls.NAMES[int(code)]


class Summary(eqx.Module):
    """Running statistics over every control sample up to t_stop (not only the saved ones).

    All (N,) per joint: rms_error, max_error (rad), rms_u (V), u_total_variation (V)
    of the applied input, peak_load_pressure (Pa), saturated_fraction (of samples
    whose commanded |U| exceeds U_max).
    """

    rms_error: Float[Array, " n"]
    max_error: Float[Array, " n"]
    rms_u: Float[Array, " n"]
    u_total_variation: Float[Array, " n"]
    peak_load_pressure: Float[Array, " n"]
    saturated_fraction: Float[Array, " n"]


class SimResult(eqx.Module):
    """A rollout. S saved samples, N joints.

    t (S,) s; x (S, 3N) state; q, q_ref, error = q - q_ref (S, N) rad;
    u (S, N) V applied (after the valve limit); sigma (S, N); load_pressure (S, N) Pa;
    status () int (see `Status`); t_stop () s; summary: `Summary`.
    """

    t: Float[Array, " s"]
    x: Float[Array, "s m"]
    q: Float[Array, "s n"]
    q_ref: Float[Array, "s n"]
    u: Float[Array, "s n"]
    sigma: Float[Array, "s n"]
    load_pressure: Float[Array, "s n"]
    status: Int[Array, ""]
    t_stop: Float[Array, ""]
    summary: Summary

    @property
    def error(self):
        return self.q - self.q_ref

    @property
    def ok(self):
        return self.status == Status.FINISHED


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """The static (compile-time) settings of a rollout."""

    n_steps: int
    dt: float
    substeps: int
    mode: str
    save_every: int
    solver: diffrax.AbstractSolver
    rtol: float
    atol: float
    checkpoint: bool
    max_solver_steps: int


def _check_config(t_final, dt, substeps, mode, save_every, max_error) -> int:
    for name, v in (("t_final", t_final), ("dt", dt)):
        if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive finite number of seconds, got {v!r}")
    if t_final < dt:
        raise ValueError(f"t_final ({t_final} s) must be at least dt ({dt} s)")
    n_steps = int(round(t_final / dt))
    if abs(n_steps * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(f"t_final ({t_final} s) must be a whole number of control periods dt ({dt} s)")
    if not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    if mode not in ("sampled", "continuous"):
        raise ValueError(f"mode must be 'sampled' or 'continuous', got {mode!r}")
    if not isinstance(save_every, (int, np.integer)) or save_every < 1 or n_steps % save_every:
        raise ValueError(
            f"save_every must be an integer >= 1 that divides the {n_steps} steps, got {save_every!r}"
        )
    if not max_error > 0:
        raise ValueError(f"max_error must be > 0 rad, got {max_error!r}")
    return n_steps


def simulate(
    plant: AbstractPlant,
    controller: AbstractController,
    reference,
    t_final: float = 3.0,
    dt: float = 1e-3,
    *,
    substeps: int = 1,
    mode: str = "sampled",
    x0=None,
    save_every: int = 1,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = 1e-9,
    atol: float = 1e-9,
    max_error: float = float(np.pi),
    checkpoint: bool = False,
    max_solver_steps: int = 1_000_000,
) -> SimResult:
    """Run the closed loop from t = 0 to t_final (s), control period dt (s).

    x0 defaults to the reference's initial state Xd(0) (a start on the
    reference). In "continuous" mode `solver` defaults to Tsit5 with a PID
    step-size controller (rtol, atol) that steps onto the reference's
    breakpoints; samples are still reported every dt. Every setting is checked
    before anything is traced; bad values raise ValueError.
    """
    n_steps = _check_config(t_final, dt, substeps, mode, save_every, max_error)
    n = plant.n_joints
    if reference.n_joints != n:
        raise ValueError(f"reference has {reference.n_joints} joints, the plant {n}")
    if solver is None:
        solver = RK4() if mode == "sampled" else diffrax.Tsit5()
    cfg = RolloutConfig(
        n_steps=n_steps, dt=float(dt), substeps=int(substeps), mode=mode,
        save_every=int(save_every), solver=solver, rtol=float(rtol), atol=float(atol),
        checkpoint=bool(checkpoint),
        max_solver_steps=int(max_solver_steps),
    )  # fmt: skip
    if x0 is None:
        x0 = reference.motor_state(jnp.zeros((), dtype=controller.n_g.dtype), controller.n_g)[0]
    x0 = jnp.asarray(x0)
    if x0.shape != (3 * n,):
        raise ValueError(f"x0 must have shape ({3 * n},), got {x0.shape}")
    return _simulate(plant, controller, reference, x0, jnp.asarray(max_error, x0.dtype), cfg)


class _Acc(eqx.Module):
    """Accumulators behind `Summary`."""

    count: Float[Array, ""]
    sq_err: Float[Array, " n"]
    max_err: Float[Array, " n"]
    sq_u: Float[Array, " n"]
    tv_u: Float[Array, " n"]
    u_prev: Float[Array, " n"]
    peak_p: Float[Array, " n"]
    n_sat: Float[Array, " n"]

    @classmethod
    def zeros(cls, n, dtype):
        z = jnp.zeros(n, dtype)
        return cls(jnp.zeros((), dtype), z, z, z, z, z, z, z)

    def update(self, alive, err, u_cmd, p_l, u_max):
        """Add one sample; u_cmd is the commanded input, the statistics use the applied one."""
        a = alive.astype(err.dtype)
        u = saturate(u_cmd, u_max)
        first = self.count == 0
        return _Acc(
            count=self.count + a,
            sq_err=self.sq_err + a * err**2,
            max_err=jnp.where(alive, jnp.maximum(self.max_err, jnp.abs(err)), self.max_err),
            sq_u=self.sq_u + a * u**2,
            tv_u=self.tv_u + a * jnp.where(first, 0.0, jnp.abs(u - self.u_prev)),
            u_prev=jnp.where(alive, u, self.u_prev),
            peak_p=jnp.where(alive, jnp.maximum(self.peak_p, jnp.abs(p_l)), self.peak_p),
            n_sat=self.n_sat + a * (jnp.abs(u_cmd) > u_max),
        )

    def summary(self) -> Summary:
        c = jnp.maximum(self.count, 1.0)
        return Summary(
            rms_error=jnp.sqrt(self.sq_err / c), max_error=self.max_err,
            rms_u=jnp.sqrt(self.sq_u / c), u_total_variation=self.tv_u,
            peak_load_pressure=self.peak_p, saturated_fraction=self.n_sat / c,
        )  # fmt: skip


def _sample_check(plant, x, q_err, p_l, max_error):
    """Status code of the sample (FINISHED = nothing wrong)."""
    nonfinite = ~(jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(p_l)))
    diverged = jnp.any(jnp.abs(q_err) > max_error)
    over = jnp.any(jnp.abs(p_l) > plant.supply_pressure)
    return jnp.select(
        [nonfinite, diverged, over],
        [Status.NONFINITE, Status.DIVERGED, Status.OVERPRESSURE],
        Status.FINISHED,
    )


def _integrate_period(plant, solver, x, u, t0, dt, substeps):
    """x(t0 + dt) under the held input u: `substeps` fixed solver steps."""
    term = diffrax.ODETerm(lambda t, y, args: plant.rhs(y, args))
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
def _simulate(plant, controller, reference, x0, max_error, cfg: RolloutConfig) -> SimResult:
    if cfg.mode == "continuous":
        return _simulate_continuous(plant, controller, reference, x0, max_error, cfg)
    dtype = x0.dtype
    dt = jnp.asarray(cfg.dt, dtype)

    def observe(t, x, cstate, status, t_stop, acc):
        """The sample at time t: control, checks, statistics. Returns the sample's
        record, whether the run is still alive, and the updated bookkeeping."""
        u_cmd, info, cstate_new = controller.step(cstate, t, x, reference)
        u = saturate(u_cmd, plant.input_limit)
        q, q_ref, p_l = plant.joint_angles(x), reference(t)[0], plant.load_pressure(x)
        code = _sample_check(plant, x, q - q_ref, p_l, max_error)
        first_failure = (status == Status.FINISHED) & (code != Status.FINISHED)
        alive = (status == Status.FINISHED) & (code == Status.FINISHED)
        status = jnp.where(first_failure, code, status)
        t_stop = jnp.where(first_failure, t, t_stop)
        acc = acc.update(alive, q - q_ref, u_cmd, p_l, plant.input_limit)
        return (t, x, q, q_ref, u, info.sigma, p_l), alive, cstate_new, status, t_stop, acc

    def sample(carry, k):
        """Sample k, then the plant over one period under the held input."""
        x, cstate, status, t_stop, acc = carry
        t = k * dt
        record, alive, cstate_new, status, t_stop, acc = observe(t, x, cstate, status, t_stop, acc)
        x_next = _integrate_period(plant, cfg.solver, x, record[4], t, dt, cfg.substeps)
        keep = lambda new, old: jnp.where(alive, new, old)  # freeze a failed run
        carry = (keep(x_next, x), jax.tree_util.tree_map(keep, cstate_new, cstate), status, t_stop, acc)
        return carry, record

    if cfg.checkpoint:
        sample = jax.checkpoint(sample)

    def block(carry, k0):
        carry, records = jax.lax.scan(sample, carry, k0 + jnp.arange(cfg.save_every))
        return carry, jax.tree_util.tree_map(lambda a: a[0], records)

    cstate = controller.init(jnp.zeros((), dtype), x0, reference)
    t_final = cfg.n_steps * dt
    carry = (x0, cstate, jnp.asarray(Status.FINISHED), t_final, _Acc.zeros(plant.n_joints, dtype))
    n_blocks = cfg.n_steps // cfg.save_every
    carry, records = jax.lax.scan(block, carry, jnp.arange(n_blocks) * cfg.save_every)
    # the final sample at t_final: the state reached and the control it would command
    x, cstate, status, t_stop, acc = carry
    final, _, _, status, t_stop, acc = observe(t_final, x, cstate, status, t_stop, acc)
    ts, xs, qs, qrefs, us, sigmas, pls = (jnp.concatenate([a, b[None]]) for a, b in zip(records, final))
    return SimResult(
        t=ts, x=xs, q=qs, q_ref=qrefs, u=us, sigma=sigmas, load_pressure=pls,
        status=status, t_stop=t_stop, summary=acc.summary(),
    )  # fmt: skip


def _simulate_continuous(plant, controller, reference, x0, max_error, cfg: RolloutConfig) -> SimResult:
    dtype = x0.dtype
    n = plant.n_joints

    def control(t, x, xi):
        xd, jd = controller.desired(t, reference)
        return controller.law(x, xd, jd, xi)

    def rhs(t, y, args):
        x, xi = y
        xd, jd = controller.desired(t, reference)
        u, _ = controller.law(x, xd, jd, xi)
        return plant.rhs(x, u), controller.integrand(x, xd)

    xd0, _ = controller.desired(jnp.zeros((), dtype), reference)
    y0 = (x0, jnp.zeros_like(controller.integrand(x0, xd0)))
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
    codes = jax.vmap(lambda x, e, p: _sample_check(plant, x, e, p, max_error))(xs, q - q_ref, p_l)
    codes = jnp.where(sol.result == diffrax.RESULTS.successful, codes, Status.SOLVER_FAILED)
    bad = codes != Status.FINISHED
    first = jnp.argmax(bad)
    status = jnp.where(jnp.any(bad), codes[first], Status.FINISHED)
    t_stop = jnp.where(jnp.any(bad), ts[first], ts[-1])
    alive = ~bad & (jnp.arange(len(ts)) < jnp.where(jnp.any(bad), first, len(ts)))
    # freeze after a failure, as the sampled mode does
    hold = lambda a: jnp.where(alive.reshape((-1,) + (1,) * (a.ndim - 1)), a, a[jnp.maximum(first - 1, 0)])
    xs, q, u_cmd, sigma, p_l = hold(xs), hold(q), hold(u_cmd), hold(info.sigma), hold(p_l)
    acc = _Acc.zeros(n, dtype)
    acc = jax.lax.fori_loop(  # the same statistics over the samples
        0, len(ts), lambda i, a: a.update(alive[i], q[i] - q_ref[i], u_cmd[i], p_l[i], plant.input_limit), acc
    )
    u = saturate(u_cmd, plant.input_limit)
    return SimResult(
        t=ts, x=xs, q=q, q_ref=q_ref, u=u, sigma=sigma, load_pressure=p_l,
        status=status, t_stop=t_stop, summary=acc.summary(),
    )  # fmt: skip
