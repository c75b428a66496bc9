"""An `Arm` from a URDF robot description: the serial chain of revolute joints from a base
link to a tip link.

The conventions are those of Pinocchio's reduced models (`buildReducedModel` with every
joint off the chain locked at 0), which the tests hold the result to:

* the chain is the path of joints from `base` to `tip`; each of its `revolute` or
  `continuous` joints is a joint of the arm, each `fixed` joint is merged into its parent;
* every joint off the path (other branches, grippers, fingers, of any type) is locked at 0,
  and its subtree's mass and inertia are lumped into the chain link it hangs from;
* the base link's frame is the world (gravity acts along its -z), links rigidly attached to
  the base do not move and do not count;
* the URDF's joint origins (xyz, rpy), axes and inertial frames are honoured exactly; meshes
  are never read; the tool point is `tip`'s frame origin.

The XML is read with yourdfpy (a maintained URDF parser: the tag grammar, defaults and
rpy convention are its, not re-implemented here); everything after parsing is NumPy on the
host, so the arm's leaves are concrete and the fast kernel folds the geometry in.
"""

from __future__ import annotations

import io
import os
import pathlib

import numpy as np

from .kinematics import cleaned

CHAIN_TYPES = ("revolute", "continuous")


class URDFError(ValueError):
    """A URDF the arm cannot be built from (the message names the link or joint)."""


def _parse(path_or_xml):
    try:
        import yourdfpy
    except ImportError as e:  # pragma: no cover - a dependency of the package
        raise ImportError("reading a URDF needs yourdfpy: pip install yourdfpy") from e
    text = None
    if isinstance(path_or_xml, bytes):
        text = path_or_xml
    elif isinstance(path_or_xml, str) and path_or_xml.lstrip().startswith("<"):
        text = path_or_xml.encode()
    elif isinstance(path_or_xml, (str, os.PathLike)):
        path = pathlib.Path(path_or_xml)
        if not path.is_file():
            raise URDFError(f"path_or_xml: no URDF file at {str(path)!r}")
        text = path.read_bytes()
    else:
        raise TypeError(f"path_or_xml must be a file path or the URDF's XML text, got {type(path_or_xml).__name__}")
    from lxml import etree

    try:  # strictly: yourdfpy would fall back to a recovering parser and read a broken file
        root = etree.fromstring(text, etree.XMLParser(remove_blank_text=True))
    except etree.XMLSyntaxError as e:
        raise URDFError(f"path_or_xml: not well-formed XML ({e})") from None
    if root.tag != "robot":
        raise URDFError(f"path_or_xml: a URDF's root element is <robot>, got <{root.tag}>")
    kwargs = dict(build_scene_graph=False, load_meshes=False, build_collision_scene_graph=False,
                  load_collision_meshes=False)  # fmt: skip
    try:
        return yourdfpy.URDF.load(io.BytesIO(text), **kwargs).robot
    except Exception as e:
        raise URDFError(f"path_or_xml: not a readable URDF ({type(e).__name__}: {e})") from e


def _origin(joint) -> np.ndarray:
    return np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)


class _Tree:
    """The URDF's kinematic tree: links by name, the joint above each link, the joints below."""

    def __init__(self, robot):
        self.links = {link.name: link for link in robot.links}
        self.above = {j.child: j for j in robot.joints}
        self.below = {name: [] for name in self.links}
        for j in robot.joints:
            for end in (j.parent, j.child):
                if end not in self.links:
                    raise URDFError(f"joint {j.name!r} names link {end!r}, which the URDF does not define")
            self.below[j.parent].append(j)

    def check_link(self, role: str, name) -> None:
        if name not in self.links:
            names = ", ".join(sorted(self.links))
            raise URDFError(f"{role}: no link {name!r} in the URDF (links: {names})")

    def path(self, base: str, tip: str) -> list:
        """The joints from `base` down to `tip`, in order."""
        joints, link = [], tip
        while link != base:
            joint = self.above.get(link)
            if joint is None:
                raise URDFError(f"tip: link {tip!r} does not hang below base {base!r}")
            joints.append(joint)
            link = joint.parent
        return joints[::-1]

    def bodies(self, link: str, stop=None, pose=None):
        """(link, pose in `link`'s frame) for `link` and every link below it with every joint
        locked at 0, not descending through the joint `stop`."""
        pose = np.eye(4) if pose is None else pose
        out = [(self.links[link], pose)]
        for j in self.below[link]:
            if j is not stop:
                out += self.bodies(j.child, stop, pose @ _origin(j))
        return out


def _lumped(bodies):
    """Mass (kg), centre of mass (3,) m and inertia about it (3, 3) kg m^2 of rigidly joined
    bodies, in the frame their poses are given in (the parallel-axis theorem)."""
    masses, coms, inertias = [], [], []
    for link, pose in bodies:
        inertial = link.inertial
        if inertial is None or not inertial.mass:
            continue
        frame = pose @ (np.eye(4) if inertial.origin is None else np.asarray(inertial.origin, dtype=float))
        r = frame[:3, :3]
        inertia = np.zeros((3, 3)) if inertial.inertia is None else np.asarray(inertial.inertia, dtype=float)
        masses.append(float(inertial.mass))
        coms.append(frame[:3, 3])
        inertias.append(r @ inertia @ r.T)
    if not masses:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    m = np.asarray(masses)
    total = float(m.sum())
    com = (m[:, None] * np.asarray(coms)).sum(0) / total
    inertia = np.zeros((3, 3))
    for mi, ci, ii in zip(m, coms, inertias):
        d = ci - com
        inertia += ii + mi * (d @ d * np.eye(3) - np.outer(d, d))
    return total, com, 0.5 * (inertia + inertia.T)


def _unit_axis(joint) -> np.ndarray:
    axis = np.array([1.0, 0.0, 0.0]) if joint.axis is None else np.asarray(joint.axis, dtype=float)
    norm = np.linalg.norm(axis)
    if not np.isfinite(norm) or norm == 0:
        raise URDFError(f"joint {joint.name!r}: axis {axis.tolist()} is not a direction")
    return axis / norm


def _limits(joint) -> tuple[float, float]:
    if joint.type == "continuous" or joint.limit is None:
        return (-np.inf, np.inf)
    lo = -np.inf if joint.limit.lower is None else float(joint.limit.lower)
    hi = np.inf if joint.limit.upper is None else float(joint.limit.upper)
    return (lo, hi)


def arm_fields(path_or_xml, base: str, tip: str) -> dict:
    """The keyword arguments of `jaxhydro.Arm` (less the payload) for the chain from `base`
    to `tip` of a URDF; see `jaxhydro.Arm.from_urdf`."""
    tree = _Tree(_parse(path_or_xml))
    tree.check_link("base", base)
    tree.check_link("tip", tip)
    path = tree.path(base, tip)
    for j in path:
        if j.type not in CHAIN_TYPES + ("fixed",):
            raise URDFError(f"joint {j.name!r} on the chain from {base!r} to {tip!r} is {j.type}: "
                            f"the arm takes revolute and continuous joints (fixed ones are merged)")  # fmt: skip
    chain = [j for j in path if j.type in CHAIN_TYPES]
    if not chain:
        raise URDFError(f"the chain from {base!r} to {tip!r} has no revolute or continuous joint")
    origin, rotation, axis, mass, com, inertia = [], [], [], [], [], []
    to_next = np.eye(4)  # the previous chain link's frame (the base's) to the next joint
    for k in path[: path.index(chain[0])]:  # fixed joints between the base and the first chain joint
        to_next = to_next @ _origin(k)
    nexts = chain[1:] + [None]
    for j, following in zip(chain, nexts):
        start = to_next @ _origin(j)
        origin.append(start[:3, 3])
        rotation.append(start[:3, :3])
        axis.append(_unit_axis(j))
        m, c, i = _lumped(tree.bodies(j.child, stop=following))
        mass.append(m)
        com.append(c)
        inertia.append(i)
        # the fixed joints from this link to the next chain joint (or to the tip)
        stop = path.index(following) if following is not None else len(path)
        to_next = np.eye(4)
        for k in path[path.index(j) + 1 : stop]:
            to_next = to_next @ _origin(k)
    return dict(
        **cleaned(joint_origin=origin, joint_rotation=rotation, joint_axis=axis, link_com=com, link_inertia=inertia,
                  tool=to_next[:3, 3]),
        link_mass=np.asarray(mass),
        joint_names=tuple(j.name for j in chain),
        joint_limits=tuple(_limits(j) for j in chain),
        link_names=tuple(j.child for j in chain),
    )
