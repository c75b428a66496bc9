"""The integrated plant (16) on scalars: the fast right-hand side.

`PlantKernel.build(plant)` folds everything constant out of the hot loop once
per rollout: the arm's geometry (static, `ArmSpec`), its closed form's base
parameters (where it has one, `kernels.symbolic`), the actuator
coefficients of (4)-(10) premultiplied by Jm (per joint scalars), and the
valve law's constant factor. `rhs` then costs one Newton-Euler recursion with
its jvp (T and h of (15)), N folded passes for M, and an unrolled LDL^T solve
of J_tot j = diag(Jm)(A_r X + b U + f T + nu) - Ng h, all on scalars (under
vmap, (B,) arrays). It is held to `jaxhydro.plant.Plant.rhs` by the tests.

State and input are tuples: x = (thm_1, thm_1', thm_1'', thm_2, ...), u = (U_1, ...).
"""

from __future__ import annotations

import dataclasses
import inspect

import jax
import jax.numpy as jnp

from ..utils import where
from . import arm as karm
from . import scalar as s
from . import symbolic


def overridden_dynamics(plant) -> list[str]:
    """The methods and properties of `jaxhydro.Plant`, `Actuators` and `Arm` that the
    plant's (or its parts') subclasses redefine, as "Class.name".

    `PlantKernel` reimplements the base classes' dynamics, so a plant with any of these
    must run where they are called: the reference rollout (`Plant.rhs`).

    Arguments:
        plant: a `jaxhydro.Plant` (or a subclass).

    Returns:
        The redefined names; empty where the kernel computes the plant's own dynamics.
    """
    from ..actuator import Actuators
    from ..arm import Arm
    from ..plant import Plant

    found = []
    for obj, base in ((plant, Plant), (plant.actuators, Actuators), (plant.arm, Arm)):
        cls = type(obj)
        for name in dir(base):  # what the class resolves each of the base's methods to, mixins included
            if name.startswith("__") or not _is_method(base, name):
                continue
            if inspect.getattr_static(cls, name) is not inspect.getattr_static(base, name):
                owner = next(c for c in cls.__mro__ if name in vars(c))
                found.append(f"{owner.__name__}.{name}")
    return found


def kernel_spec(plant) -> karm.ArmSpec | None:
    """The kernel's `ArmSpec` for `plant`, or None where the kernel does not compute its
    dynamics (`kernel_spec_and_reason`).

    Arguments:
        plant: any plant.

    Returns:
        The spec, or None (the caller then takes the array implementation).
    """
    return kernel_spec_and_reason(plant)[0]


def kernel_spec_and_reason(plant) -> tuple[karm.ArmSpec | None, str | None]:
    """The kernel's `ArmSpec` for `plant`, or why the kernel does not compute its dynamics:
    not a `jaxhydro.Plant`, dynamics overridden by a subclass, or an arm the kernel cannot fold.

    Arguments:
        plant: any plant.

    Returns:
        (spec, None), or (None, the reason).
    """
    from ..plant import Plant

    if not isinstance(plant, Plant):
        return None, f"the plant is a {type(plant).__name__}, not a hydraulic jaxhydro.Plant"
    if overridden := overridden_dynamics(plant):
        return None, f"{', '.join(overridden)} overridden (the fast kernel implements jaxhydro.Plant's own dynamics)"
    try:
        return karm.ArmSpec.from_arm(plant.arm, plant.gravity), None
    except karm.UnsupportedArm as exc:
        return None, str(exc)


def _is_method(cls, name) -> bool:
    attr = inspect.getattr_static(cls, name)
    return callable(attr) or isinstance(attr, property | staticmethod | classmethod)


@dataclasses.dataclass(frozen=True)
class JointCoefficients:
    """One actuator's constants (scalars), premultiplied by Jm where they enter (16).

    ja: Jm (a1, a2, a3); jf: Jm f; jnu3, jnu2: Jm nu = jnu3 thm^3 + jnu2 thm^2 thm';
    valve: Jm b / sqrt(Ps - P_L sgn U) = 4 beta_e Dm Cd w Kv / (Vt sqrt(rho));
    pressure: P_L = (Jm thm'' + Bm thm' + G thm + G Gn thm^3 + n_g T) / Dm as
    coefficients (p_dd, p_d, p_1, p_3, p_t).
    """

    jm: object
    ng: object
    ja: tuple
    jf: object
    jnu3: object
    jnu2: object
    valve: object
    ps: object
    pressure: tuple
    friction: object = None  # the joint's `jaxhydro.Friction` of scalars, or None
    kkt: object = None  # 4 beta_e Kt / Vt, which friction's torque enters the jerk row with

    @classmethod
    def all(cls, act) -> tuple:
        """One per joint, from the `Actuators` coefficients of (6)-(10)."""
        k, a, f = act.hydraulic_stiffness, act.a, act.f
        valve = act.Jm * act.input_gain_nominal / jnp.sqrt(act.Ps)  # Jm b per sqrt(pressure drop)
        inv_dm, ggn = 1.0 / act.Dm, act.G * act.Gn
        friction = lambda i: None if act.friction is None else dict(friction=act.friction.joint(i), kkt=k[i] * act.Kt[i])
        return tuple(
            cls(
                jm=act.Jm[i], ng=act.n_g[i], ja=tuple(act.Jm[i] * a[i, j] for j in range(3)), jf=act.Jm[i] * f[i],
                jnu3=-ggn[i] * k[i] * act.Kt[i], jnu2=-3 * ggn[i], valve=valve[i], ps=act.Ps[i],
                pressure=(act.Jm[i] * inv_dm[i], act.Bm[i] * inv_dm[i], act.G[i] * inv_dm[i], ggn[i] * inv_dm[i],
                          act.n_g[i] * inv_dm[i], inv_dm[i]),
                **(friction(i) or {}),
            )  # fmt: skip
            for i in range(act.Jm.shape[0])
        )


@dataclasses.dataclass(frozen=True)
class PlantKernel:
    """The scalars of one `jaxhydro.Plant` for the fast right-hand side."""

    spec: karm.ArmSpec
    arm: karm.ArmScalars
    joints: tuple
    u_max: object
    base: tuple | None  # the closed form's base parameters (`kernels.symbolic`), if it has one

    @classmethod
    def build(cls, plant, spec: karm.ArmSpec | None = None) -> PlantKernel:
        spec = spec or karm.ArmSpec.from_arm(plant.arm, plant.gravity)
        arm = karm.ArmScalars.from_arm(spec, plant.arm, plant.gravity)
        closed_form = symbolic.load(spec)
        return cls(
            spec=spec,
            arm=arm,
            joints=JointCoefficients.all(plant.actuators),
            u_max=plant.u_max,
            base=None if closed_form is None else closed_form.parameters(arm),
        )

    @property
    def n_joints(self):
        return self.spec.n_joints

    def split(self, x):
        """(thm, thm', thm'') per joint from the state tuple (or their rates from Xdot's)."""
        return x[0::3], x[1::3], x[2::3]

    @staticmethod
    def join(thm, thm_d, thm_dd):
        """The state tuple (or Xdot's) from its three components per joint: `split`'s inverse."""
        return tuple(a for joint in zip(thm, thm_d, thm_dd) for a in joint)

    def initial_spools(self, like):
        """The valves' states at the start: none (the static valve; `SpoolKernel` has some)."""
        return ()

    def name_jerks(self, k, name):
        """Xdot's tuple with `name` applied to each motor jerk (what a rematerialised RK4
        step keeps, `rollout.fast`)."""
        rate, accel, jerk = self.split(k)
        return self.join(rate, accel, tuple(name(a) for a in jerk))

    def load_pressure(self, thm, thm_d, thm_dd, torque):
        """P_L per joint (Pa) from the motor state and the link torque (docs/model.md 2; with
        friction, `jaxhydro.friction`)."""
        out = []
        for c, a, ad, add, t in zip(self.joints, thm, thm_d, thm_dd, torque):
            pdd, pd, p1, p3, pt, inv_dm = c.pressure
            p = pdd * add + pd * ad + p1 * a + p3 * a * a * a + pt * t
            out.append(p if c.friction is None else p + inv_dm * c.friction.torque(ad))
        return tuple(out)

    def terms(self, x):
        """What the right-hand side needs of the arm at state x: (T, h, M) of (1)
        and (15) and the load pressure P_L, all independent of the input."""
        thm, thm_d, thm_dd = self.split(x)
        ng = [c.ng for c in self.joints]
        q = tuple(n * a for n, a in zip(ng, thm))
        qd = tuple(n * a for n, a in zip(ng, thm_d))
        qdd = tuple(n * a for n, a in zip(ng, thm_dd))
        if self.base is not None:  # a closed form generated for this geometry (kernels.symbolic)
            torque, h, m = symbolic.load(self.spec).terms(self.base, q, qd, qdd)
        else:
            torque, h, m = karm.torque_terms(self.spec, self.arm, q, qd, qdd)
        # in reverse mode T, h and M each feed several kernels of the backward pass, which
        # read them from memory rather than recompute their chains (`s.materialize_in_gradient`)
        n = self.n_joints
        lower = [m[i][j] for i in range(n) for j in range(i + 1)]  # M is symmetric
        out = s.materialize_in_gradient((*torque, *h, *lower))
        torque, h, lower = out[:n], out[n : 2 * n], iter(out[2 * n :])
        rows = [[next(lower) for _ in range(i + 1)] for i in range(n)]
        m = tuple(tuple(rows[i][j] if j <= i else rows[j][i] for j in range(n)) for i in range(n))
        return torque, h, m, self.load_pressure(thm, thm_d, thm_dd, torque)

    def _valve(self, p_load, u):
        """Jm b per joint at P_L and sgn(U) (docs/model.md 2), 0 where the drop closes the valve."""
        out = []
        # the pressure drop feeds four terms here and more in reverse mode: computed once
        drops = s.materialize_in_gradient([c.ps - p * jax.lax.sign(v) for c, p, v in zip(self.joints, p_load, u)])
        for c, drop in zip(self.joints, drops):
            open_ = drop > 0
            out.append(c.valve * where(open_, jnp.sqrt(where(open_, drop, jnp.ones_like(drop))), jnp.zeros_like(drop)))
        return out

    def _drift_rows(self, x, terms):
        """diag(Jm)(A_r X + f T + nu) - Ng h: the right-hand side of J_tot j (j the motor jerk)
        without the input."""
        thm, thm_d, thm_dd = self.split(x)
        torque, h, _, _ = terms
        rows = []
        for c, a, ad, add, t, hi in zip(self.joints, thm, thm_d, thm_dd, torque, h):
            row = c.ja[0] * a + c.ja[1] * ad + c.ja[2] * add + c.jf * t + a * a * (c.jnu3 * a + c.jnu2 * ad) - c.ng * hi
            if c.friction is not None:  # -(4 beta_e/Vt) Kt F - F' thm'' (`Actuators.friction_rate_terms`)
                f, f_rate = c.friction.torque_and_rate(ad, add)
                row = row - c.kkt * f - f_rate
            rows.append(row)
        return rows

    def _j_tot(self, m):
        """J_tot = Ng M Ng + diag(Jm) (tuples)."""
        c, n = self.joints, self.n_joints
        return tuple(
            tuple(s.add(s.mul(c[i].ng * c[j].ng, m[i][j]), c[i].jm if i == j else 0.0) for j in range(n))
            for i in range(n)
        )

    def xdot(self, x, u, terms):
        """Xdot of (16) at state x under the applied input u (within the valve limit)."""
        _, thm_d, thm_dd = self.split(x)
        rows = [r + g * v for r, g, v in zip(self._drift_rows(x, terms), self._valve(terms[3], u), u)]
        return self.join(thm_d, thm_dd, s.spd_solve(self._j_tot(terms[2]), rows))

    def drift_and_input_matrix(self, x, u, terms=None):
        """(f_r, B_r) with motor jerk = f_r(X) + B_r(X, sgn U) U (docs/model.md 3), as
        tuples: `jaxhydro.Plant.drift_and_input_matrix` on the kernel (`terms`: the arm's
        at x, `terms(x)`, where the caller has them)."""
        terms = self.terms(x) if terms is None else terms
        drift = s.spd_solve(self._j_tot(terms[2]), self._drift_rows(x, terms))
        return tuple(drift), self._input_matrices(x, terms, (u,))[0]

    def input_matrices(self, x, us):
        """B_r(X, sgn U) for each input in `us` (tuples), the arm's terms and J_tot^-1
        computed once for all of them."""
        return self._input_matrices(x, self.terms(x), us)

    def _input_matrices(self, x, terms, us):
        j_tot, n = self._j_tot(terms[2]), self.n_joints
        zero, one = jnp.zeros_like(x[0]), jnp.ones_like(x[0])
        inverse = [s.spd_solve(j_tot, [one if k == j else zero for k in range(n)]) for j in range(n)]  # columns
        out = []
        for u in us:
            gains = self._valve(terms[3], u)
            out.append(tuple(tuple(inverse[j][i] * gains[j] for j in range(n)) for i in range(n)))
        return out

    def rhs(self, x, u):
        """Xdot of (16) under the applied input u (already within the valve limit)."""
        return self.xdot(x, u, self.terms(x))


@dataclasses.dataclass(frozen=True)
class SpoolKernel:
    """A `PlantKernel` whose state tuple carries the valves' spool states after the plant's:
    y = (thm_1, thm_1', thm_1'', ..., z_1,1, ..., z_1,s, z_2,1, ...), s spool states per
    joint (`jaxhydro.valve`). `xdot` takes the held command, drives the flow law with the
    spools' openings and appends the spools' rates, so RK4 integrates both together. It
    has `PlantKernel`'s interface where `rollout.fast` uses it."""

    plant: PlantKernel
    valves: tuple  # each joint's valve model, scalar parameters

    @classmethod
    def build(cls, plant, spec: karm.ArmSpec | None = None) -> PlantKernel | SpoolKernel:
        """The kernel of `plant`: a `PlantKernel`, wrapped where its valve has states."""
        kern = PlantKernel.build(plant, spec)
        valve, n = plant.actuators.valve, plant.n_joints
        return kern if valve.n_states == 0 else cls(kern, tuple(valve.joint(i, n) for i in range(n)))

    @property
    def n_joints(self):
        return self.plant.n_joints

    @property
    def joints(self):
        return self.plant.joints

    @property
    def u_max(self):
        return self.plant.u_max

    @property
    def n_plant(self):
        """3N, the plant's entries of the state tuple."""
        return 3 * self.n_joints

    def split(self, y):
        return self.plant.split(y[: self.n_plant])

    def terms(self, y):
        return self.plant.terms(y[: self.n_plant])

    def load_pressure(self, *args):
        return self.plant.load_pressure(*args)

    def spools(self, y):
        """Each joint's spool states (a tuple of `n_states` per joint)."""
        s = self.valves[0].n_states
        return [y[self.n_plant + i * s : self.n_plant + (i + 1) * s] for i in range(self.n_joints)]

    def initial_spools(self, like):
        """The spools at rest, u_v(0) = u_v'(0) = 0: the tail of the state tuple."""
        return tuple(a for v in self.valves for a in v.initial_state(like))

    def xdot(self, y, u, terms):
        """The plant's and the spools' rates under the held (saturated) command u."""
        spools = self.spools(y)
        openings = [v.opening(z, ui) for v, z, ui in zip(self.valves, spools, u)]
        rates = (a for v, z, ui in zip(self.valves, spools, u) for a in v.rate(z, ui))
        return (*self.plant.xdot(y[: self.n_plant], openings, terms), *rates)

    def name_jerks(self, k, name):
        """`PlantKernel.name_jerks`, and `name` on the spools' rates too (they are what the
        recomputed step needs of a stage besides its jerks)."""
        n = self.n_plant
        return (*self.plant.name_jerks(k[:n], name), *(name(a) for a in k[n:]))
