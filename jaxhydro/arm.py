"""Rigid serial linkage of revolute joints: docs/model.md section 1, eqs. (1)-(3), (15).

An `Arm` is a pytree of per-joint arrays (leading axis = joint), so the same
code serves any number of joints, and every mass, length and inertia is a leaf
that can be traced, vmapped and differentiated. The dynamics come from the
chain description and autodiff:

* `inverse_dynamics` T = M q'' + D + g (1), by the Newton-Euler recursion;
* `mass_matrix` M = dT/dq'', `coriolis` D and `gravity_torque` g from it;
* `torque_rate` Tdot = M q''' + h, h = jvp(T, (q, q', q''), (q', q'', 0)) (15);

and, as the independent reference construction of docs/model.md 1 that the tests
hold the recursion to: `mass_matrix_from_energy` (kinetic energy of the link
Jacobians), `coriolis_matrix` (Christoffel symbols) and `potential_energy`.

Frames: link i's frame is joint i's frame rotated by q_i about `joint_axis[i]`.
Joint i's frame sits at `joint_origin[i]` in link (i-1)'s frame (the world for
i = 0), rotated by `joint_rotation[i]`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _checks
from .utils import as_float, is_host_value

GRAVITY = 9.81  # m/s^2, docs/model.md section 1


def _names(value):
    return None if value is None else tuple(str(v) for v in value)


def _limits(value):
    return None if value is None else tuple((float(lo), float(hi)) for lo, hi in value)


class Arm(eqx.Module):
    """A serial chain of N revolute joints with a point payload at the tool.

    Every field is a per-joint array (leading axis the joint). Values given as Python
    numbers or NumPy arrays stay NumPy arrays, so they are concrete inside `jax.jit` and
    the fast kernel folds them in; JAX arrays (or tracers) stay JAX arrays. The attributes
    are the constructor's keyword arguments.

    Attributes:
        joint_origin: (N, 3) m, joint i's position in link (i-1)'s frame (the world for
            i = 0).
        joint_rotation: (N, 3, 3) fixed rotation of joint i's frame in link (i-1)'s frame.
        joint_axis: (N, 3) unit rotation axis in joint i's frame.
        link_mass: (N,) kg.
        link_com: (N, 3) m, centre of mass in the link's frame.
        link_inertia: (N, 3, 3) kg m^2, about the centre of mass, in the link's frame
            (symmetric positive semi-definite).
        tool: (3,) m, the tool point in the last link's frame.
        payload: () kg, the point mass xi at the tool point (docs/model.md 1).
        joint_names: optional, N names (a URDF's joint names); studies and actuator files
            address per-joint values by them.
        joint_limits: optional, N (lower, upper) pairs, rad (+-inf: none); a reference
            motion that leaves them is refused by name.
        link_names: optional, N names of the links the joints move (a URDF's child links);
            an uncertainty spec addresses `link_mass.NAME` by them.

    The names and limits are static metadata (not leaves): they describe the arm, they do
    not enter the dynamics.

    Raises:
        ValueError: a shape that does not match, a negative mass, a non-finite position,
            an inertia that is not positive semi-definite or an axis that is not a unit
            vector (value checks run on concrete values only).
    """

    joint_origin: Float[Array, "n 3"] = eqx.field(converter=as_float)
    joint_rotation: Float[Array, "n 3 3"] = eqx.field(converter=as_float)
    joint_axis: Float[Array, "n 3"] = eqx.field(converter=as_float)
    link_mass: Float[Array, " n"] = eqx.field(converter=as_float)
    link_com: Float[Array, "n 3"] = eqx.field(converter=as_float)
    link_inertia: Float[Array, "n 3 3"] = eqx.field(converter=as_float)
    tool: Float[Array, " 3"] = eqx.field(converter=as_float)
    payload: Float[Array, ""] = eqx.field(converter=as_float)
    joint_names: tuple[str, ...] | None = eqx.field(default=None, static=True, converter=_names)
    joint_limits: tuple[tuple[float, float], ...] | None = eqx.field(default=None, static=True, converter=_limits)
    link_names: tuple[str, ...] | None = eqx.field(default=None, static=True, converter=_names)

    def __check_init__(self):
        n = self.n_joints
        _checks.check_shape("joint_origin", self.joint_origin, (n, 3))
        _checks.check_shape("joint_rotation", self.joint_rotation, (n, 3, 3))
        _checks.check_shape("joint_axis", self.joint_axis, (n, 3))
        _checks.check_shape("link_com", self.link_com, (n, 3))
        _checks.check_shape("link_inertia", self.link_inertia, (n, 3, 3))
        _checks.check_shape("tool", self.tool, (3,))
        _checks.check_shape("payload", self.payload, ())
        _checks.check_nonnegative("link_mass", self.link_mass, "kg")
        _checks.check_nonnegative("payload", self.payload, "kg")
        _checks.check_finite("joint_origin", self.joint_origin)
        _checks.check_finite("link_com", self.link_com)
        _checks.check_finite("tool", self.tool)
        _checks.check_psd("link_inertia", self.link_inertia)
        if _checks.is_concrete(self.joint_axis):
            norms = jnp.linalg.norm(self.joint_axis, axis=-1)
            _checks.check_range("norm of joint_axis", norms, lo=1 - 1e-9, hi=1 + 1e-9)
        for name in ("joint_names", "joint_limits", "link_names"):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise ValueError(f"{name} must have one entry per joint ({n}), got {len(value)}")
        for names in (self.joint_names, self.link_names):
            if names is not None and len(set(names)) != len(names):
                raise ValueError(f"joint and link names must be unique, got {list(names)}")
        for name, (lo, hi) in zip(self.names, self.joint_limits or ()):
            if not lo <= hi:
                raise ValueError(f"joint_limits of {name}: lower {lo} > upper {hi}")

    @property
    def n_joints(self) -> int:
        """N, the number of joints."""
        return self.link_mass.shape[-1]

    @property
    def names(self) -> tuple[str, ...]:
        """The joints' names: `joint_names`, or joint_1 ... joint_N."""
        return self.joint_names or tuple(f"joint_{i + 1}" for i in range(self.n_joints))

    @classmethod
    def from_urdf(cls, path_or_xml, base: str, tip: str, payload=0.0) -> Arm:
        """The serial chain of revolute joints from link `base` to link `tip` of a URDF.

        Fixed joints on the chain are merged into their parent link; every joint off the
        chain (other branches, grippers, fingers) is locked at 0 and its subtree's mass and
        inertia lumped into the chain link it hangs from (Pinocchio's reduced models); the
        joint origins (xyz, rpy), axes and inertial frames are honoured exactly, meshes never
        read. The base link's frame is the world; the tool point is `tip`'s frame origin.

        Arguments:
            path_or_xml: a URDF file's path, or its XML text.
            base: the link the arm stands on.
            tip: the link whose origin is the tool point.
            payload: the point mass at the tool, kg.

        Returns:
            An `Arm` with `joint_names`, `joint_limits` (continuous joints: +-inf) and
            `link_names` from the URDF.

        Raises:
            jaxhydro.urdf.URDFError (a ValueError): no such file or link, a tip not below the
                base, a prismatic, planar or floating joint on the chain, a chain without a
                revolute joint.
        """
        from .urdf import arm_fields

        return cls(**arm_fields(path_or_xml, base, tip), payload=payload)

    @classmethod
    def planar(cls, lengths, masses, *, inertias=None, coms=None, payload=0.0, names=None) -> Arm:
        """A planar chain of rods in the vertical x-z plane, every joint about -y (so that a
        positive angle raises the link), each angle relative to the previous link.

        Arguments:
            lengths: (N,) link lengths, m; joint i+1 sits at the end of link i, the tool at the
                end of the last.
            masses: (N,) link masses, kg.
            inertias: (N,) inertias about the centre of mass perpendicular to the rod, kg m^2
                (default: slender rods, m l^2 / 12).
            coms: (N,) centre of mass along each link from its joint, m (default: l / 2).
            payload: point mass at the tool, kg.
            names: optional joint names.

        Returns:
            An `Arm` of N joints (link 1 horizontal at q = 0).
        """
        from .kinematics import planar_fields

        return cls(**planar_fields(lengths, masses, inertias, coms), payload=payload, joint_names=names)

    @classmethod
    def from_dh(cls, table, masses, *, coms=None, inertias=None, convention="standard",
                payload=0.0, names=None) -> Arm:  # fmt: skip
        """A chain from a Denavit-Hartenberg table of revolute joints.

        Arguments:
            table: (N, 4) rows (d, theta_offset, a, alpha) in m and rad: standard DH
                (Craig's "distal": link i's frame at the end of link i, transform
                Rz(theta) Tz(d) Tx(a) Rx(alpha)) or modified DH (`convention="modified"`,
                Craig's "proximal": Rx(alpha) Tx(a) Rz(theta) Tz(d), a and alpha of the
                previous link). The joint angle q adds to theta_offset.
            masses: (N,) link masses, kg.
            coms: (N, 3) centres of mass in each link's DH frame, m (default: the frame origin).
            inertias: (N, 3, 3) inertias about the centre of mass in the DH frame, kg m^2
                (default: 0).
            convention: "standard" or "modified".
            payload: point mass at the tool (the last DH frame's origin), kg.
            names: optional joint names.

        Returns:
            An `Arm` of N joints whose kinematics are the DH table's.
        """
        from .kinematics import dh_fields

        return cls(**dh_fields(table, masses, coms, inertias, convention), payload=payload, joint_names=names)


def _rotation(axis: Float[Array, " 3"], angle) -> Float[Array, "3 3"]:
    """Rodrigues' formula: rotation by `angle` (rad) about the unit `axis`."""
    x, y, z = axis
    k = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=axis.dtype)
    return jnp.eye(3, dtype=axis.dtype) + jnp.sin(angle) * k + (1 - jnp.cos(angle)) * (k @ k)


def forward_kinematics(arm: Arm, q: Float[Array, " n"]):
    """Link frames in the world.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.

    Returns:
        origins (N, 3) m, rotations (N, 3, 3) and axes (N, 3): link i's frame origin and
        orientation, and joint i's axis, in world coordinates.
    """
    p = jnp.zeros(3, dtype=q.dtype)
    r = jnp.eye(3, dtype=q.dtype)
    origins, rotations, axes = [], [], []
    for i in range(arm.n_joints):
        p = p + r @ arm.joint_origin[i]
        r = r @ arm.joint_rotation[i]
        axes.append(r @ arm.joint_axis[i])
        r = r @ _rotation(arm.joint_axis[i], q[i])
        origins.append(p)
        rotations.append(r)
    return jnp.stack(origins), jnp.stack(rotations), jnp.stack(axes)


def _points(arm: Arm, q):
    """World positions of the link centres of mass (N, 3) and the tool point (3,)."""
    origins, rotations, _ = forward_kinematics(arm, q)
    coms = origins + jnp.einsum("nij,nj->ni", rotations, arm.link_com)
    tool = origins[-1] + rotations[-1] @ arm.tool
    return coms, tool


def tool_position(arm: Arm, q: Float[Array, " n"]) -> Float[Array, " 3"]:
    """World position of the tool point.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.

    Returns:
        (3,) m.
    """
    return _points(arm, q)[1]


def mass_matrix_from_energy(arm: Arm, q: Float[Array, " n"]) -> Float[Array, "n n"]:
    """M(q, xi) from the kinetic energy: the sum of m Jv^T Jv + Jw^T R I R^T Jw.

    The reference construction of docs/model.md 1 (link Jacobians by autodiff); the
    rollout uses `mass_matrix` (from the Newton-Euler recursion), and the tests check
    that both agree.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.

    Returns:
        (N, N) kg m^2, symmetric.
    """
    n = arm.n_joints
    jv_com, jv_tool = jax.jacfwd(lambda q_: _points(arm, q_))(q)  # (N,3,N), (3,N)
    _, rotations, axes = forward_kinematics(arm, q)
    lower = jnp.tril(jnp.ones((n, n), dtype=q.dtype))  # link i moves with joints j <= i
    jw = jnp.einsum("ij,jk->ikj", lower, axes)  # (N links, 3, N joints)
    inertia_world = jnp.einsum("nij,njk,nlk->nil", rotations, arm.link_inertia, rotations)
    m = jnp.einsum("n,nki,nkj->ij", arm.link_mass, jv_com, jv_com)
    m = m + jnp.einsum("nki,nkl,nlj->ij", jw, inertia_world, jw)
    m = m + arm.payload * jv_tool.T @ jv_tool
    return 0.5 * (m + m.T)


def potential_energy(arm: Arm, q: Float[Array, " n"], gravity) -> Float[Array, ""]:
    """The potential energy V(q, xi) of the links and the payload.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.
        gravity: (3,) world gravity vector, m/s^2.

    Returns:
        () J.
    """
    coms, tool = _points(arm, q)
    return -(arm.link_mass @ (coms @ gravity) + arm.payload * (tool @ gravity))


def kinetic_energy(arm: Arm, q, qd) -> Float[Array, ""]:
    """The kinetic energy (1/2) q'^T M(q) q', from the kinetic-energy mass matrix.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.
        qd: (N,) joint speeds, rad/s.

    Returns:
        () J.
    """
    return 0.5 * qd @ mass_matrix_from_energy(arm, q) @ qd


def coriolis_matrix(arm: Arm, q: Float[Array, " n"], qd: Float[Array, " n"]) -> Float[Array, "n n"]:
    """C(q, q') with D = C q' (2), from the Christoffel symbols of M.

    C_ij = sum_k G_ijk q'_k, G_ijk = (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) / 2,
    so that Mdot - 2 C is skew-symmetric.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.
        qd: (N,) joint speeds, rad/s.

    Returns:
        (N, N) kg m^2/s.
    """
    dm = jax.jacfwd(mass_matrix_from_energy, argnums=1)(arm, q)  # dm[i, j, k] = dM_ij / dq_k
    christoffel = 0.5 * (dm + jnp.swapaxes(dm, 1, 2) - jnp.transpose(dm, (2, 0, 1)))
    return christoffel @ qd


def _cross(a, b):
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def inverse_dynamics(arm: Arm, q, qd, qdd, gravity) -> Float[Array, " n"]:
    """Joint torques T = M q'' + D + g of (1), by the Newton-Euler recursion.

    Outward: each link's angular velocity and acceleration and the linear
    acceleration of its joint origin and centre of mass (gravity enters as the
    base acceleration -g). Inward: forces and moments about each joint origin;
    the torque is the moment along the joint axis. The payload is a point mass
    at the tool on the last link. O(N) and free of nested autodiff, so its jvp
    (h of (15)) stays cheap.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.
        qd: (N,) joint speeds, rad/s.
        qdd: (N,) joint accelerations, rad/s^2.
        gravity: (3,) world gravity vector, m/s^2.

    Returns:
        (N,) N m.
    """
    n = arm.n_joints
    dt = q.dtype
    origins, rotations, axes = forward_kinematics(arm, q)
    coms = origins + jnp.einsum("nij,nj->ni", rotations, arm.link_com)
    tool = origins[-1] + rotations[-1] @ arm.tool
    omega = alpha = prev = jnp.zeros(3, dtype=dt)
    acc = -jnp.asarray(gravity, dtype=dt)  # linear acceleration of the previous joint origin

    def point_acc(acc, r):  # acceleration of a point at r from a point with acc, same link
        return acc + _cross(alpha, r) + _cross(omega, _cross(omega, r))

    forces, moments = [], []
    for i in range(n):
        acc = point_acc(acc, origins[i] - prev)  # uses link i-1's omega, alpha
        alpha = alpha + axes[i] * qdd[i] + _cross(omega, axes[i] * qd[i])
        omega = omega + axes[i] * qd[i]
        rc = coms[i] - origins[i]
        force = arm.link_mass[i] * point_acc(acc, rc)
        inertia = rotations[i] @ arm.link_inertia[i] @ rotations[i].T
        moment = inertia @ alpha + _cross(omega, inertia @ omega) + _cross(rc, force)
        if i == n - 1:  # payload point mass at the tool
            rt = tool - origins[i]
            f_tool = arm.payload * point_acc(acc, rt)
            force = force + f_tool
            moment = moment + _cross(rt, f_tool)
        forces.append(force)
        moments.append(moment)
        prev = origins[i]
    torques = [None] * n
    f_out = n_out = jnp.zeros(3, dtype=dt)  # force and moment of link i+1 on link i
    for i in reversed(range(n)):
        if i + 1 < n:
            n_out = n_out + _cross(origins[i + 1] - origins[i], f_out)
        n_out = moments[i] + n_out
        f_out = forces[i] + f_out
        torques[i] = axes[i] @ n_out
    return jnp.stack(torques)


def mass_matrix(arm: Arm, q: Float[Array, " n"]) -> Float[Array, "n n"]:
    """M(q, xi) of (1): dT/dq'' of the Newton-Euler recursion at q' = 0 without gravity.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.

    Returns:
        (N, N) kg m^2, symmetric.
    """
    zero = jnp.zeros_like(q)
    no_g = jnp.zeros(3, dtype=q.dtype)
    m = jax.jacfwd(lambda qdd: inverse_dynamics(arm, q, zero, qdd, no_g))(zero)
    return 0.5 * (m + m.T)


def gravity_torque(arm: Arm, q: Float[Array, " n"], gravity) -> Float[Array, " n"]:
    """g(q, xi) of (1): the torques that hold the arm at rest (the tests check it is dV/dq).

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.
        gravity: (3,) world gravity vector, m/s^2.

    Returns:
        (N,) N m.
    """
    zero = jnp.zeros_like(q)
    return inverse_dynamics(arm, q, zero, zero, gravity)


def coriolis(arm: Arm, q: Float[Array, " n"], qd: Float[Array, " n"]) -> Float[Array, " n"]:
    """D(q, q') = C(q, q') q' of (1)-(2): the Coriolis and centrifugal torques.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.
        qd: (N,) joint speeds, rad/s.

    Returns:
        (N,) N m.
    """
    zero = jnp.zeros_like(q)
    return inverse_dynamics(arm, q, qd, zero, jnp.zeros(3, dtype=q.dtype))


def torque_and_rate_terms(arm: Arm, q, qd, qdd, gravity):
    """The torque (1), the rest h of its rate in Tdot = M q''' + h (15), and M.

    h = jvp(T, (q, q', q''), (q', q'', 0)): one forward-mode derivative of the recursion.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.
        qd: (N,) joint speeds, rad/s.
        qdd: (N,) joint accelerations, rad/s^2.
        gravity: (3,) world gravity vector, m/s^2.

    Returns:
        T (N,) N m, h (N,) N m/s and M (N, N) kg m^2.
    """
    t, h = jax.jvp(
        lambda q_, qd_, qdd_: inverse_dynamics(arm, q_, qd_, qdd_, gravity),
        (q, qd, qdd),
        (qd, qdd, jnp.zeros_like(qdd)),
    )
    return t, h, mass_matrix(arm, q)


def torque_rate(arm: Arm, q, qd, qdd, qddd, gravity) -> Float[Array, " n"]:
    """Tdot = M q''' + h of (15): the rate of the joint torques along the motion.

    Arguments:
        arm: the chain.
        q: (N,) joint angles, rad.
        qd: (N,) joint speeds, rad/s.
        qdd: (N,) joint accelerations, rad/s^2.
        qddd: (N,) joint jerks, rad/s^3.
        gravity: (3,) world gravity vector, m/s^2.

    Returns:
        (N,) N m/s.
    """
    _, h, m = torque_and_rate_terms(arm, q, qd, qdd, gravity)
    return m @ qddd + h


def anthropomorphic_arm(
    d1=0.5, Izz1=0.6, m2=12.0, l2=0.6, lc2=0.3, m3=8.0, l3=0.5, lc3=0.25, payload=0.0
) -> Arm:
    """The default 3-DOF revolute arm of docs/model.md section 1.

    Joint 1 is the vertical waist axis, joints 2 and 3 are horizontal; q2 is
    the elevation of link 2, q3 link 3's angle relative to link 2, both
    positive up. Links 2 and 3 are slender rods (I = m l^2 / 12 about a
    perpendicular axis, 0 about their own).

    Arguments:
        d1: shoulder height, m.
        Izz1: waist column inertia about joint 1, kg m^2.
        m2: link 2's mass, kg.
        l2: link 2's length, m.
        lc2: link 2's centre of mass from joint 2, m.
        m3: link 3's mass, kg.
        l3: link 3's length, m.
        lc3: link 3's centre of mass from joint 3, m.
        payload: point mass at the tip of link 3, kg.

    Returns:
        An `Arm` of 3 joints (NumPy leaves where every dimension is a host value).

    Raises:
        ValueError: a negative length, mass or inertia.
    """
    for name, v in dict(d1=d1, l2=l2, lc2=lc2, l3=l3, lc3=lc3).items():
        _checks.check_nonnegative(name, v, "m")
    for name, v in dict(m2=m2, m3=m3).items():
        _checks.check_nonnegative(name, v, "kg")
    _checks.check_nonnegative("Izz1", Izz1, "kg m^2")
    # NumPy where every dimension is a host value: the arm then stays concrete inside
    # jax.jit (its structural zeros fold in the fast kernel); jnp where one is traced
    xp = np if all(is_host_value(v) for v in (d1, Izz1, m2, l2, lc2, m3, l3, lc3)) else jnp
    f = as_float
    zero = xp.zeros(())
    i2, i3 = f(m2) * f(l2) ** 2 / 12, f(m3) * f(l3) ** 2 / 12
    up = np.array([0.0, -1.0, 0.0])  # rotation about -y raises +x towards +z
    return Arm(
        joint_origin=xp.stack(
            [xp.zeros(3), xp.stack([zero, zero, f(d1)]), xp.stack([f(l2), zero, zero])]
        ),
        joint_rotation=np.broadcast_to(np.eye(3), (3, 3, 3)),
        joint_axis=np.stack([np.array([0.0, 0.0, 1.0]), up, up]),
        link_mass=xp.stack([zero, f(m2), f(m3)]),
        link_com=xp.stack(
            [xp.zeros(3), xp.stack([f(lc2), zero, zero]), xp.stack([f(lc3), zero, zero])]
        ),
        link_inertia=xp.stack(
            [
                xp.diag(xp.stack([zero, zero, f(Izz1)])),
                xp.diag(xp.stack([zero, i2, i2])),
                xp.diag(xp.stack([zero, i3, i3])),
            ]
        ),
        tool=xp.stack([f(l3), zero, zero]),
        payload=payload,
    )
