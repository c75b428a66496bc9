"""Gain-design helpers for PISMC: docs/model.md 4-5, eqs. (27)-(28), (34), (38)-(40).

* `uncertainty_bounds`: alpha = sup ||H X|| / ||X||, beta = sup ||E||, and mu,
  the smallest eigenvalue of the symmetric part of C B_bar (I + E) (C B_bar)^-1,
  estimated by sampling the payload range along the reference, with sgn(U)
  from closed-loop runs or over all 2^N sign patterns (the worst case);
* `certified_gammas`: the hitting-condition bounds with mu in the denominator
  (the algebra of (53)), beside the paper's (38)-(40) that divide by (1 + beta);
* `hitting_report`: how often sigma^T sigma' < 0 (34) held along a rollout
  outside the boundary layer.

Norms are spectral (2-norms) throughout.
"""

from __future__ import annotations

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .kernels.plant import PlantKernel, kernel_spec
from .pismc import PISMC
from .plant import Plant
from .rollout import SimResult, simulate
from .switching import safe_norm


class UncertaintyBounds(eqx.Module):
    """The uncertainty bounds of docs/model.md 4-5, per payload and over all of them.

    Attributes:
        payloads: (P,) kg.
        alpha_per_payload: (P,) sup ||H X|| / ||X|| at each payload.
        beta_per_payload: (P,) sup ||E|| at each payload.
        mu_per_payload: (P,) the smallest eigenvalue of the symmetric part of
            C B_bar (I + E) (C B_bar)^-1 at each payload.
        kappa: () the condition number of C B_bar.
    """

    payloads: Float[Array, " p"]
    alpha_per_payload: Float[Array, " p"]
    beta_per_payload: Float[Array, " p"]
    mu_per_payload: Float[Array, " p"]
    kappa: Float[Array, ""]

    @property
    def alpha(self):
        """alpha over every payload (the largest)."""
        return jnp.max(self.alpha_per_payload)

    @property
    def beta(self):
        """beta over every payload (the largest)."""
        return jnp.max(self.beta_per_payload)

    @property
    def mu(self):
        """mu over every payload (the smallest)."""
        return jnp.min(self.mu_per_payload)


def _drift_and_input_matrix(plant, spec, x, u):
    """`Plant.drift_and_input_matrix` on the fast kernel where it applies (spec not None):
    the same values, compiled in much less time."""
    if spec is None:
        return plant.drift_and_input_matrix(x, u)
    f_r, b_r = PlantKernel.build(plant, spec).drift_and_input_matrix(tuple(x), tuple(u))
    return jnp.stack(f_r), jnp.array(b_r)


def _input_matrices(plant, spec, x, us):
    """B_r(X, sgn U) for each U in `us`; on the fast kernel (spec not None) the arm's
    terms once for all of them."""
    if spec is None:
        return [plant.drift_and_input_matrix(x, u)[1] for u in us]
    return [jnp.array(b) for b in PlantKernel.build(plant, spec).input_matrices(tuple(x), [tuple(u) for u in us])]


def _pointwise(plant: Plant, ctrl: PISMC, x, sgn_u, spec=None):
    """(||H X|| / ||X||, ||E||, mu) at one state and one sign pattern of U."""
    b_inv = jnp.linalg.inv(ctrl.b_bar_r)
    f_r, b_r = _drift_and_input_matrix(plant, spec, x, sgn_u)
    hx = b_inv @ (f_r - ctrl.a_bar_r @ x)
    e = b_inv @ b_r - jnp.eye(len(sgn_u), dtype=x.dtype)
    cb = ctrl.cb
    p = cb @ (jnp.eye(len(sgn_u)) + e) @ jnp.linalg.inv(cb)
    mu = jnp.linalg.eigvalsh(0.5 * (p + p.T))[0]
    return jnp.linalg.norm(hx) / jnp.linalg.norm(x), jnp.linalg.norm(e, ord=2), mu


@eqx.filter_jit
def _bounds_at(plant, controller, xs, signs, spec):
    """Worst (alpha, beta, mu) over states xs (T, 3N) and sign patterns signs (T or 1, P, N)."""
    signs = jnp.broadcast_to(signs, (xs.shape[0],) + signs.shape[-2:])
    f = jax.vmap(jax.vmap(lambda x, s: _pointwise(plant, controller, x, s, spec), (None, 0)))
    a, b, m = f(xs, signs)
    return a.max(), b.max(), m.min()


def uncertainty_bounds(
    plant: Plant,
    controller: PISMC,
    reference,
    payloads=np.linspace(0.0, 10.0, 11),
    t_final: float = 3.0,
    n_times: int = 301,
    signs: str = "closed_loop",
) -> UncertaintyBounds:
    """Estimate alpha, beta and mu at the reference states X = Xd(t) on n_times points of [0, t_final].

    Arguments:
        plant: the `Plant` (its payload is replaced by each of `payloads`).
        controller: the `PISMC` whose nominal model and surface the bounds are taken against.
        reference: the reference motion.
        payloads: (P,) payloads sampled, kg.
        t_final: the end of the sampled interval, s.
        n_times: sample times along the reference.
        signs: "closed_loop" takes sgn(U) from a rollout of `controller` on the plant at
            each payload (same times); "all" takes the worst of the 2^N patterns.

    Returns:
        The `UncertaintyBounds`.

    Raises:
        ValueError: an unknown `signs`, or (closed loop) sample times that are not a
            multiple of the 1 ms control period.
    """
    if signs not in ("closed_loop", "all"):
        raise ValueError(f"signs must be 'closed_loop' or 'all', got {signs!r}")
    payloads = jnp.asarray(payloads, dtype=float)
    n = plant.n_joints
    ts = jnp.linspace(0.0, t_final, n_times)
    xs = jax.vmap(lambda t: reference.motor_state(t, controller.n_g)[0])(ts)

    if signs == "all":
        sign_sets = [np.array(list(itertools.product((-1.0, 1.0), repeat=n)))] * len(payloads)
    else:  # sgn(U) of a closed-loop run at each payload, at the same times
        dt = 1e-3
        stride = int(round(t_final / (n_times - 1) / dt))
        if stride < 1 or abs(stride * dt * (n_times - 1) - t_final) > 1e-9:
            raise ValueError("with signs='closed_loop', t_final / (n_times - 1) must be a multiple of 1 ms")
        sign_sets = []
        for xi in payloads:  # one compiled rollout serves every payload
            # save_every=1 and slice: the same compiled rollout as a plain simulate call
            res = simulate(plant.with_payload(xi), controller, reference, t_final, dt)
            sign_sets.append(np.sign(np.asarray(res.u)[::stride])[:, None, :])  # (T, 1 pattern, N), on the host
    # every sign set as (T, 2^N, N) (a closed-loop pattern repeated: the extremes are the
    # same), so one compiled _bounds_at serves both kinds of study
    sign_sets = [np.broadcast_to(s, (len(ts), 2**n, n)) for s in sign_sets]
    spec = kernel_spec(plant)
    a, b, m = zip(*(_bounds_at(plant.with_payload(xi), controller, xs, s, spec) for xi, s in zip(payloads, sign_sets)))
    a, b, m = jnp.stack(a), jnp.stack(b), jnp.stack(m)
    return UncertaintyBounds(
        payloads=payloads, alpha_per_payload=a, beta_per_payload=b, mu_per_payload=m,
        kappa=jnp.linalg.cond(controller.cb),
    )  # fmt: skip


@eqx.filter_jit  # one program, not one per operation (eager, each would compile its own)
def certified_gammas(controller: PISMC, bounds: UncertaintyBounds, paper: bool = False):
    """Lower bounds on (gamma1, gamma2, gamma3) for the hitting condition (34).

    With mu (docs/model.md 5): g1 > (alpha ||CB|| + ||CBK||) / mu, g2 > alpha ||CB|| / mu,
    g3 > beta ||CB|| / mu; inf when mu <= 0 (the theorem does not apply).

    Arguments:
        controller: the `PISMC`.
        bounds: its `UncertaintyBounds`.
        paper: divide by (1 + beta) instead, as printed in (38)-(40).

    Returns:
        (3,) the certified gammas.
    """
    cb = controller.cb
    n_cb = jnp.linalg.norm(cb, ord=2)
    n_cbk = jnp.linalg.norm(cb @ controller.k, ord=2)
    alpha, beta, mu = bounds.alpha, bounds.beta, bounds.mu
    den = (1 + beta) if paper else jnp.where(mu > 0, mu, 0.0)
    num = jnp.stack([alpha * n_cb + n_cbk, alpha * n_cb, beta * n_cb])
    return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), jnp.inf)


class HittingReport(eqx.Module):
    """How often the hitting condition (34) held along a rollout.

    Attributes:
        n_outside: samples outside the boundary layer (||sigma|| > width).
        fraction_held: the fraction of them where sigma^T sigma' < 0.
        n_samples: the samples before the run stopped.
    """

    n_outside: Float[Array, ""]
    fraction_held: Float[Array, ""]
    n_samples: Float[Array, ""]


def hitting_report(plant, controller: PISMC, reference, result: SimResult) -> HittingReport:
    """Evaluate the hitting condition (34) at every saved sample of a rollout up to t_stop.

    Arguments:
        plant: the plant the rollout ran on.
        controller: the `PISMC` it ran with.
        reference: the reference motion.
        result: its `SimResult` (saved at every sample for a full count).

    Returns:
        A `HittingReport`.
    """
    width = controller.switching.width
    # sigma' does not depend on the switching function: without it, one compiled program
    # serves the boundary-layer and the unit-vector controllers alike
    controller = eqx.tree_at(lambda c: c.switching, controller, None)
    # X' from the fast kernel where it applies (it compiles much faster)
    return _hitting(plant, controller, reference, result, width, kernel_spec(plant))


@eqx.filter_jit
def _hitting(plant, controller: PISMC, reference, result: SimResult, width, spec) -> HittingReport:
    def rhs(x, u):  # u: the applied input (within the valve limit), as saved
        if spec is None:
            return plant.rhs(x, u)
        return jnp.stack(PlantKernel.build(plant, spec).rhs(tuple(x), tuple(u)))

    def at(t, x, u, sigma):
        xd, jd = controller.desired(t, reference)
        xs = xd.reshape(-1, 3)
        xd_dot = jnp.stack([xs[:, 1], xs[:, 2], jd], -1).reshape(-1)
        s_dot = controller.sigma_rate(x, rhs(x, u), xd, xd_dot)
        return sigma @ s_dot < 0

    held = jax.vmap(at)(result.t, result.x, result.u, result.sigma)
    alive = result.ok | (result.t < result.t_stop)  # samples before the first failure
    outside = alive & (jnp.linalg.norm(result.sigma, axis=-1) > width)
    n_out = jnp.sum(outside)
    frac = jnp.sum(outside & held) / jnp.maximum(n_out, 1)
    return HittingReport(n_outside=n_out.astype(float), fraction_held=frac, n_samples=jnp.sum(alive).astype(float))


def sampled_loop_margin(plant: Plant, controller: PISMC, reference, ts, dt: float = 1e-3, spec=None):
    """The sampled loop's margin on the reference, docs/model.md 8 (an upper bound):

        m = Ts rho / delta * ||B_r B_bar_r^-1||_2,    rho = gamma2 ||Xd|| + gamma3 ||Omega||

    at the reference states Xd(t) (on the sliding surface: Z = 0, sigma = 0, so
    ||sigma|| + delta = delta), over both signs of U, P_L from the reference state; the
    spectral norm bounds lambda_max. The true margin (||sigma|| > 0) is smaller. The loop
    chatters past about 2.2.

    Arguments:
        plant: the plant.
        controller: a `PISMC`, or a gain schedule of them (`jaxhydro.schedule.Scheduled`),
            scored at each t with the gains in force then.
        reference: the reference motion.
        ts: (T,) times, s.
        dt: the control period Ts, s.
        spec: the arm's `ArmSpec`, for a plant whose geometry is traced (a study's sample);
            by default the fast kernel is used where the plant's geometry allows it.

    Returns:
        () the largest m over `ts` (traceable, differentiable).
    """
    return _margin(plant, controller, reference, ts, dt, spec if spec is not None else kernel_spec(plant))


def top_eigenvalue(a: Float[Array, "n n"], squarings: int = 10) -> Float[Array, ""]:
    """The largest eigenvalue of a symmetric positive semi-definite matrix.

    The Rayleigh quotient of a^(2^squarings) v0 (power iteration by repeated squaring,
    each square scaled to unit Frobenius norm): plain matrix products, smooth in `a` where
    its top eigenvalues are close or equal (where eigvalsh's derivative is not), and no
    LAPACK call, which inside a program sharded over several CPU devices can stall XLA.
    Accurate to (lambda_2 / lambda_1)^(2^(squarings+1)) of the gap.

    Arguments:
        a: (n, n) symmetric positive semi-definite matrix.
        squarings: the number of repeated squarings.

    Returns:
        () lambda_max.
    """
    p = a / jnp.sqrt(jnp.sum(a * a))
    for _ in range(squarings):
        p = p @ p
        p = p / jnp.sqrt(jnp.sum(p * p))
    v = p @ jnp.linspace(1.0, 2.0, a.shape[-1], dtype=a.dtype)
    return (v @ a @ v) / (v @ v)


@eqx.filter_jit
def _margin(plant: Plant, controller: PISMC, reference, ts, dt, spec):
    n = plant.n_joints

    def at(t):
        xd, jd = controller.desired(t, reference)
        now = controller.at(t)  # a gain schedule's PISMC at t
        rho = now.gammas[1] * safe_norm(xd) + now.gammas[2] * safe_norm(now.omega(xd, jd))
        lam = []
        for b_r in _input_matrices(plant, spec, xd, [jnp.full(n, s, xd.dtype) for s in (1.0, -1.0)]):
            g = b_r @ now.b_bar_inv  # |lambda_max| <= ||g||_2
            lam.append(jnp.sqrt(top_eigenvalue(g.T @ g)))
        return dt * rho / now.switching.width * jnp.maximum(*lam)

    return jnp.max(jax.vmap(at)(jnp.asarray(ts)))
