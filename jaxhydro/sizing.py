"""Actuators for an arm of one's own: from a file of docs/model.md symbols, and sized for a
motion.

An actuator file (TOML or JSON) is one table of symbols; a scalar applies to every joint, a
table by joint name (or a list, one entry per joint) gives per-joint values, and a joint a
table leaves out keeps docs/model.md's default::

    beta_e = 0.8e9          # Pa, every joint
    Ps = 21e6               # Pa
    [Dm]                    # m^3/rad, by joint name
    shoulder_lift_joint = 8e-6
    elbow_joint = 4e-6

`size_for` chooses each joint's motor displacement D_m so that the torque the motion needs
(the shaft torque of docs/model.md 2 along the reference, gravity, inertia, the spring and
the gear included: what `jaxhydro.capacity` computes) stays within `margin` of what the motor
gives, D_m P_s; and, where the valve could not pass the flow that displacement takes at the
motion's peak speed, widens the valve's area gradient w to match. A larger D_m also stiffens
the actuator (its hydraulic natural frequency grows with D_m), which can leave a controller
sampled at 1 kHz too slow for it: run the motion, or check the sampled-loop margin
(docs/model.md 8), after sizing.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import tomllib

import numpy as np

from .actuator import ACTUATOR_SYMBOLS, DEFAULT_ACTUATOR, Actuators
from .arm import GRAVITY


def _per_joint(symbol: str, value, names: tuple[str, ...], where: str) -> np.ndarray:
    n = len(names)
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise ValueError(f"{where}: {symbol} names unknown joint(s) {unknown}; the arm's joints: {list(names)}")
        out = np.full(n, float(DEFAULT_ACTUATOR[symbol]))
        for k, name in enumerate(names):
            if name in value:
                out[k] = _number(value[name], f"{where}: {symbol}.{name}")
        return out
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ValueError(f"{where}: {symbol} lists {len(value)} values; the arm has {n} joints")
        return np.array([_number(v, f"{where}: {symbol}[{i}]") for i, v in enumerate(value)])
    return np.full(n, _number(value, f"{where}: {symbol}", "a number, a list or a table by joint name"))


def _number(value, where: str, what: str = "a number") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where} must be {what}, got {value!r}")
    return float(value)


def read_symbols(path, joint_names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The (N,) value of each symbol an actuator file sets (see the module's docstring).

    Arguments:
        path: a .toml or .json file.
        joint_names: the arm's joint names (`Arm.names`).

    Returns:
        {symbol: (N,) array} for the symbols the file sets.

    Raises:
        ValueError: a file that cannot be read, an unknown symbol or joint name, or a list
            of the wrong length.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"actuators: no file at {str(path)!r}")
    try:
        doc = tomllib.loads(path.read_text()) if path.suffix != ".json" else json.loads(path.read_text())
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'TOML'} ({e})") from e
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a table of actuator symbols, got {type(doc).__name__}")
    unknown = sorted(set(doc) - set(ACTUATOR_SYMBOLS))
    if unknown:
        raise ValueError(f"{path}: unknown actuator symbol(s) {unknown}; allowed: {list(ACTUATOR_SYMBOLS)}")
    return {k: _per_joint(k, v, tuple(joint_names), str(path)) for k, v in doc.items()}


@dataclasses.dataclass(frozen=True)
class Sizing:
    """What `size_for` chose, per joint ((N,) arrays).

    Attributes:
        actuators: the sized `Actuators`.
        joint_names: the joints.
        shaft_torque: the peak torque the motion needs at the motor shaft, N m.
        Dm: the chosen motor displacement, m^3/rad.
        w: the valve area gradient, m (widened where the flow needed it).
        margin: the fraction of D_m P_s the peak torque may take.
    """

    actuators: Actuators
    joint_names: tuple[str, ...]
    shaft_torque: np.ndarray
    Dm: np.ndarray
    w: np.ndarray
    margin: float

    def summary(self) -> str:
        """One line per joint: the peak torque at the joint, the chosen D_m, w and capacity."""
        a = self.actuators
        cap = np.asarray(a.Dm * a.Ps / a.n_g)
        lines = [f"sized for a peak torque within {self.margin:.0%} of D_m P_s / n_g:"]
        for i, name in enumerate(self.joint_names):
            lines.append(f"  {name}: needs {self.shaft_torque[i] / float(a.n_g[i]):,.1f} N m at the joint; "
                         f"D_m = {self.Dm[i]:.3g} m^3/rad (gives {cap[i]:,.1f} N m), w = {self.w[i]:.3g} m")  # fmt: skip
        return "\n".join(lines)


def size_for(arm, reference, payload: float = 0.0, margin: float = 0.6, t_final: float | None = None,
             u_max: float = 10.0, g: float = GRAVITY, shrink: bool = False, **symbols) -> Sizing:  # fmt: skip
    """Choose D_m (and, where the flow needs it, w) per joint for a motion; see the module.

    Arguments:
        arm: the `Arm`.
        reference: the motion it must follow.
        payload: the payload to size for, kg (replaces the arm's).
        margin: the share of D_m P_s the peak shaft torque may take, in (0, 1].
        t_final: the horizon, s (default: the reference's end).
        u_max: the valve input limit, V.
        g: gravity, m/s^2.
        shrink: also make D_m smaller where the motion needs less than the default's
            capacity (a smaller motor is also a softer one: its hydraulic natural frequency
            falls with D_m); default: only enlarge.
        **symbols: other actuator symbols (scalars or (N,) arrays), as for `Actuators.uniform`;
            Dm and w given here are starting points that the sizing replaces.

    Returns:
        A `Sizing` (its `actuators`, and `summary()` saying what it chose).

    Raises:
        ValueError: a margin outside (0, 1], a negative payload.
    """
    import jax.numpy as jnp

    from .capacity import along, capacity
    from .plant import Plant

    if not (isinstance(margin, (int, float)) and 0 < margin <= 1):
        raise ValueError(f"margin must be in (0, 1], got {margin!r}")
    if not payload >= 0:
        raise ValueError(f"payload must be >= 0 kg, got {payload}")
    arm = dataclasses.replace(arm, payload=payload)
    t_final = float(reference.end_time) if t_final is None else float(t_final)
    gravity = np.array([0.0, 0.0, -float(g)])
    plant = Plant(arm=arm, actuators=Actuators.uniform(arm.n_joints, **symbols), gravity=gravity, u_max=u_max)
    a = plant.actuators
    torque = capacity(plant, reference, t_final).needed_pressure * np.asarray(a.Dm)  # independent of D_m
    dm = np.maximum(torque, 1e-12) / (margin * np.asarray(a.Ps))
    dm = dm if shrink else np.maximum(dm, np.asarray(a.Dm))
    # the flow D_m thm' at the motion's peak speed, against the valve's at margin x U_max
    speed = np.abs(np.asarray(along(reference, jnp.linspace(0.0, t_final, 401))[1])).max(axis=0)
    speed = speed / np.asarray(a.n_g)
    drop = np.sqrt(np.asarray(a.Ps) * (1 - margin) / np.asarray(a.rho))  # the pressure left to drive the flow
    w_needed = dm * speed / (np.asarray(a.Cd) * np.asarray(a.Kv) * margin * u_max * drop)
    w = np.maximum(np.asarray(a.w), w_needed)
    sized = dataclasses.replace(a, Dm=dm, w=w)
    return Sizing(sized, arm.names, torque, dm, w, float(margin))
