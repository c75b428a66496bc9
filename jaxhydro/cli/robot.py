"""The options that bring one's own robot to a verb: a URDF arm, an actuator file, a motion.

`add_robot` adds the option group; `setup(args)` gives the nominal plant and the reference
the verb designs and runs on: the default arm and the paper's motion without them. Every
file is read and checked here, before anything compiles, and a problem is one line naming
the option.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

PLANT_OPTIONS = ("robot", "actuators", "size_actuators")  # what makes the plant other than the default
OPTIONS = (*PLANT_OPTIONS, "trajectory")


def chosen(args, names=OPTIONS) -> bool:
    """Whether any of the robot options `names` was given."""
    return any(getattr(args, name) is not None for name in names)


def add_robot(p) -> None:
    g = p.add_argument_group("your own robot", "an arm from a URDF, its actuators and its motion (docs/guides/"
                             "your-robot.md); left out: the default 3-DOF arm and the paper's motion")  # fmt: skip
    g.add_argument("--robot", metavar="ROBOT.urdf", help="the arm: the revolute chain of this URDF from --base to --tip")
    g.add_argument("--base", metavar="LINK", help="with --robot: the link the arm stands on (its frame is the world)")
    g.add_argument("--tip", metavar="LINK", help="with --robot: the link whose origin is the tool point")
    g.add_argument("--actuators", metavar="ACT.toml",
                   help="actuator file (TOML or JSON): docs/model.md symbols, a number for every joint or a table "
                   "by joint name; the rest keep their defaults")  # fmt: skip
    g.add_argument("--size-actuators", type=_margin, metavar="MARGIN",
                   help="enlarge each motor's displacement D_m (and the valve's w where the flow needs it) so that the "
                   "motion's peak torque, at the heaviest payload the verb runs, stays within MARGIN x D_m P_s, in (0, 1], "
                   "starting from --actuators' values; prints what it chose")  # fmt: skip
    g.add_argument("--trajectory", metavar="FILE",
                   help='the motion: waypoints.json ({"times": [s...], "waypoints": [[rad per joint]...]}), a '
                   'cycloid.json ({"q_start": [...], "q_goal": [...], "duration": s}) or samples.csv (columns t, '
                   "q_1..q_N or the joint names; smoothed by a quintic spline); default: the paper's motion on the "
                   "default arm, a cycloid over the middle 40 %% of each joint's range in 3 s on a URDF arm")  # fmt: skip


def _margin(text: str) -> float:
    from .options import number

    return number(float, lo=0.0, hi=1.0, lo_open=True, name="margin")(text)


def _arm(args):
    from .. import Arm, anthropomorphic_arm

    if args.robot is None:
        for flag in ("base", "tip"):
            if getattr(args, flag) is not None:
                raise ValueError(f"--{flag} needs --robot ROBOT.urdf")
        return anthropomorphic_arm()
    missing = [f"--{f}" for f in ("base", "tip") if getattr(args, f) is None]
    if missing:
        raise ValueError(f"--robot needs {' and '.join(missing)} LINK (the chain's first and last link)")
    if not pathlib.Path(args.robot).is_file():
        raise ValueError(f"--robot {args.robot}: no such file")
    try:
        return Arm.from_urdf(args.robot, args.base, args.tip)
    except ValueError as exc:
        raise ValueError(f"--robot {args.robot}: {str(exc).removeprefix('path_or_xml: ')}") from None


def read_trajectory(path, arm):
    """The reference motion in a trajectory file (see `add_robot`'s --trajectory).

    Arguments:
        path: a .json (waypoints or cycloid) or .csv (samples) file.
        arm: the arm it is for (joint names for CSV columns and the joint count).

    Returns:
        A `WaypointReference`, `CycloidalReference` or `SampledReference`.

    Raises:
        ValueError: a missing or unreadable file, or a motion that does not fit the arm.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"--trajectory: no file at {str(path)!r}")
    try:
        ref = _motion(path, arm)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--trajectory {path}: {exc}") from None
    if ref.n_joints != arm.n_joints:
        raise ValueError(f"--trajectory {path}: {ref.n_joints} joints, the arm has {arm.n_joints}")
    return ref


def _motion(path: pathlib.Path, arm):
    from .. import CycloidalReference, SampledReference, WaypointReference

    if path.suffix == ".csv":
        return SampledReference.from_csv(path, joint_names=arm.joint_names)
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"not valid JSON ({exc})") from None
    keys = set(doc) if isinstance(doc, dict) else set()
    if keys == {"times", "waypoints"}:
        return WaypointReference(doc["times"], doc["waypoints"])
    if keys == {"q_start", "q_goal", "duration"}:
        return CycloidalReference(**doc)
    raise ValueError(f'expected {{"times", "waypoints"}} or {{"q_start", "q_goal", "duration"}}, got keys {sorted(keys)}')


def heaviest_payload(uncertainty) -> float:
    """The largest payload an uncertainty spec draws (kg; the paper's box: 10), what
    --size-actuators sizes a study's actuators for."""
    from ..studies.uncertainty import Uncertainty

    dist = (uncertainty or Uncertainty.paper_default()).dists.get("payload")
    return 0.0 if dist is None or dist.relative else float(np.max(dist.support()[1]))


def setup(args, payload: float = 0.0):
    """The nominal plant and the reference motion of the parsed robot options.

    Arguments:
        args: the parsed command line (a verb with `add_robot`).
        payload: the payload --size-actuators sizes for, kg (the heaviest the verb runs).

    Returns:
        (plant, reference): a `jaxhydro.Plant` without payload and the motion.

    Raises:
        ValueError: one line naming the option and what is wrong.
    """
    from .. import Actuators, CycloidalReference, Plant, default_plant
    from ..arm import GRAVITY
    from ..reproduce import PAPER_MOTION
    from ..sizing import read_symbols, size_for

    arm = _arm(args)
    if args.trajectory is not None:
        reference = read_trajectory(args.trajectory, arm)
    elif args.robot is None:
        reference = CycloidalReference(**PAPER_MOTION)
    else:
        reference = CycloidalReference.within_limits(arm, fraction=0.4, duration=3.0)
    if not chosen(args, PLANT_OPTIONS):
        return default_plant(), reference
    try:
        symbols = {} if args.actuators is None else read_symbols(args.actuators, arm.names)
        actuators = Actuators.uniform(arm.n_joints, **symbols)
    except ValueError as exc:
        raise ValueError(f"--actuators {args.actuators}: {str(exc).removeprefix(f'{args.actuators}: ')}") from None
    if args.size_actuators is not None:
        sizing = size_for(arm, reference, payload=payload, margin=args.size_actuators, **symbols)
        print(sizing.summary())
        actuators = sizing.actuators
    gravity = np.array([0.0, 0.0, -GRAVITY])
    return Plant(arm=arm, actuators=actuators, gravity=gravity, u_max=10.0), reference
