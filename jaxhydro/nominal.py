"""The nominal linear model (A_bar, B_bar): docs/model.md section 4, eqs. (22)-(29).

At rest at q_bar with payload xi_bar and P_L = 0 (Kq = Kq0):

    A_bar_r = J_bar^-1 diag(Jm) A_r,   B_bar_r = J_bar^-1 diag(Jm) diag(b0),

J_bar = J_tot(q_bar, xi_bar). T, h and nu are left out of A_bar: the plain
nominal of docs/model.md 4, the default. `leakage_damping=True` keeps the term
f * M(q_bar) Ng thm'' (docs/model.md 4's refinement), which lifts the nominal
damping from zeta 0.003-0.06 to 0.12-0.5, close to the plant's. The
chained rows of (A_bar, B_bar) are exact integrators, so only the input rows
(`_r`, one per joint) carry information; `chain` assembles the full matrices.

`decoupled=True` gives the independent-joint model of docs/model.md 6: each joint
sees only its own reflected inertia Jm + n_g^2 M_ii(q_bar, xi_bar).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _checks
from . import arm as arm_lib
from .plant import Plant, spd_solve


def block_rows(a: Float[Array, "n 3"]) -> Float[Array, "n 3n"]:
    """Stack per-joint rows (a_i1, a_i2, a_i3) into the block-diagonal input rows A_r.

    Arguments:
        a: (N, 3) one row per joint.

    Returns:
        (N, 3N) A_r.
    """
    n = a.shape[0]
    return (jnp.eye(n, dtype=a.dtype)[:, :, None] * a[:, None, :]).reshape(n, 3 * n)


def chain(a_r: Float[Array, "n 3n"], b_r: Float[Array, "n n"]):
    """The full chained matrices from their input rows (rows thm -> thm', thm' -> thm'' exact).

    Arguments:
        a_r: (N, 3N) input rows of A.
        b_r: (N, N) input rows of B.

    Returns:
        A (3N, 3N) and B (3N, N).
    """
    n = b_r.shape[0]
    shift = jnp.eye(3, k=1, dtype=a_r.dtype)  # rows thm -> thm', thm' -> thm''
    a = jnp.kron(jnp.eye(n, dtype=a_r.dtype), shift).at[2::3].set(a_r)
    b = jnp.zeros((3 * n, n), dtype=b_r.dtype).at[2::3].set(b_r)
    return a, b


def input_rows(a, b):
    """The input rows of full chained matrices (the inverse of `chain`).

    Arguments:
        a: (3N, 3N) A.
        b: (3N, N) B.

    Returns:
        A_r (N, 3N) and B_r (N, N).
    """
    return a[2::3], b[2::3]


def nominal_input_rows(
    plant: Plant, q_bar, payload=0.0, decoupled: bool = False, leakage_damping: bool = False
):
    """The nominal model's input rows at rest at q_bar (docs/model.md 4).

    Arguments:
        plant: a `Plant`.
        q_bar: (N,) the configuration, rad.
        payload: the payload, kg.
        decoupled: the independent-joint model of docs/model.md 6 (each joint sees only
            its own reflected inertia).
        leakage_damping: keep the part f * M(q_bar) Ng thm'' of f * T in A_bar (the
            refinement of docs/model.md 4: the leakage damping reflected through the link
            inertia), which the plain nominal model drops.

    Returns:
        A_bar_r (N, 3N) and B_bar_r (N, N).
    """
    _checks.check_shape("q_bar", q_bar, (plant.n_joints,))
    _checks.check_nonnegative("payload", payload, "kg")
    dtype = plant.actuators.Jm.dtype
    return _nominal_rows(plant, jnp.asarray(q_bar, dtype), jnp.asarray(payload, dtype), decoupled, leakage_damping)


@eqx.filter_jit  # compiled once per plant structure: eager, the mass matrix costs seconds
def _nominal_rows(plant: Plant, q_bar, payload, decoupled: bool, leakage_damping: bool):
    act = plant.actuators
    m = arm_lib.mass_matrix(plant.with_payload(payload).arm, q_bar)
    ng = act.n_g
    if decoupled:
        j_bar = jnp.diag(act.Jm + ng**2 * jnp.diag(m))
    else:
        j_bar = jnp.diag(act.Jm) + ng[:, None] * m * ng[None, :]
    rows = block_rows(act.a)
    if leakage_damping:
        m_used = jnp.diag(jnp.diag(m)) if decoupled else m
        rows = rows.at[:, 2::3].add(act.f[:, None] * m_used * ng[None, :])
    a_r = spd_solve(j_bar, act.Jm[:, None] * rows)
    b_r = spd_solve(j_bar, jnp.diag(act.Jm * act.input_gain_nominal))
    return a_r, b_r


def nominal_model(plant: Plant, q_bar, payload=0.0, decoupled: bool = False, leakage_damping: bool = False):
    """The nominal linear model (A_bar, B_bar) of docs/model.md 4.

    Arguments:
        plant: a `Plant`.
        q_bar: (N,) the configuration, rad.
        payload: the payload, kg.
        decoupled: the independent-joint model of docs/model.md 6.
        leakage_damping: keep the leakage damping reflected through the link inertia
            (see `nominal_input_rows`).

    Returns:
        A_bar (3N, 3N) and B_bar (3N, N).
    """
    return chain(*nominal_input_rows(plant, q_bar, payload, decoupled, leakage_damping))
