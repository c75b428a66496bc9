"""The plant parameters a study may vary: every symbol `jaxhydro.default_plant` accepts.

`nominal(plant, name)` reads a parameter's value off a plant and
`apply(plant, values)` returns the plant with new values, as pure functions of
pytrees: under `jax.vmap` over `values` they build a batch of plants.

* payload (kg), U_max (V), g (m/s^2): scalars, one per sample;
* actuator symbols (beta_e, Vt, Dm, Jm, Bm, Kt, G, Gn, n_g, Cd, w, rho, Ps,
  Kv; docs/model.md 2): (N,) per joint; a scalar value applies to every joint;
* arm symbols (d1, Izz1, m2, l2, lc2, m3, l3, lc3; docs/model.md 1): scalars of
  the default anthropomorphic arm (`jaxhydro.anthropomorphic_arm`), rebuilt with
  the new value so that coupled leaves follow (the rods' inertia m l^2 / 12);
* the real loop's (docs/model.md 9), (N,) per joint like the actuator symbols, on a
  plant that has the part: the valve's (omega_v rad/s, zeta_v), the friction's
  (coulomb, viscous, stribeck, stribeck_speed, speed_scale) and the sensors'
  (angle_resolution, angle_noise rad, pressure_noise Pa);
* one joint's entry of a per-joint symbol, by the arm's joint name: ``beta_e.elbow_joint``
  (`Arm.names`: a URDF's joint names, else joint_1..joint_N), a scalar per sample;
* one link's mass by the arm's link name (`Arm.link_names`): ``link_mass.wrist_3_link``, kg.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..actuator import ACTUATOR_SYMBOLS
from ..arm import Arm, anthropomorphic_arm
from ..plant import ARM_SYMBOLS, Plant
from ..sensors import SENSOR_FIELDS


@dataclasses.dataclass(frozen=True)
class Parameter:
    """A variable of the plant a study may vary.

    Attributes:
        name: its symbol ("payload", "beta_e", ...).
        unit: its unit.
        lo: the lower end of its physical range (None: unbounded).
        lo_open: whether `lo` itself is excluded.
        hi: the upper end (None: unbounded).
        kind: "actuator", "valve", "friction", "sensors" (each per joint), "arm", "payload",
            "u_max" or "g".
    """

    name: str
    unit: str
    lo: float | None
    lo_open: bool
    hi: float | None
    kind: str
    member: str | None = None  # the joint (or link) of a SYMBOL.NAME parameter

    @property
    def symbol(self) -> str:
        """The symbol without its member: "beta_e" of "beta_e.elbow_joint"."""
        return self.name.split(".", 1)[0]

    @property
    def per_joint(self) -> bool:
        """Whether the parameter has one value per joint (the actuators', the valve's, the
        friction's and the sensors', unless one joint's entry is named)."""
        return self.kind in PER_JOINT_KINDS and self.member is None

    def interval(self) -> str:
        """The physical range in interval notation, e.g. "(0, inf)"."""
        left = "-inf" if self.lo is None else f"{self.lo:g}"
        right = "inf" if self.hi is None else f"{self.hi:g}"
        return ("(" if self.lo_open or self.lo is None else "[") + left + ", " + right + ("]" if self.hi is not None else ")")

    def physical(self, v) -> np.ndarray:
        """Whether values lie inside the physical range.

        Arguments:
            v: values.

        Returns:
            A bool array shaped like v.
        """
        v = np.asarray(v, dtype=float)
        ok = np.isfinite(v)
        if self.lo is not None:
            ok &= (v > self.lo) if self.lo_open else (v >= self.lo)
        if self.hi is not None:
            ok &= v <= self.hi
        return ok


_ARM_UNITS = dict(d1="m", Izz1="kg m^2", m2="kg", l2="m", lc2="m", m3="kg", l3="m", lc3="m")

PARAMETERS: dict[str, Parameter] = {
    "payload": Parameter("payload", "kg", 0.0, False, None, "payload"),
    **{k: Parameter(k, _ARM_UNITS[k], 0.0, False, None, "arm") for k in ARM_SYMBOLS},
    **{k: Parameter(k, u, lo, lo_open, hi, "actuator") for k, (u, lo, lo_open, hi) in ACTUATOR_SYMBOLS.items()},
    "U_max": Parameter("U_max", "V", 0.0, True, None, "u_max"),
    "g": Parameter("g", "m/s^2", 0.0, False, None, "g"),
    "omega_v": Parameter("omega_v", "rad/s", 0.0, True, None, "valve"),
    "zeta_v": Parameter("zeta_v", "", 0.0, False, None, "valve"),
    **{k: Parameter(k, u, 0.0, k in ("stribeck_speed", "speed_scale"), None, "friction") for k, u in (
        ("coulomb", "N m"), ("viscous", "N m s/rad"), ("stribeck", "N m"), ("stribeck_speed", "rad/s"),
        ("speed_scale", "rad/s"))},
    **{k: Parameter(k, u, 0.0, False, None, "sensors") for k, u in SENSOR_FIELDS.items()},
}  # fmt: skip
PER_JOINT_KINDS = ("actuator", "valve", "friction", "sensors")


_PART_PATH = {  # the plant's part that holds a real-loop parameter, by kind
    "valve": lambda p: p.actuators.valve,
    "friction": lambda p: p.actuators.friction,
    "sensors": lambda p: p.sensors,
}


def _part(plant: Plant, kind: str):
    """The plant's valve, friction or sensors (`kind`)."""
    return _PART_PATH[kind](plant)


_PART_HINT = {
    "valve": "a valve with that parameter (e.g. valve=jaxhydro.SecondOrderValve(...), --valve second-order)",
    "friction": "friction (friction=jaxhydro.Friction(...), or a 'friction' table in the loop file)",
    "sensors": "sensors (sensors=jaxhydro.Sensors(...), --sensors FILE)",
}


LINK_MASS = Parameter("link_mass", "kg", 0.0, False, None, "link")  # only as link_mass.LINK


def get(name: str) -> Parameter:
    """The `Parameter` of a name.

    Arguments:
        name: a symbol `jaxhydro.default_plant` accepts, SYMBOL.JOINT for one joint's entry
            of a per-joint symbol, or link_mass.LINK.

    Returns:
        Its `Parameter`.

    Raises:
        ValueError: an unknown name, or a member of a symbol that is not per joint.
    """
    symbol, _, member = name.partition(".")
    if member:
        base = LINK_MASS if symbol == "link_mass" else get(symbol)
        if base.kind != "link" and not base.per_joint:
            raise ValueError(f"unknown plant parameter {name!r}: {symbol} has no value per joint to pick "
                             f"{member!r} from (SYMBOL.JOINT takes the per-joint symbols and link_mass.LINK)")  # fmt: skip
        return dataclasses.replace(base, name=name, member=member)
    if name not in PARAMETERS:
        raise ValueError(f"unknown plant parameter {name!r}; the parameters are {sorted(PARAMETERS)}, "
                         "SYMBOL.JOINT (one joint's entry of a per-joint symbol) and link_mass.LINK")  # fmt: skip
    return PARAMETERS[name]


def _member_index(plant: Plant, p: Parameter) -> int:
    """The joint (or link) index a SYMBOL.NAME parameter names on this plant's arm."""
    arm = plant.arm
    names = arm.link_names if p.kind == "link" else arm.names
    if p.member not in (names or ()):
        what = "link" if p.kind == "link" else "joint"
        have = list(names) if names else "none (the arm has no link names: link_mass.LINK needs a URDF arm)"
        raise ValueError(f"uncertainty on {p.name!r}: the arm has no {what} {p.member!r} (its {what}s: {have})")
    return list(names).index(p.member)


def _arm_symbols(arm) -> dict:
    """The anthropomorphic arm's symbols read off its leaves."""
    return dict(
        d1=arm.joint_origin[1, 2], Izz1=arm.link_inertia[0, 2, 2], m2=arm.link_mass[1], l2=arm.joint_origin[2, 0],
        lc2=arm.link_com[1, 0], m3=arm.link_mass[2], l3=arm.tool[0], lc3=arm.link_com[2, 0],
    )  # fmt: skip


def check_plant(plant: Plant, names) -> None:
    """Check that a plant can carry some parameters.

    Arguments:
        plant: the nominal plant.
        names: parameter names.

    Raises:
        TypeError: the plant is not a `jaxhydro.Plant`.
        ValueError: an unknown name, an arm symbol on an arm other than the default
            anthropomorphic one, or `g` where gravity is not along -z.
    """
    if not isinstance(plant, Plant):
        raise TypeError(f"the nominal plant must be a jaxhydro.Plant, got {type(plant).__name__}")
    for name in names:
        p = get(name)
        if p.member is not None:
            _member_index(plant, p)
    arm_names = [n for n in names if get(n).kind == "arm"]
    if arm_names:
        arm = plant.arm
        rebuilt = anthropomorphic_arm(**_arm_symbols(arm), payload=arm.payload) if arm.n_joints == 3 else None
        same = rebuilt is not None and all(
            np.allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
            for a, b in zip(jax.tree_util.tree_leaves(arm), jax.tree_util.tree_leaves(rebuilt))
        )
        if not same or type(arm) is not Arm:  # a subclass's own dynamics would be lost in the rebuild
            raise ValueError(
                f"uncertainty on {arm_names}: these are symbols of the default anthropomorphic arm "
                "(jaxhydro.default_plant); this plant's arm is another chain"
                + (f" ({type(arm).__name__})" if type(arm) is not Arm else "")
                + ". Vary its leaves directly instead."
            )
    if "g" in names and not np.allclose(np.asarray(plant.gravity)[:2], 0.0):
        raise ValueError("uncertainty on 'g' needs gravity along -z (as default_plant builds it)")
    for name in names:
        p = get(name)
        part = _part(plant, p.kind) if p.kind in _PART_PATH else None
        if p.kind in _PART_PATH and not hasattr(part, p.symbol):
            has = "none" if part is None else type(part).__name__
            raise ValueError(f"uncertainty on {name!r}: the nominal plant's {p.kind} ({has}) has no {p.symbol}; "
                             f"give the nominal plant {_PART_HINT[p.kind]}")  # fmt: skip


def nominal(plant: Plant, name: str):
    """A parameter's value on a plant.

    Arguments:
        plant: the plant.
        name: the parameter.

    Returns:
        (N,) for actuator symbols, () otherwise, in the parameter's unit.
    """
    p = get(name)
    if p.member is not None:
        whole = plant.arm.link_mass if p.kind == "link" else nominal(plant, p.symbol)
        return jnp.asarray(whole)[_member_index(plant, p)]
    kind = p.kind
    if kind == "actuator":
        return getattr(plant.actuators, name)
    if kind in _PART_PATH:
        return jnp.broadcast_to(jnp.asarray(getattr(_part(plant, kind), name)), (plant.n_joints,))
    if kind == "arm":
        return _arm_symbols(plant.arm)[name]
    if kind == "payload":
        return plant.arm.payload
    if kind == "u_max":
        return plant.u_max
    return -plant.gravity[2]


def _with_members(plant: Plant, values: dict) -> dict:
    """`values` with each SYMBOL.NAME entry written into its symbol's per-joint array (the
    symbol's own value where given, else the plant's), so that `apply` sees whole symbols."""
    out = {k: v for k, v in values.items() if "." not in k}
    for name, v in values.items():
        p = get(name)
        if p.member is None:
            continue
        i = _member_index(plant, p)
        whole = out.get(p.symbol, plant.arm.link_mass if p.kind == "link" else nominal(plant, p.symbol))
        whole = jnp.broadcast_to(jnp.asarray(whole, dtype=float), (plant.n_joints,))
        out[p.symbol] = whole.at[i].set(jnp.asarray(v, dtype=whole.dtype))
    return out


def apply(plant: Plant, values: dict) -> Plant:
    """A plant with some parameters replaced (traceable: under `jax.vmap` it builds a batch).

    Arguments:
        plant: the nominal plant.
        values: name -> new value (an actuator symbol's scalar applies to every joint).

    Returns:
        The new `Plant`.
    """
    values = _with_members(plant, values)
    arm = plant.arm
    if "link_mass" in values:
        arm = eqx.tree_at(lambda a: a.link_mass, arm, values.pop("link_mass"))
    arm_kw = {k: v for k, v in values.items() if PARAMETERS[k].kind == "arm"}
    if arm_kw:
        arm = anthropomorphic_arm(**{**_arm_symbols(arm), **arm_kw}, payload=arm.payload)
    if "payload" in values:
        arm = eqx.tree_at(lambda a: a.payload, arm, jnp.asarray(values["payload"], dtype=arm.payload.dtype))
    act = plant.actuators
    act_kw = {k: v for k, v in values.items() if PARAMETERS[k].kind == "actuator"}
    if act_kw:
        n = plant.n_joints
        names = list(act_kw)
        new = [jnp.broadcast_to(jnp.asarray(act_kw[k], dtype=getattr(act, k).dtype), (n,)) for k in names]
        act = eqx.tree_at(lambda a: [getattr(a, k) for k in names], act, new)
    out = eqx.tree_at(lambda p: (p.arm, p.actuators), plant, (arm, act))
    for kind, path in _PART_PATH.items():
        kw = {k: v for k, v in values.items() if PARAMETERS[k].kind == kind}
        if kw:
            new = [jnp.broadcast_to(jnp.asarray(v, dtype=float), (plant.n_joints,)) for v in kw.values()]
            out = eqx.tree_at(lambda p: [getattr(path(p), k) for k in kw], out, new)
    if "U_max" in values:
        out = eqx.tree_at(lambda p: p.u_max, out, jnp.asarray(values["U_max"], dtype=plant.u_max.dtype))
    if "g" in values:
        g = jnp.asarray(values["g"], dtype=plant.gravity.dtype)
        out = eqx.tree_at(lambda p: p.gravity, out, jnp.stack([jnp.zeros_like(g), jnp.zeros_like(g), -g]))
    return out
