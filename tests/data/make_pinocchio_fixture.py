"""Write pinocchio_fixture.json: Pinocchio's M, g and RNEA on the URDFs of this folder.

Run from the repository root with Pinocchio installed (`pip install pin`; a tool of this
script, not a dependency of jaxhydro):

    python tests/data/make_pinocchio_fixture.py

Each case names a URDF, its root link (the arm's base), the chain's joints (base to tip) and the tip link. Every other joint
is locked at 0 (`buildReducedModel`), the payload is a point mass at the tip frame's origin,
gravity is -9.81 along the root's z. jaxhydro is not imported: the fixture is independent of
the code it checks (tests/test_arm_urdf.py).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pinocchio as pin

HERE = pathlib.Path(__file__).parent
CASES = {
    "rotated_chain": ("rotated_chain.urdf", "base", ["j1", "j2", "j3", "j4"], "tool"),
    "branched": ("branched.urdf", "base", ["waist", "shoulder", "elbow"], "tool"),
    "wall_mounted": ("wall_mounted.urdf", "world", ["j1", "j2"], "tip"),  # a fixed, tilted mount first
    "six_dof": ("six_dof.urdf", "base_link", [f"{n}_joint" for n in ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1",
                                                        "wrist_2", "wrist_3")], "tool0"),
}  # fmt: skip
PAYLOAD = 1.7  # kg, the second configuration of each case


def _reduced(path: pathlib.Path, chain: list[str], tip: str, payload: float):
    model = pin.buildModelFromUrdf(str(path))
    lock = [model.getJointId(n) for n in model.names[1:] if n not in chain]
    model = pin.buildReducedModel(model, lock, pin.neutral(model)) if lock else model
    frame = model.frames[model.getFrameId(tip)]
    if payload:  # a point mass at the tip frame's origin, on the joint the frame hangs from
        model.appendBodyToJoint(frame.parentJoint, pin.Inertia(payload, np.zeros(3), np.zeros((3, 3))),
                                frame.placement)  # fmt: skip
    model.gravity.linear = np.array([0.0, 0.0, -9.81])
    return model


def _config(model, chain, q):
    """Pinocchio's configuration vector for joint angles q (continuous joints: cos, sin)."""
    out = pin.neutral(model)
    for name, angle in zip(chain, q):
        joint = model.joints[model.getJointId(name)]
        out[joint.idx_q : joint.idx_q + joint.nq] = [np.cos(angle), np.sin(angle)] if joint.nq == 2 else [angle]
    return out


def main() -> None:
    rng = np.random.default_rng(0)
    cases = {}
    for key, (urdf, base, chain, tip) in CASES.items():
        rows = []
        for payload in (0.0, PAYLOAD):
            model = _reduced(HERE / urdf, chain, tip, payload)
            data = model.createData()
            order = [model.joints[model.getJointId(n)].idx_v for n in chain]
            assert order == sorted(order), "the chain's joints must come in tree order"
            q, qd, qdd = rng.uniform(-1.2, 1.2, (3, len(chain)))
            qp = _config(model, chain, q)
            m = pin.crba(model, data, qp)
            m = np.triu(m) + np.triu(m, 1).T
            rows.append(dict(
                payload=payload, q=q.tolist(), qd=qd.tolist(), qdd=qdd.tolist(), mass_matrix=m.tolist(),
                gravity=pin.computeGeneralizedGravity(model, data, qp).tolist(),
                rnea=pin.rnea(model, data, qp, qd, qdd).tolist(),
            ))  # fmt: skip
        cases[key] = dict(urdf=urdf, base=base, tip=tip, joints=chain, configurations=rows)
    doc = dict(generator="tests/data/make_pinocchio_fixture.py", pinocchio=pin.__version__, cases=cases)
    (HERE / "pinocchio_fixture.json").write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
