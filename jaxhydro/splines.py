"""Reference motions through waypoints and through logged samples, as quintic splines.

PISMC needs q, q', q'' continuous and q''' bounded (`jaxhydro.reference`); a quintic spline
has continuous derivatives up to the fourth inside its span, so both motions here qualify:

* `WaypointReference`: the quintic spline through the waypoints, at rest at both ends (zero
  q' and q'' at the first and last waypoint), the interpolating spline of least curvature
  in q''' for the given end conditions;
* `SampledReference`: the least-squares quintic spline of sampled (t, q), knots every
  `knot_spacing` seconds, a low-pass of about 1 / (2 knot_spacing) Hz on noisy samples.

Both are built on the host with scipy (`make_interp_spline`, `make_lsq_spline`: well-kept
B-spline constructions) and stored as piecewise polynomials, which JAX evaluates by
Horner's rule at traced times. Before the first and after the last time a motion holds its
end value with zero derivatives.
"""

from __future__ import annotations

import csv
import pathlib
import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .reference import AbstractReference

DEGREE = 5


def _as_float(x):
    return jnp.asarray(x, dtype=float)


def _check_times(name: str, t: np.ndarray, at_least: int) -> None:
    if t.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of times (s), got shape {t.shape}")
    if t.size < at_least:
        raise ValueError(f"{name} has {t.size} entries; at least {at_least} are needed")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name} must be finite, got {t[~np.isfinite(t)][:3].tolist()}")
    steps = np.diff(t)
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0])
        raise ValueError(f"{name} must increase strictly: entry {i + 1} ({t[i + 1]} s) follows {t[i]} s")


def _positions(name: str, q, n_times: int) -> np.ndarray:
    try:
        q = np.asarray(q, dtype=float)
    except (ValueError, TypeError):
        raise ValueError(f"{name} must be a ({n_times}, N) array of joint angles (rad): every row the same length") from None
    if q.ndim == 1:
        q = q[:, None]
    if q.ndim != 2 or q.shape[0] != n_times:
        raise ValueError(f"{name} must have shape ({n_times}, N): one row of joint angles per time, got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{name} must be finite (rad)")
    return q


def _piecewise(spline) -> tuple[np.ndarray, np.ndarray]:
    """Breaks (K+1,) and local coefficients (K, DEGREE+1, N), lowest power first, of a
    scipy BSpline: the Taylor coefficients q^(p)(break) / p! at each interval's start."""
    breaks = np.unique(spline.t)
    left = breaks[:-1]
    c = [spline(left, nu=p) / np.prod(np.arange(1, p + 1), dtype=float) for p in range(DEGREE + 1)]
    return breaks, np.stack(c, axis=1)


class PiecewiseQuintic(AbstractReference):
    """A motion given as a quintic polynomial per interval (the common part of
    `WaypointReference` and `SampledReference`).

    Attributes:
        breaks: (K+1,) interval ends, s, increasing.
        coefficients: (K, 6, N) per interval, the coefficients of (t - breaks[k])^p,
            p = 0..5, rad/s^p.
    """

    breaks: Float[Array, " k1"] = eqx.field(converter=_as_float)
    coefficients: Float[Array, "k 6 n"] = eqx.field(converter=_as_float)

    @property
    def n_joints(self) -> int:
        return self.coefficients.shape[-1]

    @property
    def breakpoints(self):
        """The first and last time (s): q''' may jump there."""
        return jnp.stack([self.breaks[0], self.breaks[-1]])

    @property
    def start_time(self):
        return self.breaks[0]

    @property
    def end_time(self):
        return self.breaks[-1]

    def time_scaled(self, factor: float):
        """The same motion in `factor` times its time: breaks x factor, the coefficient of
        (t - break)^p / factor^p."""
        powers = jnp.asarray(factor, self.coefficients.dtype) ** jnp.arange(DEGREE + 1)
        return eqx.tree_at(lambda r: (r.breaks, r.coefficients), self,
                           (self.breaks * factor, self.coefficients / powers[None, :, None]))  # fmt: skip

    @eqx.filter_jit
    def __call__(self, t):
        """q, q', q'' and q''' at time t (s), each (N,); the end values, at rest, outside
        the span."""
        inside = (t >= self.breaks[0]) & (t < self.breaks[-1])  # at the end: the right-hand limit, at rest
        tc = jnp.clip(t, self.breaks[0], self.breaks[-1])
        k = jnp.clip(jnp.searchsorted(self.breaks, tc, side="right") - 1, 0, self.breaks.shape[0] - 2)
        c = self.coefficients[k]  # (6, N)
        h = tc - self.breaks[k]
        out = []
        for order in range(4):  # Horner on the order-th derivative's coefficients
            value = jnp.zeros_like(c[0])
            for p in range(DEGREE, order - 1, -1):
                falling = np.prod(np.arange(p - order + 1, p + 1), dtype=float)
                value = value * h + falling * c[p]
            out.append(value if order == 0 else jnp.where(inside, value, 0.0))
        return tuple(out)


class WaypointReference(PiecewiseQuintic):
    """The quintic spline through waypoints, at rest at the first and the last.

    Continuous up to q'''' between the first and last time; q' = q'' = 0 at both ends (q'''
    jumps there, as the cycloid's does); held at the last waypoint afterwards.

    Example: ``WaypointReference(times=[0, 1, 2.5], waypoints=[[0, 0], [0.5, -0.2], [1, 0.3]])``.
    """

    def __init__(self, times, waypoints):
        """
        Arguments:
            times: (K,) increasing times of the waypoints, s (K >= 2).
            waypoints: (K, N) joint angles at those times, rad.

        Raises:
            ValueError: non-increasing or non-finite times, fewer than 2 waypoints, or
                waypoints whose shape does not match the times.
        """
        from scipy.interpolate import make_interp_spline

        t = np.asarray(times, dtype=float)
        _check_times("times", t, 2)
        q = _positions("waypoints", waypoints, t.size)
        rest = [(1, np.zeros(q.shape[1])), (2, np.zeros(q.shape[1]))]
        spline = make_interp_spline(t, q, k=DEGREE, bc_type=(rest, rest))
        self.breaks, self.coefficients = _piecewise(spline)


class SampledReference(PiecewiseQuintic):
    """A motion from sampled (t, q): the least-squares quintic spline with knots every
    `knot_spacing` seconds.

    The spline smooths noise above about 1 / (2 knot_spacing) Hz and gives q', q'' and q'''
    the controller needs; it starts and ends where the samples do, at their speed: before the
    first and after the last sample it holds its end value at rest, so samples that do not
    start and end at rest make the reference's speed jump there.
    """

    def __init__(self, t, q, knot_spacing: float = 0.05):
        """
        Arguments:
            t: (S,) sample times, s, strictly increasing.
            q: (S, N) joint angles, rad.
            knot_spacing: the spline's knot spacing, s (> 0; smaller follows faster motion
                and more noise).

        Raises:
            ValueError: a time column that is too short (fewer than 2 x 6 samples or shorter
                than 2 knot spacings), not strictly increasing or not finite; q of another
                length; a knot spacing that is not positive or leaves an interval without
                samples.
        """
        from scipy.interpolate import make_lsq_spline

        t = np.asarray(t, dtype=float)
        _check_times("t", t, 2 * (DEGREE + 1))
        q = _positions("q", q, t.size)
        if not (np.isfinite(knot_spacing) and knot_spacing > 0):
            raise ValueError(f"knot_spacing must be > 0 s, got {knot_spacing}")
        span = t[-1] - t[0]
        if span < 2 * knot_spacing:
            raise ValueError(f"t spans {span:g} s, shorter than 2 knot spacings ({2 * knot_spacing:g} s): "
                             "sample longer or lower knot_spacing")  # fmt: skip
        inner = np.linspace(t[0], t[-1], int(round(span / knot_spacing)) + 1)[1:-1]
        knots = np.concatenate([[t[0]] * (DEGREE + 1), inner, [t[-1]] * (DEGREE + 1)])
        counts = np.histogram(t, bins=np.concatenate([[t[0]], inner, [t[-1]]]))[0]
        if np.any(counts == 0):
            raise ValueError(f"knot_spacing {knot_spacing:g} s leaves intervals without samples "
                             f"(the samples are {np.diff(t).max():g} s apart at most): raise knot_spacing")  # fmt: skip
        spline = make_lsq_spline(t, q, knots, k=DEGREE)
        self.breaks, self.coefficients = _piecewise(spline)
        ends = np.abs(np.stack([spline(t[0], nu=1), spline(t[-1], nu=1)])).max(axis=1)
        if np.any(ends > 1e-3):
            warnings.warn(f"SampledReference: the samples start and end at speeds up to {ends.max():.3g} rad/s; "
                          "outside them the reference holds still, so its speed jumps there (start and end the "
                          "samples at rest, or simulate within their span)", stacklevel=2)  # fmt: skip

    @classmethod
    def from_csv(cls, path, knot_spacing: float = 0.05, joint_names=None) -> SampledReference:
        """Samples from a CSV file with a header: a column `t` (s) and one column per joint
        (rad): `q_1..q_N`, or the joints' names.

        Arguments:
            path: the CSV file.
            knot_spacing: as for the constructor, s.
            joint_names: the arm's joint names, to read columns named after them.

        Returns:
            A `SampledReference`.

        Raises:
            ValueError: no `t` column, no joint columns, a cell that is not a number, or the
                constructor's errors.
        """
        if not pathlib.Path(path).is_file():
            raise ValueError(f"samples: no file at {str(path)!r}")
        rows = list(csv.reader(pathlib.Path(path).read_text().splitlines()))
        if not rows:
            raise ValueError(f"{path}: empty file")
        header = [h.strip() for h in rows[0]]
        columns = _joint_columns(path, header, joint_names)
        try:
            data = np.array([[float(r[i]) for i in [header.index("t"), *columns]] for r in rows[1:] if r], float)
        except (ValueError, IndexError) as e:
            raise ValueError(f"{path}: every row needs a number in each of the columns t, "
                             f"{', '.join(header[i] for i in columns)} ({e})") from e  # fmt: skip
        return cls(data[:, 0], data[:, 1:], knot_spacing)


def _joint_columns(path, header: list[str], joint_names) -> list[int]:
    if "t" not in header:
        raise ValueError(f"{path}: no column 't' in the header {header}")
    by_name = [header.index(n) for n in joint_names or () if n in header]
    if joint_names and len(by_name) == len(joint_names):
        return by_name
    numbered, i = [], 1
    while f"q_{i}" in header:
        numbered.append(header.index(f"q_{i}"))
        i += 1
    if not numbered:
        names = ", ".join(joint_names) if joint_names else "q_1..q_N"
        raise ValueError(f"{path}: no joint columns (expected q_1..q_N or {names}) in the header {header}")
    return numbered
