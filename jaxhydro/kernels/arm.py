"""The rigid-arm dynamics of docs/model.md 1 on scalars, geometry folded in.

`ArmSpec` is the static part of an `jaxhydro.Arm`: the joint axes and fixed
rotations (constants of the geometry) and which entries of the other leaves
are structural zeros. `ArmScalars` holds the rest, every entry a traced scalar
(masses, lengths, centres of mass, inertias, payload, gravity), so they stay
leaves that vmap and differentiate.

`inverse_dynamics` is the Newton-Euler recursion in link frames: each link's
inertia and centre of mass are constant in its own frame, and the rotation
between consecutive links is P0 + cos q Pc + sin q Ps with constant
coefficient matrices, so the constant folding of `scalar` removes every
product with a zero. It is the same recursion as `jaxhydro.arm.inverse_dynamics`
(world frame, 3x3 arrays), which the tests hold it to.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks
from . import scalar as s


class UnsupportedArm(ValueError):
    """The fast kernel cannot take this arm (the reference path is used instead)."""


@dataclasses.dataclass(frozen=True)
class ArmSpec:
    """Static (hashable) geometry of an N-joint revolute chain.

    rot: per joint, (P0, Pc, Ps) 3x3 tuples with R_i(q) = P0 + cos q Pc + sin q Ps
    (link i's frame in link i-1's frame). axis: per joint, the unit axis in
    link i's frame. nonzero: for each leaf name, a tuple of flags per entry
    (False = a concrete structural zero, folded away).
    """

    rot: tuple
    axis: tuple
    nonzero: tuple  # ((leaf name, flags as nested tuples), ...)

    @property
    def n_joints(self) -> int:
        return len(self.axis)

    def flags(self, name):
        return dict(self.nonzero)[name]

    @classmethod
    def from_arm(cls, arm, gravity, batched: bool = False) -> ArmSpec:
        """Raises `UnsupportedArm` (naming the reason) if the geometry is traced.

        batched: every leaf has a leading batch axis (the geometry the same for
        all samples); an entry is a structural zero only if it is 0 in every sample.
        """
        if not _checks.is_concrete((arm.joint_axis, arm.joint_rotation)):
            raise UnsupportedArm(
                "joint_axis and joint_rotation are traced (vmapped or jitted over); the fast "
                "kernel folds them as constants. Keep the geometry out of the vmapped arguments."
            )
        axes = np.asarray(arm.joint_axis, dtype=float)
        rots = np.asarray(arm.joint_rotation, dtype=float)
        if batched:
            axes, rots = axes[0], rots[0]
        rot, axis = [], []
        for k, rf in zip(axes, rots):
            kk = np.outer(k, k)
            skew = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
            mats = (rf @ kk, rf @ (np.eye(3) - kk), rf @ skew)
            rot.append(tuple(tuple(tuple(s.const(v) for v in row) for row in m) for m in mats))
            axis.append(tuple(s.const(v) for v in k))
        leaves = dict(
            joint_origin=arm.joint_origin, link_com=arm.link_com, link_inertia=arm.link_inertia,
            tool=arm.tool, gravity=gravity,
        )  # fmt: skip
        nonzero = []
        for name, leaf in leaves.items():
            shape = np.shape(leaf)[1:] if batched else np.shape(leaf)
            if _checks.is_concrete(leaf):
                flags = np.asarray(leaf) != 0
                flags = np.any(flags, axis=0) if batched else flags
            else:
                flags = np.ones(shape, bool)
            nonzero.append((name, _nested(flags)))
        return cls(rot=tuple(rot), axis=tuple(axis), nonzero=tuple(nonzero))


def _nested(a):
    a = np.asarray(a)
    return bool(a) if a.ndim == 0 else tuple(_nested(x) for x in a)


def _entries(x, flags):
    """x as nested tuples of scalars; entries flagged as zero become the constant 0.0."""
    if isinstance(flags, bool):
        return x if flags else 0.0
    return tuple(_entries(x[i], f) for i, f in enumerate(flags))


@dataclasses.dataclass(frozen=True)
class ArmScalars:
    """The traced leaves of an arm (and gravity) as scalars; see `ArmSpec`."""

    origin: tuple
    com: tuple
    inertia: tuple
    mass: tuple
    tool: tuple
    payload: object
    gravity: tuple

    @classmethod
    def from_arm(cls, spec: ArmSpec, arm, gravity) -> ArmScalars:
        n = spec.n_joints
        return cls(
            origin=_entries(arm.joint_origin, spec.flags("joint_origin")),
            com=_entries(arm.link_com, spec.flags("link_com")),
            inertia=_entries(arm.link_inertia, spec.flags("link_inertia")),
            mass=tuple(arm.link_mass[i] for i in range(n)),
            tool=_entries(arm.tool, spec.flags("tool")),
            payload=arm.payload,
            gravity=_entries(gravity, spec.flags("gravity")),
        )


def rotations(spec: ArmSpec, cos_q, sin_q):
    """R_i (3x3 tuples of scalars) for every joint."""
    out = []
    for (p0, pc, ps), c, sn in zip(spec.rot, cos_q, sin_q):
        out.append(
            tuple(
                tuple(s.total(p0[i][j], s.mul(pc[i][j], c), s.mul(ps[i][j], sn)) for j in range(3))
                for i in range(3)
            )
        )
    return out


def _point_acc(acc, wd, w, r):
    """Acceleration of a point at r on a body whose point 0 has acc."""
    return s.vadd(acc, s.vadd(s.cross(wd, r), s.cross(w, s.cross(w, r))))


def inverse_dynamics(spec: ArmSpec, p: ArmScalars, rot, qd, qdd, base_acc):
    """Joint torques T (tuple of N scalars, N m) of (1) by Newton-Euler in link frames.

    rot: `rotations(spec, cos q, sin q)`. base_acc: acceleration of the base in
    the world (-gravity for the full dynamics, zeros for M). qd, qdd: tuples
    (constants fold: qd = 0 and qdd = e_j give column j of M cheaply).
    """
    n = spec.n_joints
    w = wd = s.zeros()
    acc = base_acc  # of link i-1's origin, in its frame
    forces, moments = [], []
    for i in range(n):
        r, k = rot[i], spec.axis[i]
        acc = s.matTvec(r, _point_acc(acc, wd, w, p.origin[i]))
        w_in = s.matTvec(r, w)
        w = s.vadd(w_in, s.vscale(qd[i], k))
        wd = s.vadd(s.vadd(s.matTvec(r, wd), s.vscale(qdd[i], k)), s.cross(w_in, s.vscale(qd[i], k)))
        force = s.vscale(p.mass[i], _point_acc(acc, wd, w, p.com[i]))
        inertia = p.inertia[i]
        moment = s.vadd(s.matvec(inertia, wd), s.cross(w, s.matvec(inertia, w)))
        moment = s.vadd(moment, s.cross(p.com[i], force))
        if i == n - 1:  # payload point mass at the tool
            f_tool = s.vscale(p.payload, _point_acc(acc, wd, w, p.tool))
            force = s.vadd(force, f_tool)
            moment = s.vadd(moment, s.cross(p.tool, f_tool))
        forces.append(force)
        moments.append(moment)
    torques = [None] * n
    f_out = n_out = s.zeros()  # of link i+1 on link i, in link i's frame
    for i in reversed(range(n)):
        if i + 1 < n:
            f_out = s.matvec(rot[i + 1], f_out)
            n_out = s.vadd(s.matvec(rot[i + 1], n_out), s.cross(p.origin[i + 1], f_out))
        f_out = s.vadd(forces[i], f_out)
        n_out = s.vadd(moments[i], n_out)
        torques[i] = s.dot(spec.axis[i], n_out)
    return tuple(torques)


def mass_matrix(spec: ArmSpec, p: ArmScalars, rot):
    """M(q, xi) (N x N tuple of scalars): column j = T(q, 0, e_j) without gravity."""
    n = spec.n_joints
    zero = s.zeros(n)
    cols = []
    for j in range(n):
        e = tuple(1.0 if i == j else 0.0 for i in range(n))
        cols.append(inverse_dynamics(spec, p, rot, zero, e, s.zeros()))
    # symmetric: keep the lower triangle of the columns
    return tuple(tuple(cols[j][i] if i >= j else cols[i][j] for j in range(n)) for i in range(n))


def torque_terms(spec: ArmSpec, p: ArmScalars, q, qd, qdd):
    """(T, h, M) at (q, q', q'') of (1) and (15): h = d/dt T - M q''' along the motion."""
    base = tuple(s.neg(g) for g in p.gravity)
    n = spec.n_joints
    pairs = [s.sincos(a) for a in q]
    trig = s.materialize(tuple(c for _, c in pairs) + tuple(sin for sin, _ in pairs))
    cos_q, sin_q = trig[:n], trig[n:]

    def torque(c_, s_, qd_):
        rot_ = rotations(spec, c_, s_)
        return tuple(jnp.asarray(v) for v in inverse_dynamics(spec, p, rot_, qd_, qdd, base))

    # d/dt along the motion: cos' = -sin q', sin' = cos q', q'' for q', 0 for q''
    tangents = (tuple(-b * d for b, d in zip(sin_q, qd)), tuple(a * d for a, d in zip(cos_q, qd)), tuple(qdd))
    t, h = jax.jvp(torque, (cos_q, sin_q, tuple(qd)), tangents)
    return t, h, mass_matrix(spec, p, rotations(spec, cos_q, sin_q))
