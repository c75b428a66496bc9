"""Electrohydraulic servo actuators, one per joint: docs/model.md section 2, eqs. (4)-(12).

A servo valve drives a rotary hydraulic motor that drives joint i through a
gear, q_i = n_g,i thm_i. Every symbol is an (N,) array, one entry per joint,
so actuators may differ between joints and every entry is a traceable leaf.

Physical form (states thm, thm', P_L)::

    Jm thm'' + Bm thm' + G thm + G Gn thm^3 + n_g T = Dm P_L
    (Vt / 4 beta_e) P_L' = Kq(P_L, Xv) Xv - Kt P_L - Dm thm'
    Kq = Cd w sqrt(max(Ps - P_L sgn(Xv), 0) / rho),   Xv = Kv U

Third-order form (4): thm''' = a1 thm + a2 thm' + a3 thm'' + b U + f T + w Tdot + nu.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _checks
from .friction import Friction
from .utils import as_float
from .valve import AbstractValve, IdealValve

# name: (unit, lower bound, lower bound open?, upper bound)
ACTUATOR_SYMBOLS = {
    "beta_e": ("Pa", 0.0, True, None),
    "Vt": ("m^3", 0.0, True, None),
    "Dm": ("m^3/rad", 0.0, True, None),
    "Jm": ("kg m^2", 0.0, True, None),
    "Bm": ("N m s/rad", 0.0, False, None),
    "Kt": ("m^3/(s Pa)", 0.0, False, None),
    "G": ("N m/rad", 0.0, False, None),
    "Gn": ("rad^-2", 0.0, False, None),
    "n_g": ("(inverse gear ratio)", 0.0, True, 1.0),
    "Cd": ("", 0.0, True, None),
    "w": ("m", 0.0, True, None),
    "rho": ("kg/m^3", 0.0, True, None),
    "Ps": ("Pa", 0.0, True, None),
    "Kv": ("m/V", 0.0, True, None),
}

DEFAULT_ACTUATOR = dict(  # docs/model.md section 2, the same on every joint
    beta_e=1.0e9, Vt=5.0e-5, Dm=2.5e-6, Jm=2.0e-3, Bm=5.0e-3, Kt=1.0e-12,
    G=0.05, Gn=0.01, n_g=0.1, Cd=0.61, w=4.0e-3, rho=850.0, Ps=14e6, Kv=5.0e-5,
)  # fmt: skip


class Actuators(eqx.Module):
    """Valve + rotary motor + gear for each of N joints (docs/model.md 2).

    Every field is an (N,) array, one entry per joint, so the actuators may differ
    between joints. `Actuators.uniform` builds them from scalars and the defaults; the
    attributes are the constructor's keyword arguments.

    Attributes:
        beta_e: effective bulk modulus, Pa (> 0).
        Vt: total compressed volume, m^3 (> 0).
        Dm: motor displacement, m^3/rad (> 0).
        Jm: motor inertia, kg m^2 (> 0).
        Bm: motor viscous damping, N m s/rad (>= 0).
        Kt: total leakage coefficient, m^3/(s Pa) (>= 0).
        G: torsional spring, N m/rad (>= 0).
        Gn: the spring's cubic stiffening, rad^-2 (>= 0).
        n_g: inverse gear ratio, q = n_g thm, in (0, 1].
        Cd: valve discharge coefficient (> 0).
        w: valve area gradient, m (> 0).
        rho: oil density, kg/m^3 (> 0).
        Ps: supply pressure, Pa (> 0; return at 0).
        Kv: spool displacement per volt, m/V (> 0).
        valve: the spool's dynamics (`jaxhydro.valve`): `IdealValve()` (the default, the
            paper's static valve), `FirstOrderValve(omega_v)` or `SecondOrderValve(omega_v,
            zeta_v)`; the flow law takes its opening where the paper has U.
        friction: a `Friction` torque on the motor shafts, or None (the default: none).

    Raises:
        ValueError: a shape other than the others', or a value outside its range
            (checked on concrete values).
    """

    beta_e: Float[Array, " n"] = eqx.field(converter=as_float)
    Vt: Float[Array, " n"] = eqx.field(converter=as_float)
    Dm: Float[Array, " n"] = eqx.field(converter=as_float)
    Jm: Float[Array, " n"] = eqx.field(converter=as_float)
    Bm: Float[Array, " n"] = eqx.field(converter=as_float)
    Kt: Float[Array, " n"] = eqx.field(converter=as_float)
    G: Float[Array, " n"] = eqx.field(converter=as_float)
    Gn: Float[Array, " n"] = eqx.field(converter=as_float)
    n_g: Float[Array, " n"] = eqx.field(converter=as_float)
    Cd: Float[Array, " n"] = eqx.field(converter=as_float)
    w: Float[Array, " n"] = eqx.field(converter=as_float)
    rho: Float[Array, " n"] = eqx.field(converter=as_float)
    Ps: Float[Array, " n"] = eqx.field(converter=as_float)
    Kv: Float[Array, " n"] = eqx.field(converter=as_float)
    valve: AbstractValve = eqx.field(default_factory=IdealValve)
    friction: Friction | None = None

    def __check_init__(self):
        shape = self.Jm.shape
        for name, (unit, lo, lo_open, hi) in ACTUATOR_SYMBOLS.items():
            value = getattr(self, name)
            _checks.check_shape(name, value, shape)
            _checks.check_range(name, value, lo=lo, lo_open=lo_open, hi=hi, unit=unit)
        if not isinstance(self.valve, AbstractValve):
            raise TypeError(f"valve must be a jaxhydro valve model (e.g. jaxhydro.FirstOrderValve), got {self.valve!r}")
        if self.friction is not None and not isinstance(self.friction, Friction):
            raise TypeError(f"friction must be a jaxhydro.Friction or None, got {self.friction!r}")
        if len(shape) == 1:
            self.valve.check_joints(shape[0])

    @classmethod
    def uniform(cls, n_joints: int, valve: AbstractValve | None = None, friction: Friction | None = None,
                **symbols) -> Actuators:  # fmt: skip
        """N actuators from a few symbols, the others at docs/model.md's defaults.

        Arguments:
            n_joints: N.
            valve: the valve model (default `IdealValve()`).
            friction: the shaft friction (default None: none).
            **symbols: any field by name (`beta_e=0.8e9`, `Ps=21e6`, ...), each a scalar
                (every joint) or an (N,) array (one value per joint).

        Returns:
            The `Actuators`.

        Raises:
            TypeError: an unknown symbol.
            ValueError: an array of the wrong shape, or a value outside its range.
        """
        unknown = set(symbols) - set(ACTUATOR_SYMBOLS)
        if unknown:
            raise TypeError(
                f"unknown actuator symbol(s) {sorted(unknown)}; allowed: {list(ACTUATOR_SYMBOLS)}"
            )
        values = {}
        for name in ACTUATOR_SYMBOLS:
            v = jnp.asarray(symbols.get(name, DEFAULT_ACTUATOR[name]), dtype=float)
            if v.ndim > 1 or (v.ndim == 1 and v.shape[0] != n_joints):
                raise ValueError(
                    f"{name} must be a scalar or have shape ({n_joints},), got {v.shape}"
                )
            values[name] = jnp.broadcast_to(v, (n_joints,))
        return cls(**values, valve=IdealValve() if valve is None else valve, friction=friction)

    @classmethod
    def from_file(cls, path, joint_names, valve: AbstractValve | None = None, friction: Friction | None = None,
                  **symbols) -> Actuators:  # fmt: skip
        """Actuators from a TOML or JSON file of docs/model.md symbols (`jaxhydro.sizing`): a
        scalar applies to every joint, a table by joint name (or a list) gives per-joint
        values, the rest keep their defaults.

        Arguments:
            path: the .toml or .json file.
            joint_names: the arm's joint names (`arm.names`), which tables refer to.
            valve: the valve model (default `IdealValve()`).
            friction: the shaft friction (default None).
            **symbols: values that take precedence over the file's.

        Returns:
            The `Actuators` of len(joint_names) joints.

        Raises:
            ValueError: an unknown symbol or joint name, a list of the wrong length, a
                value outside its range, or a file that is not valid TOML/JSON.
        """
        from .sizing import read_symbols

        values = {**read_symbols(path, tuple(joint_names)), **symbols}
        return cls.uniform(len(joint_names), valve=valve, friction=friction, **values)

    @classmethod
    def sized_for(cls, arm, reference, payload: float = 0.0, margin: float = 0.6, **kwargs) -> Actuators:
        """Actuators whose motors can drive `arm` along `reference` with `payload`: each
        joint's displacement D_m chosen so that the peak torque the motion needs stays
        within `margin` of D_m P_s (and the valve's area gradient w widened where the flow
        at the peak speed needs it). `jaxhydro.sizing.size_for(...).summary()` says what it
        chose.

        Arguments:
            arm: the `Arm`.
            reference: the motion.
            payload: the payload to size for, kg.
            margin: the share of D_m P_s the peak torque may take, in (0, 1].
            **kwargs: `t_final`, `u_max`, `g` and other actuator symbols, as for
                `jaxhydro.sizing.size_for`.

        Returns:
            The sized `Actuators`.
        """
        from .sizing import size_for

        return size_for(arm, reference, payload, margin, **kwargs).actuators

    # --- coefficients of the third-order form (4)-(10), docs/model.md 2 -------------
    @property
    def hydraulic_stiffness(self):
        """4 beta_e / Vt per joint, Pa/m^3."""
        return 4 * self.beta_e / self.Vt

    @property
    def a(self) -> Float[Array, "n 3"]:
        """(a1, a2, a3) per joint, the input row of A_i in (6); 1/s^3, 1/s^2, 1/s."""
        k = self.hydraulic_stiffness
        a1 = -k * self.Kt * self.G / self.Jm
        a2 = -(k * self.Kt * self.Bm / self.Jm + self.G / self.Jm + k * self.Dm**2 / self.Jm)
        a3 = -(k * self.Kt + self.Bm / self.Jm)
        return jnp.stack([a1, a2, a3], axis=-1)

    @property
    def f(self) -> Float[Array, " n"]:
        """Gain of the link torque T in (4), 1/(kg m^2 s)."""
        return -self.hydraulic_stiffness * self.Kt * self.n_g / self.Jm

    @property
    def w_tdot(self) -> Float[Array, " n"]:
        """Gain w of Tdot in (4), 1/(kg m^2)."""
        return -self.n_g / self.Jm

    def nu(self, thm, thm_d) -> Float[Array, " n"]:
        """The spring nonlinearity nu of (4).

        Arguments:
            thm: (N,) motor angles, rad.
            thm_d: (N,) motor speeds, rad/s.

        Returns:
            (N,) rad/s^3.
        """
        k = self.hydraulic_stiffness
        return -(self.G * self.Gn / self.Jm) * (k * self.Kt * thm**3 + 3 * thm**2 * thm_d)

    def flow_gain(self, p_load, u) -> Float[Array, " n"]:
        """The valve's flow gain Kq(P_L, Xv) = Cd w sqrt(max(Ps - P_L sgn(Xv), 0) / rho).

        Guarded: where the pressure drop is <= 0 the flow is zero and the
        gradient finite (the double-`where` trick; no NaN from sqrt at 0).

        Arguments:
            p_load: (N,) load pressures P_L, Pa.
            u: (N,) valve inputs, V (only their signs matter).

        Returns:
            (N,) m^2/s.
        """
        drop = self.Ps - p_load * jnp.sign(u)
        open_ = drop > 0
        root = jnp.sqrt(jnp.where(open_, drop, 1.0) / self.rho)
        return self.Cd * self.w * jnp.where(open_, root, 0.0)

    @property
    def flow_gain_nominal(self) -> Float[Array, " n"]:
        """Kq0 = Cd w sqrt(Ps / rho) at P_L = 0, m^2/s (docs/model.md 4)."""
        return self.Cd * self.w * jnp.sqrt(self.Ps / self.rho)

    def input_gain(self, p_load, u) -> Float[Array, " n"]:
        """The input gain b = 4 beta_e Dm Kq Kv / (Vt Jm) of (8).

        Arguments:
            p_load: (N,) load pressures P_L, Pa.
            u: (N,) valve inputs, V (only their signs matter).

        Returns:
            (N,) rad/(s^3 V).
        """
        return self.hydraulic_stiffness * self.Dm * self.flow_gain(p_load, u) * self.Kv / self.Jm

    @property
    def input_gain_nominal(self) -> Float[Array, " n"]:
        """b0: b at P_L = 0, rad/(s^3 V)."""
        return self.hydraulic_stiffness * self.Dm * self.flow_gain_nominal * self.Kv / self.Jm

    def shaft_torque(self, thm, thm_d, thm_dd, torque) -> Float[Array, " n"]:
        """The motor equation's torque Dm P_L = Jm thm'' + Bm thm' + G thm + G Gn thm^3 + n_g T
        (+ F(thm') with friction).

        Arguments:
            thm: (N,) motor angles, rad.
            thm_d: (N,) motor speeds, rad/s.
            thm_dd: (N,) motor accelerations, rad/s^2.
            torque: (N,) link torques T, N m.

        Returns:
            (N,) N m at the motor shaft.
        """
        spring = self.G * thm + self.G * self.Gn * thm**3
        out = self.Jm * thm_dd + self.Bm * thm_d + spring + self.n_g * torque
        return out if self.friction is None else out + self.friction.torque(thm_d)

    def friction_rate_terms(self, thm_d, thm_dd) -> Float[Array, " n"]:
        """What friction adds to Jm thm''' in the third-order form: -(4 beta_e/Vt) Kt F - F' thm''
        (`jaxhydro.friction`); 0 without friction.

        Arguments:
            thm_d: (N,) motor speeds, rad/s.
            thm_dd: (N,) motor accelerations, rad/s^2.

        Returns:
            (N,) N m/s.
        """
        if self.friction is None:
            return jnp.zeros_like(thm_d)
        torque, rate = self.friction.torque_and_rate(thm_d, thm_dd)
        return -self.hydraulic_stiffness * self.Kt * torque - rate

    def load_pressure(self, thm, thm_d, thm_dd, torque) -> Float[Array, " n"]:
        """The load pressure P_L recovered from the motor state and the link torque T.

        Arguments:
            thm: (N,) motor angles, rad.
            thm_d: (N,) motor speeds, rad/s.
            thm_dd: (N,) motor accelerations, rad/s^2.
            torque: (N,) link torques T, N m.

        Returns:
            (N,) Pa.
        """
        return self.shaft_torque(thm, thm_d, thm_dd, torque) / self.Dm

    def pressure_rate(self, p_load, thm_d, u) -> Float[Array, " n"]:
        """The load pressure's rate P_L' = (4 beta_e / Vt)(Kq Kv U - Kt P_L - Dm thm').

        Arguments:
            p_load: (N,) load pressures P_L, Pa.
            thm_d: (N,) motor speeds, rad/s.
            u: (N,) applied valve inputs, V.

        Returns:
            (N,) Pa/s.
        """
        flow = self.flow_gain(p_load, u) * self.Kv * u
        return self.hydraulic_stiffness * (flow - self.Kt * p_load - self.Dm * thm_d)
