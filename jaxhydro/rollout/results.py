"""What a rollout returns and the bookkeeping both rollout paths share:
`Status`, `Summary`, `SimResult`, the running statistics and the per-sample checks.

The bookkeeping is written over pytrees so one function serves both
representations: per-joint (N,) arrays (the reference path) and tuples of N
scalars (the fast kernel, where under vmap every entry is a (B,) array).
"""

from __future__ import annotations

import enum
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ..plant import saturate
from ..utils import where

_map = jax.tree_util.tree_map


class Status(enum.IntEnum):
    """Per-sample outcome codes of `SimResult.status` and of a study's per-sample results.

    The rollout sets 0-4; `monte_carlo` adds `REJECTED` for a sample whose drawn
    parameters fall outside their physical range (it is never simulated).
    """

    FINISHED = 0  # ran to t_final
    NONFINITE = 1  # NaN or inf in the state
    DIVERGED = 2  # tracking error beyond max_error
    OVERPRESSURE = 3  # |P_L| beyond the supply pressure
    SOLVER_FAILED = 4  # continuous mode: the adaptive solver gave up
    REJECTED = 5  # a study's sample with parameters outside their range: not simulated

    @property
    def label(self) -> str:
        """A short human-readable name ("pressure beyond supply")."""
        return _LABELS[self]

    @classmethod
    def describe(cls, code) -> str:
        """The label of a code.

        Arguments:
            code: an int or a concrete array scalar (`SimResult.status`).

        Returns:
            The member's `label` ("pressure beyond supply").
        """
        return cls(int(code)).label


_LABELS = {Status.FINISHED: "finished", Status.NONFINITE: "non-finite", Status.DIVERGED: "diverged",
           Status.OVERPRESSURE: "pressure beyond supply", Status.SOLVER_FAILED: "solver failed",
           Status.REJECTED: "rejected"}  # fmt: skip


class Summary(eqx.Module):
    """Running statistics over every control sample up to t_stop (not only the saved ones).

    All (N,) per joint: rms_error, max_error (rad), rms_u (V), u_total_variation (V)
    of the applied input, peak_load_pressure (Pa), saturated_fraction (of samples
    whose commanded |U| exceeds U_max), u_high_frequency (V) and chattering (bool).

    The chattering detector: u_high_frequency = 1/2 sum_k |U_k - 2 U_(k-1) + U_(k-2)|
    is the total variation of U's increments, halved. A smooth input has
    increments that change slowly, so it is a tiny part of TV(U) (below 2 % on
    the paper's runs); an input that flips every sample (the sampled loop's
    chattering) has it equal to TV(U). A joint chatters when
    u_high_frequency > CHATTER_RATIO * TV(U) and > CHATTER_FLOOR * U_max
    (0.25 and 0.05; 0.5 V when U_max is inf). A chattering run still
    finishes (status 0): `SimResult.chattering` says so.

    A run that fails at its first sample counts no sample: its statistics are NaN
    (and chattering False), never a zero error.
    """

    rms_error: Float[Array, " n"]
    max_error: Float[Array, " n"]
    rms_u: Float[Array, " n"]
    u_total_variation: Float[Array, " n"]
    peak_load_pressure: Float[Array, " n"]
    saturated_fraction: Float[Array, " n"]
    u_high_frequency: Float[Array, " n"]
    chattering: Bool[Array, " n"]


CHATTER_RATIO = 0.25
CHATTER_FLOOR = 0.05  # of U_max
CHATTER_FLOOR_UNLIMITED = 0.5  # V, when U_max is inf


def chattering(u_high_frequency, u_total_variation, u_max):
    """Per joint: does the input chatter? (The detector of `Summary`.)"""
    floor = jnp.where(jnp.isfinite(u_max), CHATTER_FLOOR * u_max, CHATTER_FLOOR_UNLIMITED)
    return (u_high_frequency > CHATTER_RATIO * u_total_variation) & (u_high_frequency > floor)


class SimResult(eqx.Module):
    """What `simulate` returns: S saved samples of N joints (a leading batch axis under vmap).

    Attributes:
        t: (S,) sample times, s.
        x: (S, 3N) motor state [thm, thm', thm''] per joint.
        q: (S, N) joint angles, rad.
        q_ref: (S, N) reference angles, rad.
        u: (S, N) applied valve input (after the limit U_max), V.
        sigma: (S, N) sliding variable (zero for controllers without one).
        load_pressure: (S, N) P_L, Pa.
        status: a `Status` code: 0 finished, else why the run stopped.
        t_stop: the time of the first failing sample, s (t_final for a finished run).
        summary: the `Summary` of every sample up to t_stop, saved or not.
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
        """q - q_ref, (S, N) rad."""
        return self.q - self.q_ref

    @property
    def ok(self):
        """True where the run finished."""
        return self.status == Status.FINISHED

    @property
    def chattering(self):
        """True when any joint's input chatters (see `Summary`); the status stays 0."""
        return jnp.any(self.summary.chattering, axis=-1)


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
    du_prev: object
    hf_u: object
    peak_p: object
    n_sat: object

    @classmethod
    def zeros(cls, like):
        """Zero accumulators shaped like `like` (an (N,) array or a tuple of scalars)."""
        z = _map(jnp.zeros_like, like)
        count = jnp.zeros((), jax.tree_util.tree_leaves(like)[0].dtype)
        return cls(count, z, z, z, z, z, z, z, z, z)

    def update(self, alive, err, u_cmd, p_l, u_max):
        """Add one sample; u_cmd is the commanded input, the statistics use the applied one."""
        a = alive.astype(self.count.dtype)
        first, second = self.count == 0, self.count <= 1
        u = _map(lambda v: saturate(v, u_max), u_cmd)
        du = _map(lambda v, p: where(first, jnp.zeros_like(v), v - p), u, self.u_prev)
        return Acc(
            count=self.count + a,
            sq_err=_map(lambda s, e: s + a * e**2, self.sq_err, err),
            max_err=_map(lambda m, e: where(alive, jnp.maximum(m, jnp.abs(e)), m), self.max_err, err),
            sq_u=_map(lambda s, v: s + a * v**2, self.sq_u, u),
            tv_u=_map(lambda s, d: s + a * jnp.abs(d), self.tv_u, du),
            u_prev=_map(lambda v, p: where(alive, v, p), u, self.u_prev),
            du_prev=_map(lambda d, p: where(alive, d, p), du, self.du_prev),
            hf_u=_map(lambda s, d, p: s + a * where(second, jnp.zeros_like(d), 0.5 * jnp.abs(d - p)), self.hf_u, du,
                      self.du_prev),
            peak_p=_map(lambda m, p: where(alive, jnp.maximum(m, jnp.abs(p)), m), self.peak_p, p_l),
            n_sat=_map(lambda s, v: s + a * (jnp.abs(v) > u_max), self.n_sat, u_cmd),
        )

    def summary(self, u_max) -> Summary:
        """The statistics of the samples counted; NaN where none was (a run that failed at
        its first sample has no error to report, and must not read as zero error)."""
        c = jnp.maximum(self.count, 1.0)
        empty = self.count == 0

        def st(x):
            x = _stack(x)
            return jnp.where(empty, jnp.nan, x)

        tv, hf = st(self.tv_u), st(self.hf_u)
        return Summary(
            rms_error=jnp.sqrt(st(self.sq_err) / c), max_error=st(self.max_err),
            rms_u=jnp.sqrt(st(self.sq_u) / c), u_total_variation=tv,
            peak_load_pressure=st(self.peak_p), saturated_fraction=st(self.n_sat) / c,
            u_high_frequency=hf, chattering=chattering(hf, tv, u_max) & ~empty,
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


def bookkeep(code, t, status, t_stop, acc: Acc, err, u_cmd, p_l, u_max, valid=True):
    """Fold one sample's check into (alive, status, t_stop, acc): the first failure
    sets status and t_stop; statistics count only samples before it. A sample that is
    not `valid` (past the horizon) changes nothing and is not alive."""
    first_failure = (status == Status.FINISHED) & (code != Status.FINISHED) & valid
    alive = (status == Status.FINISHED) & (code == Status.FINISHED) & valid
    status = where(first_failure, code, status)
    t_stop = where(first_failure, t, t_stop)
    return alive, status, t_stop, acc.update(alive, err, u_cmd, p_l, u_max)
