"""The integrated hydraulic manipulator: docs/model.md section 3, eq. (16).

State X (3N,) joint by joint: [thm_1, thm_1', thm_1'', thm_2, ...] (motor
rad, rad/s, rad/s^2); q = n_g thm. The motor jerks j = thm''' solve

    J_tot j = diag(Jm) (A_r X + b * U + f * T + nu) - Ng h,
    J_tot = diag(Jm) + Ng M(q) Ng,

through a Cholesky factor of J_tot. Every nonlinearity, the coupling and the
payload enter only through the input rows (the matching condition), split as
j = f_r(X) + B_r(X, U) U (`drift_and_input_matrix`).

A plant is any `AbstractPlant`: the hydraulic arm `Plant`, or a `LinearPlant`
(Xdot = A X + B U), which the rollout accepts alike.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _checks
from . import arm as arm_lib
from .actuator import ACTUATOR_SYMBOLS, Actuators
from .arm import GRAVITY, Arm, anthropomorphic_arm
from .friction import Friction
from .sensors import Sensors
from .utils import as_float, is_host_value
from .valve import AbstractValve, IdealValve


def spd_solve(a: Float[Array, "n n"], b: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    """Solve a x = b for a symmetric positive definite `a` by Cholesky.

    For n <= 6 the factorisation and both triangular solves are unrolled into
    scalar operations, which under vmap are elementwise work on the batch, faster
    than a library solve per sample; larger systems use `jax.scipy.linalg.cho_solve`.

    Arguments:
        a: (n, n) symmetric positive definite matrix.
        b: (n, ...) right-hand side.

    Returns:
        x, shaped like b.
    """
    n = a.shape[-1]
    if n > 6:
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b)
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        s = a[j, j] - sum((low[j][k] ** 2 for k in range(j)), 0.0)
        low[j][j] = jnp.sqrt(s)
        for i in range(j + 1, n):
            s = a[i, j] - sum((low[i][k] * low[j][k] for k in range(j)), 0.0)
            low[i][j] = s / low[j][j]
    y = []
    for i in range(n):
        y.append((b[i] - sum((low[i][k] * y[k] for k in range(i)), 0.0)) / low[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i] - sum((low[k][i] * x[k] for k in range(i + 1, n)), 0.0)
        x[i] = s / low[i][i]
    return jnp.stack(x)


def saturate(u, u_max):
    """The valve input limit |U| <= U_max; U_max = inf switches it off.

    Arguments:
        u: commanded inputs, V.
        u_max: the limit, V.

    Returns:
        The applied inputs, V.
    """
    return jnp.clip(u, -u_max, u_max)


class AbstractPlant(eqx.Module):
    """What the rollout needs of a plant: the base class of every plant.

    The state is (3N,) (three per joint), the input (N,) valve commands in V. A subclass
    implements `n_joints`, `rhs`, `joint_angles`, `load_pressure`, `supply_pressure` and
    `input_limit`; the rollout runs it on the reference path (`Plant.rhs` on arrays).
    """

    @property
    @abc.abstractmethod
    def n_joints(self) -> int:
        """N, the number of joints."""

    @abc.abstractmethod
    def rhs(self, x: Float[Array, " 3n"], u: Float[Array, " n"]) -> Float[Array, " 3n"]:
        """The state's rate for the commanded input (the valve limit applied inside).

        Arguments:
            x: (3N,) state.
            u: (N,) commanded valve inputs, V.

        Returns:
            (3N,) Xdot.
        """

    @abc.abstractmethod
    def joint_angles(self, x) -> Float[Array, " n"]:
        """The joint angles q of a state.

        Arguments:
            x: (3N,) state.

        Returns:
            (N,) rad.
        """

    @abc.abstractmethod
    def load_pressure(self, x) -> Float[Array, " n"]:
        """The load pressures P_L of a state.

        Arguments:
            x: (3N,) state.

        Returns:
            (N,) Pa.
        """

    @property
    @abc.abstractmethod
    def supply_pressure(self) -> Float[Array, " n"]:
        """Ps (Pa) per joint; |P_L| beyond it is reported by the rollout."""

    @property
    @abc.abstractmethod
    def input_limit(self) -> Float[Array, ""]:
        """U_max (V); inf when the limit is switched off."""

    @property
    def valve(self) -> AbstractValve:
        """The valve model whose spool the rollout integrates with the plant (`jaxhydro.valve`);
        `IdealValve()` unless the plant has one of its own."""
        return IdealValve()

    @property
    def sensors(self) -> Sensors | None:
        """The rig's encoders and pressure transducers (`jaxhydro.Sensors`), or None: the
        controller's estimator sees the true values."""
        return None

    def opening_rhs(self, x: Float[Array, " 3n"], u_v: Float[Array, " n"]) -> Float[Array, " 3n"]:
        """The state's rate at the valve opening u_v (V of command; no limit applied: the
        spool's own states bound it). The rollout calls it where the valve has dynamics.

        Arguments:
            x: (3N,) state.
            u_v: (N,) spool openings, V.

        Returns:
            (3N,) Xdot.
        """
        return self.rhs(x, u_v)


class Plant(AbstractPlant):
    """The integrated electrohydraulic manipulator (16): an arm on one actuator per joint.

    The state X (3N,) stacks [thm_i, thm_i', thm_i''] per joint (motor rad, rad/s,
    rad/s^2), q = n_g thm. `jaxhydro.default_plant` builds the default one; the
    attributes are the constructor's keyword arguments.

    Attributes:
        arm: the linkage and its payload (`Arm`).
        actuators: one per joint (`Actuators` of N entries).
        gravity: (3,) world gravity vector, m/s^2.
        u_max: valve input limit, V, in (0, inf] (inf switches it off).
        sensors: the encoders and pressure transducers the controller's estimator reads
            (`jaxhydro.Sensors`), or None (the default: the true values).

    Raises:
        ValueError: actuators that do not match the arm's joints, a non-finite gravity, or
            u_max <= 0.
    """

    arm: Arm
    actuators: Actuators
    gravity: Float[Array, " 3"] = eqx.field(converter=as_float)
    u_max: Float[Array, ""] = eqx.field(converter=as_float)
    sensors: Sensors | None = None

    def __check_init__(self):
        n = self.arm.n_joints
        if self.actuators.Jm.shape != (n,):
            raise ValueError(
                f"actuators must have one entry per joint, shape ({n},), got {self.actuators.Jm.shape}"
            )
        _checks.check_shape("gravity", self.gravity, (3,))
        _checks.check_finite("gravity", self.gravity)
        if _checks.is_concrete(self.u_max):
            _checks.check_shape("u_max", self.u_max, ())
            if not float(self.u_max) > 0:  # inf is allowed: no limit
                raise ValueError(f"u_max must be in (0, inf] V, got {self.u_max}")
        if self.sensors is not None:
            if not isinstance(self.sensors, Sensors):
                raise TypeError(f"sensors must be a jaxhydro.Sensors or None, got {self.sensors!r}")
            for name in ("angle_resolution", "angle_noise", "pressure_noise"):
                if np.shape(getattr(self.sensors, name)) not in ((), (n,)):
                    raise ValueError(f"sensors.{name} must be a scalar or have shape ({n},)")

    @property
    def n_joints(self) -> int:
        """N, the number of joints."""
        return self.arm.n_joints

    @property
    def n_g(self):
        """(N,) inverse gear ratios, q = n_g thm."""
        return self.actuators.n_g

    @property
    def supply_pressure(self):
        """(N,) Ps, Pa."""
        return self.actuators.Ps

    @property
    def input_limit(self):
        """U_max, V."""
        return self.u_max

    @property
    def valve(self):
        """The actuators' valve model (`Actuators.valve`)."""
        return self.actuators.valve

    def with_payload(self, payload) -> Plant:
        """The same plant with another payload at the tool.

        Arguments:
            payload: kg, >= 0 (may be traced, e.g. under `jax.vmap`).

        Returns:
            A new `Plant`.
        """
        _checks.check_nonnegative("payload", payload, "kg")
        return eqx.tree_at(
            lambda p: p.arm.payload, self, jnp.asarray(payload, dtype=self.arm.payload.dtype)
        )

    def split(self, x):
        """The motor angles, speeds and accelerations of a state.

        Arguments:
            x: (3N,) state.

        Returns:
            thm (N,) rad, thm' (N,) rad/s and thm'' (N,) rad/s^2.
        """
        _checks.check_shape("x", x, (3 * self.n_joints,))
        xs = x.reshape(self.n_joints, 3)
        return xs[:, 0], xs[:, 1], xs[:, 2]

    def joint_angles(self, x):
        """q = n_g thm, rad (as `AbstractPlant.joint_angles`)."""
        return self.n_g * self.split(x)[0]

    def _input_row_terms(self, x):
        """(J_tot, drift numerator, P_L) of docs/model.md 3 at state x."""
        act = self.actuators
        thm, thm_d, thm_dd = self.split(x)
        ng = act.n_g
        torque, h, m = arm_lib.torque_and_rate_terms(
            self.arm, ng * thm, ng * thm_d, ng * thm_dd, self.gravity
        )
        j_tot = jnp.diag(act.Jm) + ng[:, None] * m * ng[None, :]
        linear = jnp.sum(act.a * jnp.stack([thm, thm_d, thm_dd], axis=-1), axis=-1)
        drift = act.Jm * (linear + act.f * torque + act.nu(thm, thm_d)) - ng * h
        if act.friction is not None:
            drift = drift + act.friction_rate_terms(thm_d, thm_dd)
        p_load = act.load_pressure(thm, thm_d, thm_dd, torque)
        return j_tot, drift, p_load

    def motor_jerk(self, x, u) -> Float[Array, " n"]:
        """The motor jerks thm''' of (16).

        Arguments:
            x: (3N,) state.
            u: (N,) valve inputs (the spool's opening), V, applied as they are.

        Returns:
            (N,) rad/s^3.
        """
        j_tot, drift, p_load = self._input_row_terms(x)
        return spd_solve(j_tot, drift + self.actuators.Jm * self.actuators.input_gain(p_load, u) * u)

    def rhs(self, x, u):
        """Xdot of (16) with the spool at the command, the valve limit applied (as `AbstractPlant.rhs`):
        the motor speeds, accelerations and jerks per joint."""
        return self.opening_rhs(x, saturate(u, self.u_max))

    def opening_rhs(self, x, u_v):
        """Xdot of (16) at the spool opening u_v, no limit applied (as `AbstractPlant.opening_rhs`)."""
        _checks.check_shape("u", u_v, (self.n_joints,))
        _, thm_d, thm_dd = self.split(x)
        jerk = self.motor_jerk(x, u_v)
        return jnp.stack([thm_d, thm_dd, jerk], axis=-1).reshape(-1)

    def drift_and_input_matrix(self, x, u):
        """The drift and the input matrix of the motor jerks: thm''' = f_r(X) + B_r(X, U, xi) sat(U).

        B_r depends on U only through sgn(U) (and on P_L), docs/model.md 3.

        Arguments:
            x: (3N,) state.
            u: (N,) valve inputs, V (only their signs matter).

        Returns:
            f_r (N,) rad/s^3 and B_r (N, N) rad/(s^3 V).
        """
        j_tot, drift, p_load = self._input_row_terms(x)
        b = self.actuators.input_gain(p_load, saturate(u, self.u_max))
        return spd_solve(j_tot, drift), spd_solve(j_tot, jnp.diag(self.actuators.Jm * b))

    def load_pressure(self, x):
        """P_L from the motor state and the arm's inverse dynamics, Pa (as `AbstractPlant.load_pressure`)."""
        thm, thm_d, thm_dd = self.split(x)
        ng = self.n_g
        torque = arm_lib.inverse_dynamics(
            self.arm, ng * thm, ng * thm_d, ng * thm_dd, self.gravity
        )
        return self.actuators.load_pressure(thm, thm_d, thm_dd, torque)

    # --- the physical form (states thm, thm', P_L), docs/model.md 2 -------------------
    def physical_rhs(self, y, u):
        """The rate of y = [thm_i, thm_i', P_L,i] per joint: the actuators in their physical
        form coupled to the arm, a second way to the same motion as (16).

        Arguments:
            y: (3N,) physical state (motor angle rad, speed rad/s, load pressure Pa per joint).
            u: (N,) commanded valve inputs, V.

        Returns:
            (3N,) dy/dt.
        """
        act, ng = self.actuators, self.n_g
        ys = y.reshape(self.n_joints, 3)
        thm, thm_d, p_load = ys[:, 0], ys[:, 1], ys[:, 2]
        q, qd = ng * thm, ng * thm_d
        m = arm_lib.mass_matrix(self.arm, q)
        bias = arm_lib.coriolis(self.arm, q, qd) + arm_lib.gravity_torque(self.arm, q, self.gravity)
        j_tot = jnp.diag(act.Jm) + ng[:, None] * m * ng[None, :]
        # Jm thm'' + n_g (M n_g thm'' + bias) = Dm P_L - Bm thm' - G thm - G Gn thm^3
        rest = act.shaft_torque(thm, thm_d, jnp.zeros_like(thm), jnp.zeros_like(thm))
        thm_dd = spd_solve(j_tot, act.Dm * p_load - rest - ng * bias)
        p_dot = act.pressure_rate(p_load, thm_d, saturate(u, self.u_max))
        return jnp.stack([thm_d, thm_dd, p_dot], axis=-1).reshape(-1)


class LinearPlant(AbstractPlant):
    """A linear plant Xdot = A X + B sat(U): e.g. the nominal model itself (docs/model.md 4).

    It has no hydraulics: its load pressure is 0 and its supply unbounded. The rollout
    runs it on the reference path.

    Attributes:
        A: (3N, 3N) state matrix.
        B: (3N, N) input matrix, per V.
        n_g: (N,) inverse gear ratios, q = n_g thm.
        u_max: valve input limit, V (default inf: none).
    """

    A: Float[Array, "m m"] = eqx.field(converter=as_float)
    B: Float[Array, "m n"] = eqx.field(converter=as_float)
    n_g: Float[Array, " n"] = eqx.field(converter=as_float)
    u_max: Float[Array, ""] = eqx.field(converter=as_float, default=jnp.inf)

    def __check_init__(self):
        n = self.B.shape[-1]
        _checks.check_shape("A", self.A, (3 * n, 3 * n))
        _checks.check_shape("B", self.B, (3 * n, n))
        _checks.check_shape("n_g", self.n_g, (n,))

    @property
    def n_joints(self) -> int:
        return self.B.shape[-1]

    def rhs(self, x, u):
        """A x + B sat(u) (as `AbstractPlant.rhs`)."""
        return self.A @ x + self.B @ saturate(u, self.u_max)

    def joint_angles(self, x):
        """q = n_g thm, rad (as `AbstractPlant.joint_angles`)."""
        return self.n_g * x.reshape(self.n_joints, 3)[:, 0]

    def load_pressure(self, x):
        """Zero: a linear plant has no hydraulics (as `AbstractPlant.load_pressure`)."""
        return jnp.zeros(self.n_joints, dtype=x.dtype)

    @property
    def supply_pressure(self):
        return jnp.full(self.n_joints, jnp.inf)

    @property
    def input_limit(self):
        return self.u_max


ARM_SYMBOLS = ("d1", "Izz1", "m2", "l2", "lc2", "m3", "l3", "lc3")


def default_plant(payload=0.0, *, valve: AbstractValve | None = None, friction: Friction | None = None,
                  sensors: Sensors | None = None, **overrides) -> Plant:  # fmt: skip
    """The default 3-DOF hydraulic arm of docs/model.md 1-2.

    Example: ``default_plant(payload=10.0, beta_e=0.8e9, m2=14.0)``, or with a real valve
    ``default_plant(10.0, valve=jaxhydro.SecondOrderValve(2 * jnp.pi * 80, 0.7))``.

    Arguments:
        payload: point mass at the tool, kg (>= 0).
        valve: the actuators' valve model (default `IdealValve()`, the paper's).
        friction: the motor shafts' `Friction` (default None: none).
        sensors: the rig's `Sensors` (default None: the controller's estimator sees the truth).
        **overrides: any docs/model.md symbol by name: the arm's (d1, Izz1, m2, l2, lc2,
            m3, l3, lc3; m, kg, kg m^2), the actuators' (beta_e, Vt, Dm, Jm, Bm, Kt, G, Gn,
            n_g, Cd, w, rho, Ps, Kv; a scalar applies to every joint, a (3,) array gives
            one value per joint), `U_max` (V; inf switches the limit off) and `g`
            (m/s^2, along -z).

    Returns:
        The `Plant`. Parameters given as Python numbers stay NumPy arrays, concrete
        inside `jax.jit`.

    Raises:
        TypeError: an unknown symbol.
        ValueError: a value outside its physical range.
    """
    allowed = set(ARM_SYMBOLS) | set(ACTUATOR_SYMBOLS) | {"U_max", "u_max", "g"}
    unknown = set(overrides) - allowed
    if unknown:
        raise TypeError(f"unknown parameter(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    _checks.check_nonnegative("payload", payload, "kg")
    arm_kw = {k: overrides[k] for k in ARM_SYMBOLS if k in overrides}
    act_kw = {k: overrides[k] for k in ACTUATOR_SYMBOLS if k in overrides}
    u_max = overrides.get("U_max", overrides.get("u_max", 10.0))
    g = overrides.get("g", GRAVITY)
    _checks.check_nonnegative("g", g, "m/s^2")
    arm = anthropomorphic_arm(payload=payload, **arm_kw)
    return Plant(
        arm=arm,
        actuators=Actuators.uniform(arm.n_joints, valve=valve, friction=friction, **act_kw),
        gravity=(np if is_host_value(g) else jnp).stack([0.0, 0.0, -as_float(g)]),
        u_max=u_max,
        sensors=sensors,
    )


# --- plain-array functional API (jit-, vmap- and grad-able as is) --------------
def mass_matrix(plant: Plant, q) -> Float[Array, "n n"]:
    """The arm's mass matrix M(q, xi) (docs/model.md 1), payload included.

    Arguments:
        plant: a `Plant`.
        q: (N,) joint angles, rad.

    Returns:
        (N, N) kg m^2.
    """
    _checks.check_shape("q", q, (plant.n_joints,))
    return arm_lib.mass_matrix(plant.arm, q)


def gravity(plant: Plant, q) -> Float[Array, " n"]:
    """The gravity torques g(q, xi) (docs/model.md 1).

    Arguments:
        plant: a `Plant`.
        q: (N,) joint angles, rad.

    Returns:
        (N,) N m.
    """
    _checks.check_shape("q", q, (plant.n_joints,))
    return arm_lib.gravity_torque(plant.arm, q, plant.gravity)


def inverse_dynamics(plant: Plant, q, qd, qdd) -> Float[Array, " n"]:
    """The joint torques T = M q'' + D + g of (1).

    Arguments:
        plant: a `Plant`.
        q: (N,) joint angles, rad.
        qd: (N,) joint speeds, rad/s.
        qdd: (N,) joint accelerations, rad/s^2.

    Returns:
        (N,) N m.
    """
    for name, v in (("q", q), ("qd", qd), ("qdd", qdd)):
        _checks.check_shape(name, v, (plant.n_joints,))
    return arm_lib.inverse_dynamics(plant.arm, q, qd, qdd, plant.gravity)


def plant_rhs(plant: AbstractPlant, x, u) -> Float[Array, " 3n"]:
    """The plant's state rate Xdot = f(X, U) of (16).

    Arguments:
        plant: any `AbstractPlant`.
        x: (3N,) state.
        u: (N,) commanded valve inputs, V (the valve limit applies).

    Returns:
        (3N,) Xdot.
    """
    _checks.check_shape("x", x, (3 * plant.n_joints,))
    _checks.check_shape("u", u, (plant.n_joints,))
    return plant.rhs(x, u)


def load_pressure(plant: AbstractPlant, x) -> Float[Array, " n"]:
    """The load pressures P_L recovered from the state (docs/model.md 2).

    Arguments:
        plant: any `AbstractPlant`.
        x: (3N,) state.

    Returns:
        (N,) Pa.
    """
    _checks.check_shape("x", x, (3 * plant.n_joints,))
    return plant.load_pressure(x)
