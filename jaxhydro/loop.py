"""The loop a real rig runs: its valve, delay, friction, sensors and estimator, in one object
and one JSON format, the loop file, that `jaxhydro reproduce`, `montecarlo` and `tune` read
(`--loop FILE`; docs/guides/real-loop.md).

The loop file is a JSON object; every entry is optional, and an absent one is the paper's
ideal part (a static valve, no delay, no friction, the exact state)::

    {"valve": {"model": "second-order", "omega_v": 502.0, "zeta_v": 0.7},
     "delay": 1,
     "friction": {"coulomb": 0.02, "speed_scale": 0.01},
     "sensors": {"angle_resolution": 6e-6, "angle_noise": 0.0, "pressure_noise": 2e4},
     "estimator": {"model": "filtered-difference", "cutoff": 400.0}}

Each number is a scalar (every joint) or a list of one per joint. The parts are the
package's own classes (`jaxhydro.valve`, `jaxhydro.Friction`, `jaxhydro.Sensors`,
`jaxhydro.estimators`), which check their values; a bad value is refused in one line that
names the file and the key.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from collections.abc import Mapping

import numpy as np

from . import _checks
from . import estimators as _estimators
from .estimators import AbstractEstimator, ExactState
from .friction import FRICTION_SYMBOLS, Friction
from .sensors import SENSOR_FIELDS, Sensors
from .valve import VALVES, AbstractValve, IdealValve

LOOP_KEYS = ("valve", "delay", "friction", "sensors", "estimator")

# parameter: unit, for the messages and the docs
VALVE_UNITS = {"omega_v": "rad/s", "zeta_v": ""}
FRICTION_UNITS = {"coulomb": "N m", "viscous": "N m s/rad", "stribeck": "N m", "stribeck_speed": "rad/s",
                  "speed_scale": "rad/s"}  # fmt: skip
ESTIMATOR_UNITS = {"cutoff": "Hz", "lipschitz": "rad/s^3", "gains": "", "smoothing": "L dt^3"}


def _estimator_classes() -> dict:
    """The estimators a loop file names: model name -> class (the pressure observer where
    this jaxhydro has it)."""
    table = {"exact": ExactState, "filtered-difference": _estimators.FilteredDifference,
             "levant": _estimators.LevantDifferentiator}  # fmt: skip
    pressure = getattr(_estimators, "PressureObserver", None)
    if pressure is not None:
        table["pressure"] = pressure
    return table


ESTIMATORS = _estimator_classes()
# the fields of an estimator class the loop file does not give as numbers: the pressure
# observer's model (the controller's nominal plant) and its velocity estimator (an object)
_NOT_NUMBERS = ("model", "velocity")


class _Refused(ValueError):
    """A refusal whose message already names the loop entry (`where`)."""


def _fields(cls) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init]


def _required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _numbers(where: str, value) -> np.ndarray:
    """A loop file's number: a float array of a scalar or one value per joint."""
    what = f"{where} must be a number or a list of numbers (one per joint), got {value!r}"
    if value is None or isinstance(value, (bool, str, Mapping)):
        raise _Refused(what)
    if isinstance(value, (list, tuple)) and any(isinstance(v, (bool, str)) or v is None for v in value):
        raise _Refused(what)
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise _Refused(what) from None
    if a.ndim > 1 or a.size == 0:
        raise _Refused(what)
    return a


def _build(where: str, cls, kw: dict):
    """cls(**kw), its own checks' refusal as one line naming the entry: "valve.omega_v must ..."."""
    try:
        return cls(**kw)
    except (ValueError, TypeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        first = msg.split(" ", 1)[0]
        names = {f.name for f in _fields(cls)}
        raise _Refused(f"{where}.{msg}" if first in names else f"{where}: {msg}") from None


def _entry(where: str, d, example: str) -> Mapping:
    if not isinstance(d, Mapping):
        raise _Refused(f"{where} must be a JSON object like {example}, got {d!r}")
    return d


def _model(where: str, d: Mapping, table: dict, what: str) -> str:
    name = d.get("model")
    if name is None:
        raise _Refused(f"{where}.model is missing: name the {what}, one of {', '.join(table)}")
    if name not in table:
        raise _Refused(f"unknown {where}.model {name!r}; choose from {', '.join(table)}")
    return name


def _parameters(where: str, d: Mapping, allowed, what: str) -> dict:
    """The numbers of an entry, each checked for its key and its type."""
    unknown = [k for k in d if k != "model" and k not in allowed]
    if unknown:
        raise _Refused(f"unknown key {where}.{unknown[0]} for {what}; allowed: {', '.join(allowed) or '(none)'}")
    return {k: _numbers(f"{where}.{k}", v) for k, v in d.items() if k != "model" and k not in _NOT_NUMBERS}


def _need(where: str, cls, given, units: dict, what: str) -> None:
    for f in _fields(cls):
        if _required(f) and f.name not in given and f.name not in _NOT_NUMBERS:
            unit = f" ({units[f.name]})" if units.get(f.name) else ""
            raise _Refused(f"{what} needs {where}.{f.name}{unit}")


def _valve(d) -> AbstractValve:
    d = _entry("valve", d, '{"model": "first-order", "omega_v": 502.0}')
    name = _model("valve", d, VALVES, "valve model")
    cls = VALVES[name]
    names = cls.parameter_names()
    kw = _parameters("valve", d, names, f"a{'n' if name == 'ideal' else ''} {name} valve")
    _need("valve", cls, kw, VALVE_UNITS, f"a {name} valve")
    return _build("valve", cls, kw)


def _friction(d) -> Friction:
    d = _entry("friction", d, '{"coulomb": 0.02, "speed_scale": 0.01}')
    if "model" in d:
        raise _Refused(f"unknown key friction.model; allowed: {', '.join(FRICTION_SYMBOLS)}")
    return _build("friction", Friction, _parameters("friction", d, FRICTION_SYMBOLS, "friction"))


def _sensors(d) -> Sensors:
    d = _entry("sensors", d, '{"angle_resolution": 6e-6, "pressure_noise": 2e4}')
    if "model" in d:
        raise _Refused(f"unknown key sensors.model; allowed: {', '.join(SENSOR_FIELDS)}")
    return _build("sensors", Sensors, _parameters("sensors", d, tuple(SENSOR_FIELDS), "sensors"))


def _estimator(d, model, where: str = "estimator") -> AbstractEstimator:
    d = _entry(where, d, '{"model": "filtered-difference", "cutoff": 400.0}')
    name = _model(where, d, ESTIMATORS, "estimator")
    cls = ESTIMATORS[name]
    names = [f.name for f in _fields(cls) if f.name != "model"]
    kw = _parameters(where, d, names, f"the {name} estimator")
    _need(where, cls, kw, ESTIMATOR_UNITS, f"the {name} estimator")
    if "velocity" in names:
        if "velocity" in d:
            if isinstance(d["velocity"], Mapping) and d["velocity"].get("model") == name:
                raise _Refused(f"{where}.velocity cannot be another {name} estimator")
            kw["velocity"] = _estimator(d["velocity"], model, f"{where}.velocity")
    if "model" in {f.name for f in _fields(cls)}:
        if model is None:
            from .plant import default_plant

            model = default_plant()
        kw["model"] = model
    return _build(where, cls, kw)


def _delay(d) -> int:
    try:
        return _checks.check_delay(d)
    except ValueError as exc:
        raise _Refused(str(exc)) from None


def _is_zero(*arrays) -> bool:
    return all(not np.any(np.asarray(a)) for a in arrays)


def _json_number(a):
    return np.asarray(a, dtype=float).tolist()


def _name_of(obj, table: dict, what: str) -> str:
    """The loop file's model name of a part; ValueError for a class the file cannot name."""
    for name, cls in table.items():
        if type(obj) is cls:
            return name
    raise ValueError(f"a {type(obj).__name__} {what} has no loop-file form (models: {', '.join(table)})")


def _estimator_dict(e: AbstractEstimator) -> dict:
    name = _name_of(e, ESTIMATORS, "estimator")
    out = {"model": name}
    for f in _fields(type(e)):
        if f.name == "model":
            continue
        value = getattr(e, f.name)
        if f.name == "velocity":
            out["velocity"] = _estimator_dict(value)
        elif f.name == "cutoff" and np.all(np.isinf(np.asarray(value))):
            continue  # no filter (the pressure observer's default): JSON has no infinity
        else:
            out[f.name] = _json_number(value)
    return out


def _fmt(a, scale: float = 1.0, unit: str = "") -> str:
    """A per-joint value as "80" or "80/90/100", with its unit."""
    v = np.atleast_1d(np.asarray(a, dtype=float)) * scale
    text = "/".join(f"{x:.3g}" for x in v)
    return f"{text} {unit}" if unit else text


def _estimator_text(e: AbstractEstimator) -> str:
    try:
        d = _estimator_dict(e)
    except ValueError:  # an estimator of your own
        return type(e).__name__
    name = d["model"]
    if name == "filtered-difference":
        return f"filtered-difference {_fmt(d['cutoff'], unit='Hz')}"
    if name == "levant":
        return f"levant L {_fmt(d['lipschitz'], unit='rad/s^3')}"
    if name == "pressure":
        cutoff = f", {_fmt(d['cutoff'], unit='Hz')} filter" if "cutoff" in d else ""
        return f"pressure observer ({_estimator_text(e.velocity)} velocity{cutoff})"
    return name


@dataclasses.dataclass(frozen=True, eq=False)
class Loop:
    """The loop a real rig runs around the arm: what lies between the controller's command
    and the plant (the valve's spool, friction), and between the plant and the controller
    (sensors, an estimator, a delay). Every part left out is the paper's ideal one.

    Example: ``Loop.from_file("loop.json")``, then
    ``jh.simulate(loop.apply(plant), controller, ref, **loop.options)``.

    Parts equal to the paper's are stored as None: a static valve (`IdealValve`), friction
    of zero torque, sensors with every error level 0, the exact state (`ExactState`).

    Attributes:
        valve: the spool's dynamics (`FirstOrderValve`, `SecondOrderValve`), or None
            (the paper's static valve).
        delay: whole control periods between a measurement and its command (>= 0).
        friction: the motor shafts' `Friction`, or None (none).
        sensors: the rig's `Sensors`, or None (the exact measurement).
        estimator: what the controller sees of the sensors (`FilteredDifference`,
            `LevantDifferentiator`, `PressureObserver`), or None (the exact state).

    Raises:
        TypeError: a part of the wrong class.
        ValueError: a delay that is not a whole number >= 0.
    """

    valve: AbstractValve | None = None
    delay: int = 0
    friction: Friction | None = None
    sensors: Sensors | None = None
    estimator: AbstractEstimator | None = None

    def __post_init__(self):
        for name, cls in (("valve", AbstractValve), ("friction", Friction), ("sensors", Sensors),
                          ("estimator", AbstractEstimator)):  # fmt: skip
            value = getattr(self, name)
            if value is not None and not isinstance(value, cls):
                raise TypeError(f"{name} must be a jaxhydro {cls.__name__} or None, got {value!r}")
        object.__setattr__(self, "delay", _delay(self.delay))
        if isinstance(self.valve, IdealValve):
            object.__setattr__(self, "valve", None)
        if self.friction is not None and _is_zero(self.friction.coulomb, self.friction.viscous, self.friction.stribeck):
            object.__setattr__(self, "friction", None)
        if self.sensors is not None and self.sensors.ideal:
            object.__setattr__(self, "sensors", None)
        if type(self.estimator) is ExactState:
            object.__setattr__(self, "estimator", None)

    # --- the loop file ------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: Mapping, *, model=None, source: str = "loop") -> Loop:
        """A loop from its JSON form (the loop file's contents).

        Arguments:
            d: a mapping with any of the keys "valve", "delay", "friction", "sensors" and
                "estimator" (docs/guides/real-loop.md gives every key, its unit and default).
            model: the controller's model of the plant, which the pressure observer
                ("estimator": {"model": "pressure"}) computes with (default: the nominal
                default arm, `jaxhydro.default_plant()`).
            source: what the messages call `d` ("loop file loop.json").

        Returns:
            The `Loop`.

        Raises:
            ValueError: an unknown key or model, a missing parameter, or a value outside
                its range, in one line: "<source>: valve.omega_v must be finite and in
                (0, inf) rad/s, got -1.0".
        """
        try:
            if not isinstance(d, Mapping):
                raise _Refused(f"must be a JSON object with any of the keys {', '.join(LOOP_KEYS)}, got {d!r}")
            unknown = [k for k in d if k not in LOOP_KEYS]
            if unknown:
                raise _Refused(f"unknown key {unknown[0]!r}; allowed: {', '.join(LOOP_KEYS)}")
            return cls(
                valve=_valve(d["valve"]) if "valve" in d else None,
                delay=_delay(d.get("delay", 0)),
                friction=_friction(d["friction"]) if "friction" in d else None,
                sensors=_sensors(d["sensors"]) if "sensors" in d else None,
                estimator=_estimator(d["estimator"], model) if "estimator" in d else None,
            )
        except _Refused as exc:
            raise ValueError(f"{source}: {exc}") from None

    @classmethod
    def from_file(cls, path, *, model=None) -> Loop:
        """A loop from a loop file.

        Arguments:
            path: the JSON file.
            model: as for `from_dict`.

        Returns:
            The `Loop`.

        Raises:
            ValueError: a missing file, invalid JSON, or a bad entry (`from_dict`), in one
                line naming the file.
        """
        return cls.from_dict(read_json(path, "loop file"), model=model, source=f"loop file {path}")

    def to_dict(self) -> dict:
        """The loop's JSON form, what `from_dict` reads: the parts that are not the paper's,
        each with all its parameters (an ideal loop: {}).

        Returns:
            A JSON-able dict.

        Raises:
            ValueError: traced parameters, or a part of a class the loop file cannot name
                (your own valve or estimator).
        """
        if not _checks.is_concrete((self.valve, self.friction, self.sensors, self.estimator)):
            raise ValueError("a loop with traced parameters has no JSON form: call to_dict outside jit/vmap/grad")
        out = {}
        if self.valve is not None:
            name = _name_of(self.valve, VALVES, "valve")
            out["valve"] = {"model": name, **{k: _json_number(getattr(self.valve, k))
                                              for k in self.valve.parameter_names()}}  # fmt: skip
        if self.delay:
            out["delay"] = self.delay
        if self.friction is not None:
            out["friction"] = {k: _json_number(getattr(self.friction, k)) for k in FRICTION_SYMBOLS}
        if self.sensors is not None:
            out["sensors"] = self.sensors.to_dict()
        if self.estimator is not None:
            out["estimator"] = _estimator_dict(self.estimator)
        return out

    # --- what the rollout takes ----------------------------------------------------------
    @property
    def ideal(self) -> bool:
        """True when every part is the paper's (the loop changes nothing)."""
        return all(x is None for x in (self.valve, self.friction, self.sensors, self.estimator)) and not self.delay

    @property
    def continuous(self) -> bool:
        """Whether the continuous-time loop (`simulate(mode="continuous")`) can run it: a
        static valve, no delay, no sensors and the exact state (friction is allowed)."""
        return self.valve is None and not self.delay and self.sensors is None and self.estimator is None

    @property
    def options(self) -> dict:
        """The keyword arguments of `simulate`, `monte_carlo` and `tuning.tune` that run this
        loop's delay and estimator ({} for the paper's)."""
        kw = {}
        if self.delay:
            kw["delay"] = self.delay
        if self.estimator is not None:
            kw["estimator"] = self.estimator
        return kw

    def apply(self, plant):
        """The plant with this loop's valve, friction and sensors (a part left out: the
        paper's; whatever the plant had before is replaced).

        Arguments:
            plant: a `jaxhydro.Plant`.

        Returns:
            The new `Plant` (the paper's loop: a plant equal to `plant` where it had the
            paper's parts).

        Raises:
            TypeError: `plant` not a `jaxhydro.Plant`.
            ValueError: a per-joint list whose length is not the plant's joint count.
        """
        import equinox as eqx

        from .plant import Plant

        if not isinstance(plant, Plant):
            raise TypeError(f"Loop.apply needs a jaxhydro.Plant, got {type(plant).__name__}")
        n = plant.n_joints
        valve = IdealValve() if self.valve is None else self.valve
        checks = [("valve", valve, valve.parameter_names()), ("friction", self.friction, FRICTION_SYMBOLS),
                  ("sensors", self.sensors, tuple(SENSOR_FIELDS))]  # fmt: skip
        for part, obj, names in checks:
            for name in names if obj is not None else ():
                shape = np.shape(getattr(obj, name))
                if shape not in ((), (n,)):
                    raise ValueError(f"{part}.{name} must be a number or a list of {n} (one per joint), "
                                     f"got shape {shape}")  # fmt: skip
        none = lambda x: x is None  # noqa: E731
        plant = eqx.tree_at(lambda p: p.actuators.valve, plant, valve)
        plant = eqx.tree_at(lambda p: p.actuators.friction, plant, self.friction, is_leaf=none)
        return eqx.tree_at(lambda p: p.sensors, plant, self.sensors, is_leaf=none)

    def describe(self) -> str:
        """A one-line summary, e.g. "second-order valve 79.9 Hz (zeta 0.7), delay 1,
        sensors (resolution 6e-06 rad, pressure noise 2e+04 Pa), filtered-difference 400 Hz".

        Returns:
            The summary ("the paper's ideal loop" for the paper's).
        """
        if self.ideal:
            return "the paper's ideal loop (static valve, no delay, no friction, exact state)"
        parts = []
        if self.valve is not None:
            name = type(self.valve).__name__
            for n, c in VALVES.items():
                name = n if type(self.valve) is c else name
            text = f"{name} valve"
            if hasattr(self.valve, "omega_v"):
                text += f" {_fmt(self.valve.omega_v, 1 / (2 * math.pi), 'Hz')}"
            if hasattr(self.valve, "zeta_v"):
                text += f" (zeta {_fmt(self.valve.zeta_v)})"
            parts.append(text)
        if self.delay:
            parts.append(f"delay {self.delay}")
        if self.friction is not None:
            f = self.friction
            terms = [f"{label} {_fmt(getattr(f, k), unit=FRICTION_UNITS[k])}"
                     for k, label in (("coulomb", "coulomb"), ("viscous", "viscous"), ("stribeck", "stribeck"))
                     if np.any(np.asarray(getattr(f, k)))]  # fmt: skip
            if np.any(np.asarray(f.stribeck)):
                terms.append(f"stribeck speed {_fmt(f.stribeck_speed, unit='rad/s')}")
            terms.append(f"speed scale {_fmt(f.speed_scale, unit='rad/s')}")
            parts.append(f"friction ({', '.join(terms)})")
        if self.sensors is not None:
            s = self.sensors
            terms = [f"{label} {_fmt(getattr(s, k), unit=SENSOR_FIELDS[k])}"
                     for k, label in (("angle_resolution", "resolution"), ("angle_noise", "angle noise"),
                                      ("pressure_noise", "pressure noise"))
                     if np.any(np.asarray(getattr(s, k)))]  # fmt: skip
            parts.append(f"sensors ({', '.join(terms)})")
        if self.estimator is not None:
            parts.append(_estimator_text(self.estimator))
        return ", ".join(parts)


def read_json(path, what: str):
    """A JSON file's contents, or ValueError in one line naming the file.

    Arguments:
        path: the file.
        what: what the messages call it ("loop file").

    Returns:
        The parsed JSON.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"{what} {path} does not exist")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what} {path}: not valid JSON ({str(exc).splitlines()[0]})") from None
