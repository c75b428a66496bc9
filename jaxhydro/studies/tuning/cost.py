"""The robust cost: each sampled plant's cost of a run, and the batch's reduction (mean or CVaR)."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ...rollout import Status


def _f(x):
    return jnp.asarray(x, dtype=float)


class Cost(eqx.Module):
    """Weights and caps of the per-sample cost (dimensionless terms, summed) and the batch reduction.

    The weights are traced leaves: changing them does not recompile.

    Attributes:
        error_scale: rad; the tracking term is sum_j rms_j^2 / error_scale^2.
        effort: weight of sum_j (rms U_j / U_max)^2.
        saturation: weight of sum_j (fraction of control samples at the valve limit).
        pressure: weight of sum_j relu(peak |P_L| / Ps - pressure_cap)^2.
        pressure_cap: the peak |P_L| / Ps left free (a reserve for heavier loads and weaker supply).
        tv: weight of mean_j relu(TV(U_j) / (T tv_cap) - 1)^2.
        tv_cap: V/s per joint: the input's total variation per second left free (smooth runs: 2-3).
        margin: PISMC: weight of relu(m - margin_cap)^2, m the sampled-loop margin (docs/model.md 8).
        margin_cap: the margin left free; chatter starts near m = 2.2 and a faster motion raises
            m, so the cap leaves headroom.
        failure_cost: the cost of a sample that does not finish (it has no gradient).
        roughness: weight of the summed squared raw-gain steps between neighbouring knots of a
            gain schedule (`ScheduledGains.roughness`), added to the batch cost.
        bandwidth: weight of sum over the poles of relu(|p| / pole_cap - 1)^2, added to the batch
            cost (a prior on the design, no sample in it).
        pole_cap: rad/s (inf: no cap); a bandwidth limit the box cannot motivate, as headroom
            for heavier payloads and weaker hydraulics than it holds.
        reduce: "mean" or "cvar" (static).
        alpha: CVaR level, the mean of the worst alpha fraction (static).
        smoothing: CVaR's kinks smoothed over this fraction of its value (static; 0: exact).
        chattering_gradient: "margin" (PISMC): a chattering sample's gradient is its margin
            term's alone (`_chattering_gradient`); "exact": its own. IJC, which has no margin
            term and no switching, always takes its own (static).
    """

    error_scale: jax.Array = eqx.field(default=1e-4, converter=_f)
    effort: jax.Array = eqx.field(default=1e-3, converter=_f)
    saturation: jax.Array = eqx.field(default=10.0, converter=_f)
    pressure: jax.Array = eqx.field(default=100.0, converter=_f)
    pressure_cap: jax.Array = eqx.field(default=0.8, converter=_f)
    tv: jax.Array = eqx.field(default=1.0, converter=_f)
    tv_cap: jax.Array = eqx.field(default=20.0, converter=_f)
    margin: jax.Array = eqx.field(default=1e3, converter=_f)
    margin_cap: jax.Array = eqx.field(default=1.6, converter=_f)
    failure_cost: jax.Array = eqx.field(default=1e4, converter=_f)
    roughness: jax.Array = eqx.field(default=0.0, converter=_f)
    bandwidth: jax.Array = eqx.field(default=100.0, converter=_f)
    pole_cap: jax.Array = eqx.field(default=800.0, converter=_f)
    reduce: str = eqx.field(default="cvar", static=True)
    alpha: float = eqx.field(default=0.1, static=True)
    smoothing: float = eqx.field(default=0.0, static=True)
    chattering_gradient: str = eqx.field(default="margin", static=True)

    def __check_init__(self):
        if self.reduce not in ("mean", "cvar"):
            raise ValueError(f"reduce must be 'mean' or 'cvar', got {self.reduce!r}")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.chattering_gradient not in ("exact", "margin"):
            raise ValueError(f"chattering_gradient must be 'exact' or 'margin', got {self.chattering_gradient!r}")

    def to_json(self) -> dict:
        """Every weight, cap and setting: what a report records of the cost it tuned.

        Returns:
            A dict that `Cost(**d)` reads back into the same cost.
        """
        return {f.name: (float(v) if isinstance(v, jax.Array) else v)
                for f in dataclasses.fields(self) for v in [getattr(self, f.name)]}  # fmt: skip

    def per_sample(self, result, plant, t_final):
        """One run's cost.

        Arguments:
            result: the sample's `SimResult`.
            plant: the sample's plant.
            t_final: the simulated time, s.

        Returns:
            (cost, terms, ok, chattering): the cost (`failure_cost` where the run did not
            finish), each term by name, whether it finished, whether it chattered.
        """
        s = result.summary
        n = s.rms_error.shape[-1]
        u_max = jnp.where(jnp.isfinite(plant.u_max), plant.u_max, 10.0)
        terms = dict(
            tracking=jnp.sum(s.rms_error**2) / self.error_scale**2,
            effort=self.effort * jnp.sum((s.rms_u / u_max) ** 2),
            saturation=self.saturation * jnp.sum(s.saturated_fraction),
            pressure=self.pressure * jnp.sum(jax.nn.relu(s.peak_load_pressure / plant.actuators.Ps - self.pressure_cap) ** 2),
            tv=self.tv * jnp.sum(jax.nn.relu(s.u_total_variation / (t_final * self.tv_cap) - 1.0) ** 2) / n,
        )  # fmt: skip
        ok = result.status == Status.FINISHED
        total = sum(terms.values())
        return jnp.where(ok, total, self.failure_cost), terms, ok, result.chattering

    def cvar_count(self, n: int) -> int:
        """How many of `n` samples the exact CVaR averages.

        Arguments:
            n: the batch's samples.

        Returns:
            ceil(alpha n), at least 1.
        """
        return max(1, int(np.ceil(self.alpha * n)))

    def reduce_batch(self, costs):
        """The batch cost: the samples' mean, or their CVaR.

        The smoothed CVaR's temperature follows the batch's own exact CVaR but is held fixed
        in the gradient, so that the exact CVaR's kinks do not enter it.

        Arguments:
            costs: (K,) the samples' costs.

        Returns:
            () the batch cost (differentiable in `costs`).
        """
        if self.reduce == "mean":
            return jnp.mean(costs)
        k = self.cvar_count(costs.shape[0])
        exact = jnp.mean(jnp.sort(costs)[-k:])
        if not self.smoothing:
            return exact
        return _smooth_cvar(costs, k, self.smoothing * jax.lax.stop_gradient(jnp.abs(exact)) + 1e-12)


def _smooth_cvar(costs, k, tau):
    """min_t t + sum_i tau softplus((c_i - t) / tau) / k (Rockafellar-Uryasev with the hinge
    smoothed over tau: the mean of the worst k as tau -> 0, smooth in the costs). t* solves
    sum_i sigmoid((c_i - t) / tau) = k (bisection, not differentiated: at t* the value's
    derivative in t is zero, so its gradient is sum_i sigmoid((c_i - t*) / tau) / k dc_i)."""
    c = jax.lax.stop_gradient(costs)

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        above = jnp.sum(jax.nn.sigmoid((c - mid) / tau)) > k  # t too low
        return jnp.where(above, mid, lo), jnp.where(above, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 100, bisect, (jnp.min(c) - 50 * tau, jnp.max(c) + 50 * tau))
    t = 0.5 * (lo + hi)
    return t + jnp.sum(tau * jax.nn.softplus((costs - t) / tau)) / k


def _chattering_gradient(cost, margin_term, chattering):
    """`cost`'s value, with the gradient of `margin_term` alone where the sample chatters.

    Past the chattering boundary the sampled loop is chaotic: the exact gradient of its
    rollout is huge, of either sign and set by rounding (the same batch's gradient computed on
    one device and sharded over two can point opposite ways). The margin term, a smooth
    function of the design and the plant (docs/model.md 8), points out of the region.
    """
    return jnp.where(chattering, jax.lax.stop_gradient(cost - margin_term) + margin_term, cost)
