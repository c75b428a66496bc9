"""Declarative parameter uncertainty: which plant parameters vary, and how.

    unc = jh.Uncertainty(
        payload=jh.Uniform(0.0, 10.0),                        # kg, absolute
        beta_e=jh.Uniform(0.9, 1.1, relative=True),           # factor on the nominal
        Kt=jh.Normal(1.0, 0.05, relative=True, per_joint=True),
    )
    unc = jh.Uncertainty.from_json({"payload": {"dist": "uniform", "low": 0, "high": 10}, ...})

Any parameter of `jaxhydro.studies.parameters.PARAMETERS` (what `default_plant`
accepts) may vary. `relative=True` draws a factor on the nominal plant's value;
`per_joint=True` (actuator symbols only) draws one value per joint, else one
value per sample shared by every joint.

Sampling is by sample index: sample i of parameter p uses the key
fold_in(fold_in(key, i), id(p)), so a sample's values do not depend on the chunk
it is drawn in, nor on the other parameters, and the same seed gives the same
samples. Values outside a parameter's physical range (a negative mass from a
wide normal) are not clipped: the study rejects the sample (counts it and
does not simulate it).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from . import parameters

SUPPORT_SIGMAS = 3.0  # the support of a normal (log-normal): mean (median) +- 3 sigma


def _number(dist, field, v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{dist}: {field} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{dist}: {field} must be finite, got {v!r}")
    return f


@functools.partial(jax.jit, static_argnums=2)
def _draw_all(key, idx, specs):
    """Draws of samples idx (K,) for each (distribution, shape, parameter id) of specs: one
    compiled program per set of distributions (eager, each draw costs a dispatch per op)."""
    fold = lambda i, pid: jax.random.fold_in(jax.random.fold_in(key, i), pid)
    return tuple(jax.vmap(lambda i: d.draw(fold(i, pid), shape))(idx) for d, shape, pid in specs)


@dataclasses.dataclass(frozen=True)
class Distribution:
    """The base class of a parameter's distribution (`Uniform`, `Normal`, `LogNormal`).

    Attributes:
        relative: draw a factor on the nominal plant's value instead of the value itself.
        per_joint: draw one value per joint (actuator symbols only) instead of one shared
            by every joint.
    """

    relative: bool = False
    per_joint: bool = False

    kind = ""  # the JSON "dist" name

    def _set(self, relative, per_joint, **numbers):
        """Fill the frozen fields: each number checked finite, the flags as bools."""
        for field, v in numbers.items():
            object.__setattr__(self, field, _number(self.kind, field, v))
        object.__setattr__(self, "relative", bool(relative))
        object.__setattr__(self, "per_joint", bool(per_joint))

    def draw(self, key, shape):
        """Samples in the distribution's own units (a factor where relative).

        Arguments:
            key: a `jax.random` key.
            shape: the samples' shape.

        Returns:
            An array of `shape`.
        """
        raise NotImplementedError

    def support(self) -> tuple[float, float]:
        """The interval a worst-case search stays in, in the distribution's own units.

        Returns:
            (low, high).
        """
        raise NotImplementedError

    def spread(self) -> float:
        """The standard deviation, in the distribution's own units."""
        raise NotImplementedError

    def to_json(self) -> dict:
        """The distribution as a JSON object: {"dist": kind, its numbers, relative, per_joint}."""
        d = {"dist": self.kind}
        d.update({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})
        return d


@dataclasses.dataclass(frozen=True)
class Uniform(Distribution):
    """Uniform on [low, high].

    Arguments:
        low: the lower end.
        high: the upper end (> low).
        relative: draw a factor on the nominal value.
        per_joint: one draw per joint (actuator symbols only).

    Raises:
        ValueError: a non-finite number, or low >= high.
    """

    low: float = 0.0
    high: float = 1.0
    kind = "uniform"

    def __init__(self, low, high, relative=False, per_joint=False):
        self._set(relative, per_joint, low=low, high=high)
        if not self.low < self.high:
            raise ValueError(f"uniform: low must be < high, got low={self.low:g}, high={self.high:g}")

    def draw(self, key, shape):
        return jax.random.uniform(key, shape, minval=self.low, maxval=self.high)

    def support(self):
        return self.low, self.high

    def spread(self):
        return (self.high - self.low) / math.sqrt(12.0)


@dataclasses.dataclass(frozen=True)
class Normal(Distribution):
    """Normal with a mean and a standard deviation; its support is mean +- 3 std.

    Arguments:
        mean: the mean.
        std: the standard deviation (>= 0).
        relative: draw a factor on the nominal value.
        per_joint: one draw per joint (actuator symbols only).

    Raises:
        ValueError: a non-finite number, or std < 0.
    """

    mean: float = 0.0
    std: float = 1.0
    kind = "normal"

    def __init__(self, mean, std, relative=False, per_joint=False):
        self._set(relative, per_joint, mean=mean, std=std)
        if self.std < 0:
            raise ValueError(f"normal: std must be >= 0, got {self.std:g}")

    def draw(self, key, shape):
        return self.mean + self.std * jax.random.normal(key, shape)

    def support(self):
        return self.mean - SUPPORT_SIGMAS * self.std, self.mean + SUPPORT_SIGMAS * self.std

    def spread(self):
        return self.std


@dataclasses.dataclass(frozen=True)
class LogNormal(Distribution):
    """Log-normal: median * exp(sigma Z), Z standard normal; its support is median exp(+-3 sigma).

    Arguments:
        median: the median (> 0).
        sigma: the standard deviation of the log (>= 0).
        relative: draw a factor on the nominal value.
        per_joint: one draw per joint (actuator symbols only).

    Raises:
        ValueError: a non-finite number, median <= 0, or sigma < 0.
    """

    median: float = 1.0
    sigma: float = 0.1
    kind = "lognormal"

    def __init__(self, median, sigma, relative=False, per_joint=False):
        self._set(relative, per_joint, median=median, sigma=sigma)
        if not self.median > 0:
            raise ValueError(f"lognormal: median must be > 0, got {self.median:g}")
        if self.sigma < 0:
            raise ValueError(f"lognormal: sigma must be >= 0, got {self.sigma:g}")

    def draw(self, key, shape):
        return self.median * jnp.exp(self.sigma * jax.random.normal(key, shape))

    def support(self):
        s = SUPPORT_SIGMAS * self.sigma
        return self.median * math.exp(-s), self.median * math.exp(s)

    def spread(self):
        s2 = self.sigma**2
        return self.median * math.exp(s2 / 2) * math.sqrt(math.expm1(s2))


DISTRIBUTIONS = {d.kind: d for d in (Uniform, Normal, LogNormal)}


def distribution_from_json(name: str, spec) -> Distribution:
    """A distribution from its JSON object.

    Arguments:
        name: the parameter's name (for the error messages).
        spec: {"dist": "uniform" | "normal" | "lognormal", its numbers, "relative",
            "per_joint"}.

    Returns:
        The `Distribution`.

    Raises:
        ValueError: an unknown distribution, a missing or unknown key, or a bad number.
    """
    if not isinstance(spec, dict):
        raise ValueError(f"uncertainty[{name!r}] must be an object like {{'dist': 'uniform', ...}}, got {spec!r}")
    kind = spec.get("dist")
    if kind not in DISTRIBUTIONS:
        raise ValueError(f"uncertainty[{name!r}]: unknown distribution {kind!r}; known: {sorted(DISTRIBUTIONS)}")
    cls = DISTRIBUTIONS[kind]
    fields = [f.name for f in dataclasses.fields(cls)]
    extra = set(spec) - set(fields) - {"dist"}
    if extra:
        raise ValueError(f"uncertainty[{name!r}]: unknown key(s) {sorted(extra)} for {kind!r}; allowed: {fields}")
    required = [f for f in fields if f not in ("relative", "per_joint")]
    missing = [f for f in required if f not in spec]
    if missing:
        raise ValueError(f"uncertainty[{name!r}]: {kind!r} needs {required}, missing {missing}")
    try:
        return cls(**{k: v for k, v in spec.items() if k != "dist"})
    except ValueError as exc:
        raise ValueError(f"uncertainty[{name!r}]: {exc}") from None


class Uncertainty:
    """A set of independent parameter distributions: which plant parameters vary, and how.

    Example: ``Uncertainty(payload=Uniform(0, 10), beta_e=Uniform(0.9, 1.1, relative=True))``.

    Arguments:
        dists: name -> `Distribution` (a dict; or give them as keywords).
        **kw: name -> `Distribution`.

    Raises:
        ValueError: no parameter, an unknown parameter, or `per_joint` on a parameter that
            is not an actuator symbol.
        TypeError: a value that is not a `Distribution`.
    """

    def __init__(self, dists: dict | None = None, **kw):
        dists = dict(dists or {}, **kw)
        if not dists:
            raise ValueError("an Uncertainty needs at least one parameter")
        for name, d in dists.items():
            p = parameters.get(name)
            if not isinstance(d, Distribution):
                raise TypeError(f"uncertainty[{name!r}] must be a Uniform, Normal or LogNormal, got {d!r}")
            if d.per_joint and not p.per_joint:
                raise ValueError(f"uncertainty[{name!r}]: per_joint applies to actuator symbols and the real loop's (valve, friction, sensors) only, not {name!r}")
        self.dists = dict(sorted(dists.items()))

    @classmethod
    def paper_default(cls) -> Uncertainty:
        """Payload uniform 0-10 kg; beta_e, Kt, Vt, Bm, Ps one factor per sample, uniform 0.9-1.1."""
        rel = {k: Uniform(0.9, 1.1, relative=True) for k in ("beta_e", "Kt", "Vt", "Bm", "Ps")}
        return cls(payload=Uniform(0.0, 10.0), **rel)

    @classmethod
    def from_json(cls, spec) -> Uncertainty:
        """An uncertainty from its JSON form (the CLI's --uncertainty).

        Arguments:
            spec: a dict, a JSON string or a path to a JSON file: name -> distribution
                object (see `distribution_from_json`).

        Returns:
            The `Uncertainty`.

        Raises:
            ValueError: a missing file, invalid JSON, or a bad entry.
        """
        if isinstance(spec, (str, pathlib.Path)) and not str(spec).lstrip().startswith("{"):
            path = pathlib.Path(spec)
            if not path.is_file():
                raise ValueError(f"uncertainty file {str(path)!r} does not exist")
            spec = path.read_text()
        if isinstance(spec, str):
            try:
                spec = json.loads(spec)
            except json.JSONDecodeError as exc:
                raise ValueError(f"uncertainty: not valid JSON ({exc})") from None
        if not isinstance(spec, dict):
            raise ValueError(f"uncertainty must be a JSON object name -> distribution, got {type(spec).__name__}")
        for name in spec:
            parameters.get(name)
        return cls({name: distribution_from_json(name, d) for name, d in spec.items()})

    def to_json(self) -> dict:
        """The uncertainty as a JSON object, what `from_json` reads."""
        return {name: d.to_json() for name, d in self.dists.items()}

    @property
    def names(self) -> list[str]:
        """The varying parameters' names, sorted."""
        return list(self.dists)

    def __repr__(self):
        return f"Uncertainty({self.to_json()})"

    def __eq__(self, other):
        return isinstance(other, Uncertainty) and self.to_json() == other.to_json()

    # --- in the plant's units --------------------------------------------------
    def draws(self, key, indices, plant) -> dict[str, np.ndarray]:
        """The distributions' own variables for some samples (a factor where relative).

        Arguments:
            key: a `jax.random` key (the study's seed).
            indices: (K,) sample indices: sample i's draws depend on i alone.
            plant: the nominal `Plant`.

        Returns:
            name -> (K, N) for per_joint parameters, (K,) for the others.
        """
        parameters.check_plant(plant, self.names)
        idx = jnp.asarray(np.asarray(indices, dtype=np.uint32))
        specs = tuple(
            (d, np.shape(parameters.nominal(plant, name)) if d.per_joint else (), zlib.crc32(name.encode()) & 0x7FFFFFFF)
            for name, d in self.dists.items()
        )
        return {name: np.asarray(v, dtype=float) for name, v in zip(self.dists, _draw_all(key, idx, specs))}

    def values(self, draws: dict, plant) -> dict:
        """Parameter values in the plant's units from the draws (traceable).

        Arguments:
            draws: name -> the distributions' own variables (as `draws` returns them).
            plant: the nominal `Plant`.

        Returns:
            name -> (..., N) for actuator symbols (a shared draw broadcast over the joints),
            (...) otherwise.
        """
        out = {}
        for name, d in self.dists.items():
            nom = jnp.asarray(parameters.nominal(plant, name))
            x = jnp.asarray(draws[name])
            if nom.ndim and not d.per_joint:
                x = x[..., None]
            out[name] = x * nom if d.relative else jnp.broadcast_to(x, jnp.broadcast_shapes(x.shape, nom.shape))
        return out

    def sample(self, key, indices, plant) -> dict[str, np.ndarray]:
        """Parameter values of some samples, in the plant's units.

        Arguments:
            key: a `jax.random` key.
            indices: (K,) sample indices.
            plant: the nominal `Plant`.

        Returns:
            name -> (K, N) for actuator symbols, (K,) for the others.
        """
        return {n: np.asarray(v) for n, v in self.values(self.draws(key, indices, plant), plant).items()}

    def draws_of(self, values: dict, plant) -> dict[str, np.ndarray]:
        """The draws of parameter values: the inverse of `values` (for samples read back from disk).

        Arguments:
            values: name -> values in the plant's units.
            plant: the nominal `Plant`.

        Returns:
            name -> draws.
        """
        out = {}
        for name, d in self.dists.items():
            v = np.asarray(values[name], dtype=float)
            nom = np.asarray(parameters.nominal(plant, name), dtype=float)
            x = v / nom if d.relative else v
            out[name] = x[..., 0] if nom.ndim and not d.per_joint else x
        return out

    def physical(self, values: dict) -> np.ndarray:
        """Which samples are physical: every value inside its parameter's physical range.

        Arguments:
            values: name -> (K, ...) values in the plant's units.

        Returns:
            (K,) bool.
        """
        ok = None
        for name, v in values.items():
            good = parameters.get(name).physical(v)
            good = good.reshape(good.shape[0], -1).all(axis=1)
            ok = good if ok is None else ok & good
        return ok

    def draw_box(self, plant) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The box of the draws: each distribution's support (a uniform's interval,
        `SUPPORT_SIGMAS` sigma of a normal), inside the physical range.

        Arguments:
            plant: the nominal `Plant`.

        Returns:
            name -> (lo, hi) in draw units.
        """
        out = {}
        for name, d in self.dists.items():
            p = parameters.get(name)
            lo, hi = d.support()
            nom = np.asarray(parameters.nominal(plant, name), dtype=float)
            scale = nom if d.relative else np.ones_like(nom)
            shared = not d.per_joint  # one draw for every joint: the tightest joint bounds it
            # the physical range in draw units (every parameter's nominal is > 0 where relative)
            if p.lo is not None:
                b = p.lo / scale * (1 + 1e-9) + (1e-12 if p.lo_open else 0.0)
                lo = np.maximum(lo, np.max(b) if shared else b)
            if p.hi is not None:
                b = p.hi / scale
                hi = np.minimum(hi, np.min(b) if shared else b)
            shape = np.shape(nom) if d.per_joint else ()
            out[name] = (np.broadcast_to(lo, shape).astype(float), np.broadcast_to(hi, shape).astype(float))
        return out

    def vertices(self, plant, max_vertices: int = 64, seed: int = 0) -> dict[str, np.ndarray]:
        """Draws at the vertices of `draw_box`.

        Every combination of each parameter at the low or the high end of its support (a
        per_joint parameter's joints together): 2^d samples for d parameters; where that
        exceeds `max_vertices`, that many distinct vertices chosen at random.

        Arguments:
            plant: the nominal `Plant`.
            max_vertices: the most vertices returned (>= 1).
            seed: the choice's seed where there are more.

        Returns:
            name -> (V, ...) draws, like `draws`.
        """
        box = self.draw_box(plant)
        d = len(box)
        if not isinstance(max_vertices, (int, np.integer)) or max_vertices < 1:
            raise ValueError(f"max_vertices must be an integer >= 1, got {max_vertices!r}")
        if 2**d <= max_vertices:
            codes = np.arange(2**d)
        else:
            rng = np.random.default_rng(seed)
            codes = np.unique(rng.integers(0, 2**d, size=4 * max_vertices))
            codes = rng.permutation(codes)[:max_vertices]
        bits = (codes[:, None] >> np.arange(d)[None, :]) & 1  # (V, d): 0 low end, 1 high end
        return {name: np.where(bits[:, i].reshape((-1,) + (1,) * lo.ndim) == 1, hi, lo)
                for i, (name, (lo, hi)) in enumerate(box.items())}  # fmt: skip

    def support(self, plant) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The box of the values, in the plant's units (see `draw_box`).

        Arguments:
            plant: the nominal `Plant`.

        Returns:
            name -> (lo, hi).
        """
        box = self.draw_box(plant)
        lo = self.values({n: b[0] for n, b in box.items()}, plant)
        hi = self.values({n: b[1] for n, b in box.items()}, plant)
        return {n: (np.asarray(lo[n]), np.asarray(hi[n])) for n in box}

    def spread(self) -> dict[str, float]:
        """The standard deviation of each parameter's draw.

        Returns:
            name -> std, in draw units.
        """
        return {name: d.spread() for name, d in self.dists.items()}
