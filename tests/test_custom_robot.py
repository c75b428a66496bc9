"""One's own robot: reference motions through waypoints and samples, actuator files and
sizing, joint limits, and the CLI's robot options."""

import dataclasses
import json
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro.capacity import capacity
from jaxhydro.cli import main
from jaxhydro.sizing import size_for

DATA = pathlib.Path(__file__).parent / "data"
BRANCHED = dict(path_or_xml=DATA / "branched.urdf", base="base", tip="tool")


def _derivatives_by_autodiff(ref, t):
    """q', q'' and q''' of the reference's q by forward-mode autodiff in t."""
    q = lambda s: ref(s)[0]
    d1 = jax.jacfwd(q)
    d2 = jax.jacfwd(d1)
    return jax.jit(lambda s: (d1(s), d2(s), jax.jacfwd(d2)(s)))(t)


def test_waypoints_interpolate_with_rest_ends_and_continuous_jerk():
    times, points = [0.0, 0.8, 1.5, 2.5], [[0, 0], [0.4, -0.3], [0.1, 0.2], [0.9, 0.5]]
    ref = jh.WaypointReference(times, points)
    for t, p in zip(times, points):
        np.testing.assert_allclose(ref(t + 1e-12)[0] if t < 2.5 else ref(t)[0], p, atol=1e-9)
    for t in (0.0, 2.5, 3.0):  # at rest at both ends and after
        np.testing.assert_allclose(ref(t)[1:3], 0.0, atol=1e-12)
    for t in (0.3, 0.8 - 1e-9, 0.8 + 1e-9, 2.0):  # the returned derivatives are q's
        got = ref(t)[1:]
        for a, b in zip(got, _derivatives_by_autodiff(ref, t)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    for t in times[1:-1]:  # continuous up to q''' across the knots
        left, right = ref(t - 1e-9), ref(t + 1e-9)
        for a, b in zip(left, right):
            np.testing.assert_allclose(a, b, atol=1e-6)
    assert float(ref.end_time) == 2.5


def test_sampled_reference_recovers_a_smooth_motion():
    t = np.linspace(0.0, 2.0, 2001)
    truth = lambda s: (np.sin(2 * s), -np.cos(s))
    noise = np.random.default_rng(0).normal(scale=1e-5, size=(t.size, 2))
    with pytest.warns(UserWarning, match="its speed jumps there"):  # sin(2t) starts at 2 rad/s
        ref = jh.SampledReference(t, np.stack(truth(t), axis=1) + noise)
    inner = jnp.linspace(0.2, 1.8, 41)
    q, qd, qdd, _ = jax.vmap(ref)(inner)
    s = np.asarray(inner)
    np.testing.assert_allclose(q[:, 0], np.sin(2 * s), atol=2e-5)
    np.testing.assert_allclose(qd[:, 0], 2 * np.cos(2 * s), atol=2e-3)
    np.testing.assert_allclose(qdd[:, 1], np.cos(s), atol=5e-2)


def test_sampled_reference_from_csv(tmp_path):
    t = np.linspace(0, 1, 201)
    path = tmp_path / "samples.csv"
    np.savetxt(path, np.column_stack([t, 0.2 * t**2, -t]), delimiter=",", header="t,waist,shoulder", comments="")
    ref = jh.SampledReference.from_csv(path, joint_names=("waist", "shoulder"))
    np.testing.assert_allclose(ref(0.5)[0], [0.05, -0.5], atol=1e-9)
    with pytest.raises(ValueError, match="no joint columns"):
        jh.SampledReference.from_csv(path)


@pytest.mark.parametrize(
    "t, match",
    [
        (np.linspace(0, 1, 5), "t has 5 entries; at least 12"),
        (np.r_[np.linspace(0, 1, 20), 0.5], "t must increase strictly: entry 20"),
        (np.linspace(0, 0.05, 20), "shorter than 2 knot spacings"),
    ],
)
def test_sampled_reference_bad_times(t, match):
    with pytest.raises(ValueError, match=match):
        jh.SampledReference(t, np.zeros((t.size, 2)))


def test_reference_beyond_a_joint_limit_is_refused_by_name():
    arm = jh.Arm.from_urdf(**BRANCHED)
    plant = jh.Plant(arm=arm, actuators=jh.Actuators.uniform(3), gravity=np.array([0.0, 0.0, -9.81]), u_max=10.0)
    ref = jh.WaypointReference([0, 1], [[0, 0, 0], [0.5, 2.4, 0]])  # shoulder's limits: [-2, 2]
    ctl = jh.PISMC.design(plant, ref)
    with pytest.raises(ValueError, match=r"joint 'shoulder' is at 2.00\d* rad at t = 0.\d\d s \(at worst 2.4 rad\), outside its limits \[-2, 2\]"):
        jh.simulate(plant, ctl, ref, t_final=1.5)
    inside = jh.CycloidalReference.within_limits(arm, fraction=0.4)
    np.testing.assert_allclose(inside.q_goal - inside.q_start, [2.4, 1.6, 2.0])


def test_actuator_file(tmp_path):
    names = ("waist", "shoulder", "elbow")
    good = tmp_path / "act.toml"
    good.write_text('Ps = 21e6\nDm = [1e-6, 2e-6, 3e-6]\n[beta_e]\nelbow = 0.7e9\n')
    act = jh.Actuators.from_file(good, names)
    np.testing.assert_allclose(act.Ps, 21e6)
    np.testing.assert_allclose(act.Dm, [1e-6, 2e-6, 3e-6])
    np.testing.assert_allclose(act.beta_e, [1e9, 1e9, 0.7e9])  # the others keep the default
    js = tmp_path / "act.json"
    js.write_text(json.dumps({"Kv": {"waist": 6e-5}}))
    np.testing.assert_allclose(jh.Actuators.from_file(js, names).Kv, [6e-5, 5e-5, 5e-5])
    for text, match in [("Pz = 1", r"unknown actuator symbol\(s\) \['Pz'\]"),
                        ("[Dm]\nknee = 1e-6", r"Dm names unknown joint\(s\) \['knee'\]"),
                        ("Dm = [1e-6]", "Dm lists 1 values; the arm has 3 joints"),
                        ("Ps = -1", "Ps"), ("Ps = ", "not valid TOML")]:  # fmt: skip
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(ValueError, match=match):
            jh.Actuators.from_file(bad, names)


def test_sizing_meets_its_margin():
    """The sized motors give the motion's peak torque within the margin (the capacity check,
    run independently on the sized plant), where the default ones fall short."""
    arm = jh.Arm.from_urdf(**BRANCHED)
    ref = jh.CycloidalReference.within_limits(arm, fraction=0.6, duration=1.0)
    gravity = np.array([0.0, 0.0, -9.81])
    default = jh.Plant(arm=arm, actuators=jh.Actuators.uniform(3, Ps=4e6), gravity=gravity, u_max=10.0)
    assert capacity(default, ref, 1.0).ratio.max() > 1
    sizing = size_for(arm, ref, payload=2.0, margin=0.5, Ps=4e6)
    sized = jh.Plant(arm=jh.Arm.from_urdf(**BRANCHED, payload=2.0), actuators=sizing.actuators, gravity=gravity,
                     u_max=10.0)  # fmt: skip
    ratio = capacity(sized, ref, 1.0).ratio
    assert ratio.max() == pytest.approx(0.5, rel=1e-6)  # the neediest joint sits at the margin
    assert np.all(ratio <= 0.5 + 1e-9)
    assert "shoulder: needs" in sizing.summary()
    with pytest.raises(ValueError, match=r"margin must be in \(0, 1\]"):
        size_for(arm, ref, margin=1.5)


def _cli(args, capsys):
    code = main(args)
    return code, capsys.readouterr()


def test_cli_simulate_a_urdf_arm_on_waypoints(tmp_path, capsys):
    wp = tmp_path / "wp.json"
    wp.write_text(json.dumps({"times": [0, 0.3, 0.6], "waypoints": [[0, 0, 0], [0.1, 0.05, -0.1], [0.2, 0.1, 0]]}))
    out = tmp_path / "run"
    code, cap = _cli(["simulate", "--robot", str(DATA / "branched.urdf"), "--base", "base", "--tip", "tool",
                      "--trajectory", str(wp), "--t-final", "0.8", "--out", str(out)], capsys)  # fmt: skip
    assert code == 0, cap.err
    header = (out / "run.csv").read_text().splitlines()[0].split(",")
    assert header == ["t"] + [f"{k}_{i}" for k in ("q", "q_ref", "u", "pl") for i in (1, 2, 3)]
    data = np.loadtxt(out / "run.csv", delimiter=",", skiprows=1)
    assert data.shape == (801, 13)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["joints"] == ["waist", "shoulder", "elbow"] and summary["status"] == "finished"
    # the run's own error, recomputed from the log
    np.testing.assert_allclose(np.abs(data[:, 1:4] - data[:, 4:7]).max(axis=0), summary["max_error_rad"], rtol=1e-6)
    assert max(summary["max_error_rad"]) < 2e-3


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--base", "base", "--tip", "nowhere"], "tip: no link 'nowhere'"),
        (["--base", "base", "--tip", "finger_left"], "'finger_left_joint' .* is prismatic"),
        ([], "--robot needs --base and --tip"),
    ],
)
def test_cli_robot_bad_input(extra, match, capsys, tmp_path):
    code, cap = _cli(["simulate", "--robot", str(DATA / "branched.urdf"), *extra, "--out", str(tmp_path / "o")],
                     capsys)  # fmt: skip
    assert code == 2 and len(cap.err.strip().splitlines()) == 1
    assert re.search(match, cap.err)


def test_cli_size_margin_is_checked_by_argparse(capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_:
        main(["simulate", "--size-actuators", "2", "--out", str(tmp_path / "o")])
    assert exit_.value.code == 2
    assert re.search(r"--size-actuators: must be a finite number in \(0, 1\]", capsys.readouterr().err)


def test_uncertainty_by_joint_and_link_name():
    """SYMBOL.JOINT varies one joint's entry, link_mass.LINK one link's mass; the rest stay."""
    from jaxhydro.studies import parameters

    arm = jh.Arm.from_urdf(**BRANCHED)
    plant = jh.Plant(arm=arm, actuators=jh.Actuators.uniform(3), gravity=np.array([0.0, 0.0, -9.81]), u_max=10.0)
    spec = {"beta_e.elbow": {"dist": "uniform", "low": 0.5, "high": 0.6, "relative": True},
            "link_mass.forearm": {"dist": "uniform", "low": 3.0, "high": 4.0},
            "beta_e": {"dist": "uniform", "low": 0.9, "high": 1.1, "relative": True}}  # fmt: skip
    u = jh.Uncertainty.from_json(spec)
    values = u.sample(jax.random.key(0), np.arange(8), plant)
    assert values["beta_e.elbow"].shape == (8,) and np.all((values["beta_e.elbow"] >= 5e8) & (values["beta_e.elbow"] <= 6e8))
    one = parameters.apply(plant, {k: v[0] for k, v in values.items()})
    np.testing.assert_allclose(one.actuators.beta_e[:2], values["beta_e"][0, :2])  # the shared factor
    assert float(one.actuators.beta_e[2]) == pytest.approx(values["beta_e.elbow"][0])  # the joint's own
    np.testing.assert_allclose(one.arm.link_mass, [6.0, 6.2, values["link_mass.forearm"][0]])
    assert float(parameters.nominal(plant, "link_mass.forearm")) == pytest.approx(3.3)
    for name, match in [("beta_e.knee", "the arm has no joint 'knee'"), ("link_mass.hand", "the arm has no link 'hand'"),
                        ("payload.elbow", "payload has no value per joint")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            parameters.check_plant(plant, [name])
    with pytest.raises(ValueError, match="link_mass.LINK needs a URDF arm"):
        parameters.check_plant(jh.default_plant(), ["link_mass.upper"])


@pytest.mark.parametrize("verb", ["reproduce", "simulate", "montecarlo", "tune"])
def test_every_verb_takes_the_robot_options(verb, capsys, tmp_path):
    """Each verb reads the robot options through the one setup: a bad one is the same line."""
    extra = ["--samples", "4"] if verb == "montecarlo" else []
    bad = tmp_path / "bad.toml"
    bad.write_text("[Dm]\nknee = 1e-6\n")
    code, cap = _cli([verb, "--robot", str(DATA / "branched.urdf"), "--base", "base", "--tip", "tool",
                      "--actuators", str(bad), *extra, "--out", str(tmp_path / "o")], capsys)  # fmt: skip
    assert code == 2
    assert cap.err.strip() == (f"jaxhydro {verb}: --actuators {bad}: Dm names unknown joint(s) ['knee']; "
                               "the arm's joints: ['waist', 'shoulder', 'elbow']")  # fmt: skip


def test_bad_files_name_themselves(tmp_path):
    broken = tmp_path / "broken.urdf"
    broken.write_text((DATA / "branched.urdf").read_text().replace("</robot>", ""))
    with pytest.raises(ValueError, match="not well-formed XML"):
        jh.Arm.from_urdf(broken, "base", "tool")
    with pytest.raises(ValueError, match="root element is <robot>, got <sdf>"):
        jh.Arm.from_urdf("<sdf/>", "a", "b")
    bad = tmp_path / "act.toml"
    bad.write_text("[Dm]\nwaist = [1, 2]\n")
    with pytest.raises(ValueError, match=r"Dm.waist must be a number, got \[1, 2\]"):
        jh.Actuators.from_file(bad, ("waist", "shoulder", "elbow"))
    with pytest.raises(ValueError, match="waypoints must be a \\(3, N\\) array"):
        jh.WaypointReference([0, 1, 2], [[0, 0], [1], [2, 2]])
    with pytest.raises(ValueError, match="samples: no file at"):
        jh.SampledReference.from_csv(tmp_path / "none.csv")


def test_time_scaled_motions_and_the_faster_condition():
    """time_scaled(f) is q(t / f) with its derivatives; a tuning's "faster" condition uses it
    for any motion that has it."""
    from jaxhydro.studies.tuning.evaluation import unseen_conditions

    ref = jh.WaypointReference([0.0, 0.8, 2.0], [[0.0, 0.1], [0.5, -0.2], [0.3, 0.4]])
    fast = ref.time_scaled(0.9)
    for t in (0.3, 1.1, 1.7):
        for p, (a, b) in enumerate(zip(fast(t), ref(t / 0.9))):
            np.testing.assert_allclose(a, np.asarray(b) / 0.9**p, rtol=1e-12, atol=1e-12)
    assert float(fast.end_time) == pytest.approx(1.8)
    conditions = unseen_conditions(ref, jh.Uncertainty.paper_default())
    assert float(conditions["faster"][1].end_time) == pytest.approx(1.8)
    cycloid = jh.CycloidalReference([0.0], [1.0], 2.0).time_scaled(0.5)
    assert float(cycloid.duration) == 1.0


def test_within_limits_with_one_sided_limits():
    arm = jh.Arm.planar([0.5, 0.4], [1.0, 1.0])
    arm = dataclasses.replace(arm, joint_limits=[(-np.inf, -4.0), (1.0, np.inf)])
    ref = jh.CycloidalReference.within_limits(arm, fraction=0.5)
    np.testing.assert_allclose(ref.q_start, [-4.0 - 1.5 * np.pi, 1.0 + 0.5 * np.pi])
    np.testing.assert_allclose(ref.q_goal, [-4.0 - 0.5 * np.pi, 1.0 + 1.5 * np.pi])
