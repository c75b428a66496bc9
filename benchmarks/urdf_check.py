"""`Arm.from_urdf` on real robot descriptions, against Pinocchio, and the default loop on them.

For each robot of example-robot-data (not in this repository: `pip install pin
example-robot-data`, tools of this script only): the chain from a base to a tip link, every
other joint locked at 0; M, g and RNEA at random states against Pinocchio's reduced model
(relative max error); then the default actuators and default PISMC gains on a cycloid across
the middle 40 % of each joint's range in 3 s (joints without limits: [-pi, pi]), the max
tracking error per joint, chattering, and the capacity check where the actuators fall short;
where a joint's range exceeds [-pi, pi] (a UR5's +-2 pi), also the motion across 40 % of the
range clipped to [-pi, pi]; where the default actuators fall short, also with actuators sized
for the motion (`Actuators.sized_for`, margin 0.6).

    python -m benchmarks.urdf_check    # writes benchmarks/results/urdf_check.json
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

ROBOTS = {  # name: (URDF under example-robot-data's robots/, base, tip, what it is)
    "ur5": ("ur_description/urdf/ur5_robot.urdf", "base_link", "tool0", "industrial 6-DOF arm"),
    "panda": ("panda_description/urdf/panda.urdf", "panda_link0", "panda_link8",
              "7-DOF arm, gripper fingers locked"),
    "hyq_leg": ("hyq_description/robots/hyq_no_sensors.urdf", "trunk", "lf_foot",
                "hydraulic quadruped's front-left leg (3 joints), the other legs locked"),
    "kinova": ("kinova_description/robots/kinova.urdf", "j2s6s200_link_base", "j2s6s200_end_effector",
               "6-DOF arm with continuous joints, gripper fingers locked"),
}  # fmt: skip


def _robots_dir() -> pathlib.Path:
    """The robots/ folder the example-robot-data wheel installs (data only, no Python module)."""
    from importlib.metadata import distribution

    dist = distribution("example-robot-data")
    urdf = next(f for f in dist.files if str(f).endswith("ur5_robot.urdf"))
    return pathlib.Path(dist.locate_file(urdf)).resolve().parents[2]


def _pinocchio(path, arm, rng):
    import pinocchio as pin

    model = pin.buildModelFromUrdf(str(path))
    lock = [model.getJointId(n) for n in model.names[1:] if n not in arm.joint_names]
    model = pin.buildReducedModel(model, lock, pin.neutral(model))
    model.gravity.linear = np.array([0.0, 0.0, -9.81])
    data = model.createData()
    q, qd, qdd = rng.uniform(-1.5, 1.5, (3, arm.n_joints))
    config = pin.neutral(model)
    for name, angle in zip(arm.joint_names, q):
        j = model.joints[model.getJointId(name)]
        config[j.idx_q : j.idx_q + j.nq] = [np.cos(angle), np.sin(angle)] if j.nq == 2 else [angle]
    m = pin.crba(model, data, config)
    m = np.triu(m) + np.triu(m, 1).T
    return (q, qd, qdd), m, pin.computeGeneralizedGravity(model, data, config), pin.rnea(model, data, config, qd, qdd)


def check(name: str, rel: str, base: str, tip: str, rng) -> dict:
    import jax.numpy as jnp

    import jaxhydro as jh
    from jaxhydro import arm as arm_lib
    from jaxhydro.capacity import capacity

    path = _robots_dir() / rel
    arm = jh.Arm.from_urdf(path, base, tip)
    g = jnp.array([0.0, 0.0, -9.81])
    worst = dict(mass_matrix=0.0, gravity=0.0, rnea=0.0)
    for _ in range(5):
        (q, qd, qdd), m, grav, tau = _pinocchio(path, arm, rng)
        ours = dict(mass_matrix=arm_lib.mass_matrix(arm, jnp.asarray(q)), gravity=arm_lib.gravity_torque(arm, q, g),
                    rnea=arm_lib.inverse_dynamics(arm, q, qd, qdd, g))  # fmt: skip
        for k, ref in dict(mass_matrix=m, gravity=grav, rnea=tau).items():
            err = np.abs(np.asarray(ours[k]) - ref).max() / np.abs(ref).max()
            worst[k] = max(worst[k], float(err))
    plant = jh.Plant(arm=arm, actuators=jh.Actuators.uniform(arm.n_joints), gravity=np.array([0.0, 0.0, -9.81]),
                     u_max=10.0)  # fmt: skip
    ref = jh.CycloidalReference.within_limits(arm, fraction=0.4, duration=3.0)
    out = dict(n_joints=arm.n_joints, joints=list(arm.joint_names), relative_error_vs_pinocchio=worst)
    ratio = capacity(plant, ref, 3.0).ratio
    out["capacity_ratio"] = ratio.tolist()
    if ratio.max() > 1:
        out["tracking"] = "the default actuators cannot give the torque the motion needs (capacity_ratio > 1)"
        sized = jh.Plant(arm=arm, actuators=jh.Actuators.sized_for(arm, ref, margin=0.6), gravity=plant.gravity,
                         u_max=10.0)  # fmt: skip
        out["sized_actuators"] = dict(Dm=np.asarray(sized.actuators.Dm).tolist(), **_track(sized, ref))
        return out
    out.update(_track(plant, ref))
    if any(lo < -np.pi or hi > np.pi for lo, hi in arm.joint_limits):  # the same within [-pi, pi]
        clipped = dataclasses.replace(arm, joint_limits=[(max(lo, -np.pi), min(hi, np.pi)) for lo, hi in arm.joint_limits])
        ref = jh.CycloidalReference.within_limits(clipped, fraction=0.4, duration=3.0)
        out["ranges_clipped_to_pi"] = _track(plant, ref)
    return out


def _track(plant, ref) -> dict:
    import jaxhydro as jh

    result = jh.simulate(plant, jh.PISMC.design(plant, ref), ref, t_final=3.0)
    return dict(motion_rad=np.asarray(ref.q_goal - ref.q_start).tolist(), status=int(result.status),
                max_error_mrad=(1e3 * np.asarray(result.summary.max_error)).tolist(),
                chattering=np.asarray(result.summary.chattering).tolist())  # fmt: skip


def main() -> None:
    from importlib.metadata import version

    import pinocchio

    from .common import machine

    rng = np.random.default_rng(0)
    results = {}
    for name, (rel, base, tip, what) in ROBOTS.items():
        results[name] = dict(urdf=rel, base=base, tip=tip, what=what, **check(name, rel, base, tip, rng))
        r = results[name]
        print(f"{name}: {r['n_joints']} joints, vs Pinocchio {max(r['relative_error_vs_pinocchio'].values()):.1e}, "
              + (f"max error {np.round(r['max_error_mrad'], 3).tolist()} mrad, chattering {any(r['chattering'])}"
                 if "max_error_mrad" in r else r["tracking"])
              + (f"; sized actuators: {np.round(r['sized_actuators']['max_error_mrad'], 3).tolist()} mrad, chattering "
                 f"{any(r['sized_actuators']['chattering'])}" if "sized_actuators" in r else "")
              + (f"; ranges clipped to +-pi: {np.round(r['ranges_clipped_to_pi']['max_error_mrad'], 3).tolist()} mrad, "
                 f"chattering {any(r['ranges_clipped_to_pi']['chattering'])}" if "ranges_clipped_to_pi" in r else ""))  # fmt: skip
    doc = dict(machine=machine(), pinocchio=pinocchio.__version__, example_robot_data=version("example-robot-data"),
               robots=results)  # fmt: skip
    out = pathlib.Path(__file__).parent / "results" / "urdf_check.json"
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"written to {out}")


if __name__ == "__main__":
    main()
