"""Arms from URDF, planar and DH descriptions, held to Pinocchio and to independent kinematics."""

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro import arm as arm_lib
from jaxhydro.urdf import URDFError

DATA = pathlib.Path(__file__).parent / "data"
FIXTURE = json.loads((DATA / "pinocchio_fixture.json").read_text())
G = jnp.array([0.0, 0.0, -9.81])


def _rel(a, b):
    b = np.asarray(b)
    return np.abs(np.asarray(a) - b).max() / max(np.abs(b).max(), 1e-300)


@jax.jit
def _dynamics(arm, q, qd, qdd):
    return (arm_lib.mass_matrix(arm, q), arm_lib.gravity_torque(arm, q, G),
            arm_lib.inverse_dynamics(arm, q, qd, qdd, G))  # fmt: skip


@pytest.mark.parametrize("case", sorted(FIXTURE["cases"]))
def test_dynamics_match_pinocchio(case):
    """M, g and the inverse dynamics of the chain (off-chain joints locked, their subtrees
    lumped) equal Pinocchio's reduced model at 1e-10, with and without a payload."""
    c = FIXTURE["cases"][case]
    for row in c["configurations"]:
        arm = jh.Arm.from_urdf(DATA / c["urdf"], c["base"], c["tip"], payload=row["payload"])
        assert list(arm.joint_names) == c["joints"]
        q, qd, qdd = (jnp.asarray(row[k]) for k in ("q", "qd", "qdd"))
        m, g, tau = _dynamics(arm, q, qd, qdd)
        assert _rel(m, row["mass_matrix"]) < 1e-10
        assert _rel(g, row["gravity"]) < 1e-10
        assert _rel(tau, row["rnea"]) < 1e-10
    if case == "branched":  # the independent energy construction of M agrees on the locked tree
        assert _rel(arm_lib.mass_matrix_from_energy(arm, q), row["mass_matrix"]) < 1e-10


def test_names_limits_and_text_input():
    path = DATA / "rotated_chain.urdf"
    arm = jh.Arm.from_urdf(path, "base", "tool")
    assert arm.joint_names == ("j1", "j2", "j3", "j4")
    assert arm.link_names == ("l1", "l2", "l3", "l4")
    assert arm.joint_limits[0] == (-2.5, 2.5) and arm.joint_limits[2] == (-np.inf, np.inf)  # j3 is continuous
    np.testing.assert_allclose(np.linalg.norm(arm.joint_axis, axis=1), 1.0, rtol=1e-15)
    from_text = jh.Arm.from_urdf(path.read_text(), "base", "tool")
    for a, b in zip(jax.tree_util.tree_leaves(arm), jax.tree_util.tree_leaves(from_text)):
        np.testing.assert_array_equal(a, b)
    # the fixed flange is merged into l1: its 0.5 kg counts there
    assert arm.link_mass[0] == pytest.approx(4.5)


def test_locked_subtrees_are_lumped():
    """The branched tree's side branch and gripper fingers ride on their chain links; the
    arm on the base that the chain does not use counts nowhere."""
    arm = jh.Arm.from_urdf(DATA / "branched.urdf", "base", "tool")
    np.testing.assert_allclose(arm.link_mass, [6.0, 4.0 + 1.5 + 0.7, 2.5 + 0.6 + 0.1 + 0.1])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(base="nowhere", tip="tool"), "base: no link 'nowhere'"),
        (dict(base="base", tip="nowhere"), "tip: no link 'nowhere'"),
        (dict(base="palm", tip="upper"), "does not hang below base 'palm'"),
        (dict(base="base", tip="finger_left"), "joint 'finger_left_joint' .* is prismatic"),
        (dict(base="palm", tip="tool"), "has no revolute or continuous joint"),
    ],
)
def test_bad_chains_are_named(kwargs, match):
    with pytest.raises(URDFError, match=match):
        jh.Arm.from_urdf(DATA / "branched.urdf", **kwargs)


def test_bad_sources_are_named():
    with pytest.raises(URDFError, match="no URDF file at"):
        jh.Arm.from_urdf(DATA / "missing.urdf", "a", "b")
    with pytest.raises(URDFError, match="not well-formed XML"):
        jh.Arm.from_urdf("<robot name='x'><link name='a'/><joint", "a", "b")


def _planar_urdf(lengths, masses, inertias) -> str:
    links, joints = ['<link name="base"/>'], []
    for i, (length, m, inertia) in enumerate(zip(lengths, masses, inertias)):
        links.append(f'<link name="l{i}"><inertial><origin xyz="{length / 2} 0 0"/><mass value="{m}"/>'
                     f'<inertia ixx="0" ixy="0" ixz="0" iyy="{inertia}" iyz="0" izz="{inertia}"/></inertial></link>')  # fmt: skip
        parent, x = ("base", 0.0) if i == 0 else (f"l{i - 1}", lengths[i - 1])
        joints.append(f'<joint name="j{i}" type="continuous"><parent link="{parent}"/><child link="l{i}"/>'
                      f'<origin xyz="{x} 0 0"/><axis xyz="0 -1 0"/></joint>')  # fmt: skip
    links.append('<link name="tip"/>')
    joints.append(f'<joint name="t" type="fixed"><parent link="l{len(lengths) - 1}"/><child link="tip"/>'
                  f'<origin xyz="{lengths[-1]} 0 0"/></joint>')  # fmt: skip
    return "<robot name='planar'>" + "".join(links + joints) + "</robot>"


def test_planar_equals_its_urdf():
    lengths, masses = [0.9, 0.6, 0.3], [12.0, 6.0, 2.0]
    arm = jh.Arm.planar(lengths, masses, payload=1.0)
    inertias = [m * length**2 / 12 for m, length in zip(masses, lengths)]
    ref = jh.Arm.from_urdf(_planar_urdf(lengths, masses, inertias), "base", "tip", payload=1.0)
    q = jnp.array([0.3, -0.7, 1.1])
    assert _rel(arm_lib.mass_matrix(arm, q), arm_lib.mass_matrix(ref, q)) < 1e-14
    assert _rel(arm_lib.gravity_torque(arm, q, G), arm_lib.gravity_torque(ref, q, G)) < 1e-14
    # the tool of a planar chain: sum of l_i (cos, sin) of the accumulated angles in x-z
    angles = np.cumsum(np.asarray(q))
    expect = [np.sum(np.asarray(lengths) * np.cos(angles)), 0.0, np.sum(np.asarray(lengths) * np.sin(angles))]
    np.testing.assert_allclose(arm_lib.tool_position(arm, q), expect, atol=1e-14)


UR5_DH = np.array([  # d, theta, a, alpha (the UR5's standard DH table)
    [0.089159, 0, 0, np.pi / 2], [0, 0, -0.425, 0], [0, 0, -0.39225, 0],
    [0.10915, 0, 0, np.pi / 2], [0.09465, 0, 0, -np.pi / 2], [0.0823, 0, 0, 0],
])  # fmt: skip


def _dh_tool(table, q, modified=False):
    """The tool (last DH frame's origin) by the product of the DH transforms, in NumPy."""

    def rz(t):
        return np.array([[np.cos(t), -np.sin(t), 0, 0], [np.sin(t), np.cos(t), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])

    def rx(t):
        return np.array([[1, 0, 0, 0], [0, np.cos(t), -np.sin(t), 0], [0, np.sin(t), np.cos(t), 0], [0, 0, 0, 1]])

    def tr(x, z):
        out = np.eye(4)
        out[0, 3], out[2, 3] = x, z
        return out

    t = np.eye(4)
    for (d, theta, a, alpha), qi in zip(table, q):
        if modified:
            t = t @ rx(alpha) @ tr(a, 0) @ rz(theta + qi) @ tr(0, d)
        else:
            t = t @ rz(theta + qi) @ tr(0, d) @ tr(a, 0) @ rx(alpha)
    return t[:3, 3]


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_dh_kinematics(convention):
    rng = np.random.default_rng(1)
    table = UR5_DH.copy()
    table[:, 1] = rng.uniform(-1, 1, 6)  # theta offsets
    arm = jh.Arm.from_dh(table, np.ones(6), convention=convention)
    for q in rng.uniform(-2, 2, (3, 6)):
        np.testing.assert_allclose(arm_lib.tool_position(arm, jnp.asarray(q)),
                                   _dh_tool(table, q, convention == "modified"), atol=1e-14)  # fmt: skip


def test_dh_equals_the_six_dof_urdf():
    """tests/data/six_dof.urdf is the UR5's standard DH chain with inertials given in the DH
    frames: from_dh of the same table and inertials is the same arm."""
    masses = [3.7, 8.393, 2.275, 1.219, 1.219, 0.1879]
    coms = [(0, -0.02561, 0.00193), (0.2125, 0, 0.11336), (0.15, 0, 0.0265), (0, -0.0018, 0.01634),
            (0, 0.0018, 0.01634), (0, 0, -0.001159)]  # fmt: skip
    inertias = [np.diag(i) for i in [(0.0103, 0.0103, 0.0067), (0.1339, 0.1339, 0.0151), (0.0312, 0.0312, 0.004),
                                     (0.0026, 0.0026, 0.0022), (0.0026, 0.0026, 0.0022), (1e-4, 1e-4, 1e-4)]]  # fmt: skip
    arm = jh.Arm.from_dh(UR5_DH, masses, coms=coms, inertias=inertias)
    ref = jh.Arm.from_urdf(DATA / "six_dof.urdf", "base_link", "tool0")
    q = jnp.asarray(np.random.default_rng(2).uniform(-2, 2, 6))
    assert _rel(arm_lib.mass_matrix(arm, q), arm_lib.mass_matrix(ref, q)) < 1e-10
    assert _rel(arm_lib.gravity_torque(arm, q, G), arm_lib.gravity_torque(ref, q, G)) < 1e-10
    np.testing.assert_allclose(arm_lib.tool_position(arm, q), arm_lib.tool_position(ref, q), atol=1e-10)


def test_arm_metadata_checks():
    arm = jh.anthropomorphic_arm()
    fields = {k: getattr(arm, k) for k in ("joint_origin", "joint_rotation", "joint_axis", "link_mass", "link_com",
                                           "link_inertia", "tool", "payload")}  # fmt: skip
    with pytest.raises(ValueError, match="joint_names must have one entry per joint"):
        jh.Arm(**fields, joint_names=["a", "b"])
    with pytest.raises(ValueError, match="lower 1.0 > upper 0.0"):
        jh.Arm(**fields, joint_limits=[(0, 1), (1, 0), (0, 1)])
    assert jh.Arm(**fields).names == ("joint_1", "joint_2", "joint_3")
