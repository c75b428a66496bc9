"""What a rollout returns and the bookkeeping both rollout paths share:
`Status`, `Summary`, `SimResult`, the running statistics and the per-sample checks.

The bookkeeping is written over pytrees so one function serves both
representations: per-joint (N,) arrays (the reference path) and tuples of N
scalars (the fast kernel, where under vmap every entry is a (B,) array).
"""

from __future__ import annotations

import functools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..plant import saturate
from ..utils import where

_map = jax.tree_util.tree_map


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


def _stack(x):
    return jnp.stack(x, axis=-1) if isinstance(x, tuple) else x


class Acc(eqx.Module):
    """Accumulators behind `Summary`; per-joint fields are (N,) arrays or tuples of scalars."""

    count: Float[Array, ""]
    sq_err: object
    max_err: object
    sq_u: object
    tv_u: object
    u_prev: object
    peak_p: object
    n_sat: object

    @classmethod
    def zeros(cls, like):
        """Zero accumulators shaped like `like` (an (N,) array or a tuple of scalars)."""
        z = _map(jnp.zeros_like, like)
        count = jnp.zeros((), jax.tree_util.tree_leaves(like)[0].dtype)
        return cls(count, z, z, z, z, z, z, z)

    def update(self, alive, err, u_cmd, p_l, u_max):
        """Add one sample; u_cmd is the commanded input, the statistics use the applied one."""
        a = alive.astype(self.count.dtype)
        first = self.count == 0
        u = _map(lambda v: saturate(v, u_max), u_cmd)
        return Acc(
            count=self.count + a,
            sq_err=_map(lambda s, e: s + a * e**2, self.sq_err, err),
            max_err=_map(lambda m, e: where(alive, jnp.maximum(m, jnp.abs(e)), m), self.max_err, err),
            sq_u=_map(lambda s, v: s + a * v**2, self.sq_u, u),
            tv_u=_map(lambda s, v, p: s + a * where(first, jnp.zeros_like(v), jnp.abs(v - p)), self.tv_u, u, self.u_prev),
            u_prev=_map(lambda v, p: where(alive, v, p), u, self.u_prev),
            peak_p=_map(lambda m, p: where(alive, jnp.maximum(m, jnp.abs(p)), m), self.peak_p, p_l),
            n_sat=_map(lambda s, v: s + a * (jnp.abs(v) > u_max), self.n_sat, u_cmd),
        )

    def summary(self) -> Summary:
        c = jnp.maximum(self.count, 1.0)
        st = _stack
        return Summary(
            rms_error=jnp.sqrt(st(self.sq_err) / c), max_error=st(self.max_err),
            rms_u=jnp.sqrt(st(self.sq_u) / c), u_total_variation=st(self.tv_u),
            peak_load_pressure=st(self.peak_p), saturated_fraction=st(self.n_sat) / c,
        )  # fmt: skip


def _reduce(op, tree):
    leaves = jax.tree_util.tree_leaves(tree)
    return functools.reduce(op, leaves)


def sample_check(x, q_err, p_l, p_supply, max_error):
    """Status code of one sample (FINISHED = nothing wrong). Arguments are arrays
    or tuples of scalars alike."""
    finite = _reduce(jnp.logical_and, _map(lambda v: jnp.all(jnp.isfinite(v)), (x, p_l)))
    diverged = _reduce(jnp.logical_or, _map(lambda e: jnp.any(jnp.abs(e) > max_error), q_err))
    over = _reduce(jnp.logical_or, _map(lambda p, s: jnp.any(jnp.abs(p) > s), p_l, p_supply))
    return jnp.select(
        [~finite, diverged, over],
        [Status.NONFINITE, Status.DIVERGED, Status.OVERPRESSURE],
        Status.FINISHED,
    )


def bookkeep(code, t, status, t_stop, acc: Acc, err, u_cmd, p_l, u_max):
    """Fold one sample's check into (alive, status, t_stop, acc): the first failure
    sets status and t_stop; statistics count only samples before it."""
    first_failure = (status == Status.FINISHED) & (code != Status.FINISHED)
    alive = (status == Status.FINISHED) & (code == Status.FINISHED)
    status = where(first_failure, code, status)
    t_stop = where(first_failure, t, t_stop)
    return alive, status, t_stop, acc.update(alive, err, u_cmd, p_l, u_max)
