"""Chains from the descriptions a user has at hand: link lengths of a planar arm, or a
Denavit-Hartenberg table. Each gives the keyword arguments of `jaxhydro.Arm` (NumPy, on the
host); `Arm.planar` and `Arm.from_dh` are the entry points.

The arm's frames (docs/model.md 1, `jaxhydro.arm`): joint i's frame sits at
`joint_origin[i]` in link (i-1)'s frame, rotated by `joint_rotation[i]`; link i's frame is
joint i's frame rotated by q_i about `joint_axis[i]`.
"""

from __future__ import annotations

import numpy as np


def clean(a, tol: float = 1e-14) -> np.ndarray:
    """a with the entries below tol x its largest set to exactly 0: the round-off of rotations
    (cos(pi/2) = 6e-17) would otherwise hide the geometry's structural zeros from the fast
    kernel, which folds exact zeros away (a change of the dynamics far below 1e-12)."""
    a = np.array(a, dtype=float)
    scale = np.abs(a).max(initial=0.0)
    a[np.abs(a) < tol * scale] = 0.0
    return a


def cleaned(**geometry) -> dict:
    """Each geometric array of an arm (joint origins, rotations, axes, centres of mass,
    inertias, tool) passed through `clean`."""
    return {name: clean(a) for name, a in geometry.items()}


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _per_joint(name: str, value, n: int, shape: tuple = ()) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n, *shape):
        raise ValueError(f"{name} must have shape {(n, *shape)} (one entry per joint), got {a.shape}")
    return a


def planar_fields(lengths, masses, inertias=None, coms=None) -> dict:
    """`Arm` fields of a planar chain of rods in the x-z plane, joints about -y."""
    lengths = np.asarray(lengths, dtype=float)
    if lengths.ndim != 1 or lengths.size == 0:
        raise ValueError(f"lengths must be a 1-D array of link lengths (m), got shape {lengths.shape}")
    n = lengths.size
    masses = _per_joint("masses", masses, n)
    coms = 0.5 * lengths if coms is None else _per_joint("coms", coms, n)
    inertias = masses * lengths**2 / 12 if inertias is None else _per_joint("inertias", inertias, n)
    zeros = np.zeros(n)
    return dict(
        joint_origin=np.stack([np.concatenate([[0.0], lengths[:-1]]), zeros, zeros], axis=-1),
        joint_rotation=np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
        joint_axis=np.tile([0.0, -1.0, 0.0], (n, 1)),
        link_mass=masses,
        link_com=np.stack([coms, zeros, zeros], axis=-1),
        link_inertia=np.stack([np.diag([0.0, i, i]) for i in inertias]),
        tool=np.array([lengths[-1], 0.0, 0.0]),
    )


def dh_fields(table, masses, coms=None, inertias=None, convention: str = "standard") -> dict:
    """`Arm` fields of a Denavit-Hartenberg chain of revolute joints (rows d, theta, a, alpha).

    Standard DH: link i's frame in our sense is DH frame i-1 turned by theta_i + q_i about
    its z, so joint i+1 sits at (a_i, 0, d_i) in it, turned by Rx(alpha_i) Rz(theta_{i+1});
    the given centres of mass and inertias (in DH frame i) move by the same transform.
    Modified DH: joint i sits at Rx(alpha) (a, 0, d) turned by Rx(alpha) Rz(theta), and link
    i's frame is DH frame i itself.
    """
    table = np.asarray(table, dtype=float)
    if table.ndim != 2 or table.shape[1] != 4 or table.shape[0] == 0:
        raise ValueError(f"table must have shape (N, 4): rows (d, theta, a, alpha), got {table.shape}")
    if convention not in ("standard", "modified"):
        raise ValueError(f"convention must be 'standard' or 'modified', got {convention!r}")
    n = table.shape[0]
    d, theta, a, alpha = table.T
    masses = _per_joint("masses", masses, n)
    coms = np.zeros((n, 3)) if coms is None else _per_joint("coms", coms, n, (3,))
    inertias = np.zeros((n, 3, 3)) if inertias is None else _per_joint("inertias", inertias, n, (3, 3))
    if convention == "modified":
        origin = np.stack([_rot_x(alpha[i]) @ np.array([a[i], 0.0, d[i]]) for i in range(n)])
        rotation = np.stack([_rot_x(alpha[i]) @ _rot_z(theta[i]) for i in range(n)])
        link_com, link_inertia, tool = coms, inertias, np.zeros(3)
    else:
        end = [np.array([a[i], 0.0, d[i]]) for i in range(n)]  # DH frame i's origin in link i
        turn = [_rot_x(alpha[i]) for i in range(n)]  # and its rotation
        origin = np.stack([np.zeros(3)] + end[:-1])
        rotation = np.stack([_rot_z(theta[0])] + [turn[i] @ _rot_z(theta[i + 1]) for i in range(n - 1)])
        link_com = np.stack([end[i] + turn[i] @ coms[i] for i in range(n)])
        link_inertia = np.stack([turn[i] @ inertias[i] @ turn[i].T for i in range(n)])
        tool = end[-1]
    return dict(
        **cleaned(joint_origin=origin, joint_rotation=rotation, link_com=link_com, link_inertia=link_inertia, tool=tool),
        joint_axis=np.tile([0.0, 0.0, 1.0], (n, 1)),
        link_mass=masses,
    )
