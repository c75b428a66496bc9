"""Uncertainty descriptions, sampling and the parameters they vary (no rollouts)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro.rollout.results import Acc, chattering
from jaxhydro.studies import LogNormal, Normal, Uncertainty, Uniform, parameters

SPEC = {
    "payload": {"dist": "uniform", "low": 0, "high": 10},
    "beta_e": {"dist": "uniform", "low": 0.9, "high": 1.1, "relative": True},
    "Kt": {"dist": "normal", "mean": 1.0, "std": 0.05, "relative": True, "per_joint": True},
}


def test_json_round_trip_and_python_form_agree():
    a = Uncertainty.from_json(SPEC)
    b = Uncertainty(payload=Uniform(0, 10), beta_e=Uniform(0.9, 1.1, relative=True),
                    Kt=Normal(1.0, 0.05, relative=True, per_joint=True))  # fmt: skip
    assert a == b
    assert Uncertainty.from_json(a.to_json()) == a
    import json

    assert Uncertainty.from_json(json.dumps(SPEC)) == a


def test_samples_are_by_index_reproducible_and_scaled(plant0):
    unc = Uncertainty.from_json(SPEC)
    key = jax.random.PRNGKey(7)
    whole = unc.sample(key, np.arange(10), plant0)
    tail = unc.sample(key, np.arange(5, 10), plant0)
    again = unc.sample(jax.random.PRNGKey(7), np.arange(10), plant0)
    other = unc.sample(jax.random.PRNGKey(8), np.arange(10), plant0)
    for n in whole:
        np.testing.assert_array_equal(whole[n][5:], tail[n])  # a sample does not depend on its chunk
        np.testing.assert_array_equal(whole[n], again[n])
        assert not np.array_equal(whole[n], other[n])
    assert whole["payload"].shape == (10,) and whole["beta_e"].shape == (10, 3) and whole["Kt"].shape == (10, 3)
    # a shared relative draw: one factor on every joint's nominal
    f = whole["beta_e"] / np.asarray(plant0.actuators.beta_e)
    np.testing.assert_allclose(f, f[:, :1] * np.ones(3), rtol=1e-15)
    assert np.all((f >= 0.9) & (f <= 1.1))
    # per joint: the joints differ
    assert np.all(np.ptp(whole["Kt"], axis=1) > 0)
    draws = unc.draws(key, np.arange(10), plant0)
    back = unc.draws_of(whole, plant0)
    for n in draws:
        np.testing.assert_allclose(back[n], draws[n], rtol=1e-14)


@pytest.mark.parametrize(
    "dist, mean, std",
    [(Uniform(2.0, 5.0), 3.5, 3.0 / np.sqrt(12)), (Normal(1.0, 0.2), 1.0, 0.2),
     (LogNormal(2.0, 0.3), 2.0 * np.exp(0.045), None)],
)  # fmt: skip
def test_distribution_moments(dist, mean, std):
    x = np.asarray(dist.draw(jax.random.PRNGKey(0), (200_000,)))
    std = dist.spread() if std is None else std
    assert abs(x.mean() - mean) < 5 * std / np.sqrt(x.size)
    assert abs(x.std() - std) < 0.01 * std
    lo, hi = dist.support()
    assert lo < mean < hi


def test_apply_matches_default_plant_overrides(plant0):
    values = {"m2": 14.0, "l3": 0.55, "payload": 3.0, "beta_e": np.array([0.8e9, 0.9e9, 1.0e9]), "U_max": 8.0,
              "g": 9.0}  # fmt: skip
    built = parameters.apply(plant0, values)
    expect = jh.default_plant(payload=3.0, m2=14.0, l3=0.55, beta_e=values["beta_e"], U_max=8.0, g=9.0)
    for a, b in zip(jax.tree_util.tree_leaves(built), jax.tree_util.tree_leaves(expect)):
        np.testing.assert_allclose(a, b, rtol=1e-15)
    ideal_loop = [n for n, p in parameters.PARAMETERS.items() if p.kind not in parameters.PER_JOINT_KINDS[1:]]
    for name in ideal_loop:  # nominal values put back change nothing (the real loop's: tests/test_real_loop.py)
        same = parameters.apply(plant0, {name: parameters.nominal(plant0, name)})
        for a, b in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(plant0)):
            np.testing.assert_allclose(a, b, rtol=1e-15)
    # vmapped: a batch of plants
    batch = jax.vmap(lambda m: parameters.apply(plant0, {"m2": m}))(jnp.array([10.0, 12.0]))
    assert batch.arm.link_mass.shape == (2, 3)


@pytest.mark.parametrize(
    "spec, match",
    [({"mass": {"dist": "uniform", "low": 0, "high": 1}}, "unknown plant parameter 'mass'"),
     ({"payload": {"dist": "beta", "low": 0, "high": 1}}, "unknown distribution 'beta'"),
     ({"payload": {"dist": "uniform", "low": 3, "high": 1}}, "low must be < high"),
     ({"Kt": {"dist": "normal", "mean": 1, "std": -0.1}}, "std must be >= 0"),
     ({"payload": {"dist": "uniform", "low": 0, "high": 1, "per_joint": True}}, "per_joint applies to actuator"),
     ({"payload": {"dist": "normal", "mean": 1}}, "missing \\['std'\\]"),
     ({"payload": {"dist": "uniform", "low": 0, "high": 1, "scale": 2}}, "unknown key"),
     ({"payload": {"dist": "uniform", "low": "a", "high": 1}}, "low must be a number"),
     ([1, 2], "JSON object")],
)  # fmt: skip
def test_bad_uncertainty_is_named(spec, match):
    with pytest.raises(ValueError, match=match):
        Uncertainty.from_json(spec)


def test_non_physical_samples_are_flagged_and_arm_symbols_need_the_default_arm(plant0):
    unc = Uncertainty(payload=Normal(0.0, 5.0))
    v = unc.sample(jax.random.PRNGKey(0), np.arange(200), plant0)
    ok = unc.physical(v)
    np.testing.assert_array_equal(ok, v["payload"] >= 0)
    assert 50 < ok.sum() < 150
    lo, hi = unc.draw_box(plant0)["payload"]
    assert lo == 0.0 and hi == 15.0  # the support (3 sigma) cut at the physical bound
    planar = jh.Plant(arm=jh.Arm(
        joint_origin=jnp.zeros((3, 3)), joint_rotation=jnp.broadcast_to(jnp.eye(3), (3, 3, 3)),
        joint_axis=jnp.tile(jnp.array([0.0, 0.0, 1.0]), (3, 1)), link_mass=jnp.ones(3),
        link_com=jnp.zeros((3, 3)), link_inertia=jnp.broadcast_to(jnp.eye(3), (3, 3, 3)),
        tool=jnp.zeros(3), payload=0.0), actuators=plant0.actuators, gravity=plant0.gravity, u_max=10.0)  # fmt: skip
    with pytest.raises(ValueError, match="default anthropomorphic arm"):
        Uncertainty(m2=Uniform(0.9, 1.1, relative=True)).sample(jax.random.PRNGKey(0), np.arange(2), planar)


def test_chattering_detector_on_synthetic_inputs():
    """u_high_frequency = TV(U) for an input flipping every sample; tiny for a smooth one."""
    t = np.arange(3001) * 1e-3
    cases = {"smooth": 2 * np.sin(2 * np.pi * t / 3), "flip": 0.5 * (-1.0) ** np.arange(t.size)}
    for name, u in cases.items():
        step = lambda a, v: (a.update(jnp.asarray(True), jnp.zeros(1), v[None], jnp.zeros(1), 10.0), None)
        acc, _ = jax.lax.scan(step, Acc.zeros(jnp.zeros(1)), jnp.asarray(u))
        s = acc.summary(jnp.asarray(10.0))
        tv = np.abs(np.diff(u)).sum()
        np.testing.assert_allclose(s.u_total_variation[0], tv, rtol=1e-12)
        hf = 0.5 * np.abs(np.diff(u, 2)).sum()
        np.testing.assert_allclose(s.u_high_frequency[0], hf, rtol=1e-12, atol=1e-15)
        assert bool(s.chattering[0]) == (name == "flip")
    assert not bool(chattering(jnp.asarray(0.3), jnp.asarray(0.3), jnp.asarray(10.0)))  # below the floor


def test_vertices_are_the_corners_of_the_support_box(plant0):
    unc = Uncertainty.from_json(SPEC)  # payload, beta_e, Kt per joint: 2^3 corners
    v = unc.vertices(plant0)
    box = unc.draw_box(plant0)
    assert {n: a.shape for n, a in v.items()} == {"Kt": (8, 3), "beta_e": (8,), "payload": (8,)}
    corners = set()
    for i in range(8):
        key = []
        for n, (lo, hi) in box.items():
            at_lo, at_hi = np.all(v[n][i] == lo), np.all(v[n][i] == hi)  # a per-joint draw: all joints together
            assert at_lo != at_hi
            key.append(at_hi)
        corners.add(tuple(key))
    assert len(corners) == 8  # every corner once
    some = unc.vertices(plant0, max_vertices=5, seed=3)
    assert len(some["payload"]) == 5
    assert len({(float(some["payload"][i]), float(some["beta_e"][i]), float(some["Kt"][i, 0])) for i in range(5)}) == 5
    with pytest.raises(ValueError, match="max_vertices must be an integer >= 1"):
        unc.vertices(plant0, max_vertices=0)


def test_arm_symbols_refuse_an_arm_subclass():
    """Sampling m2 rebuilds the default arm: on an Arm subclass (its own dynamics) that
    would silently drop the subclass, so it is refused by name."""
    import dataclasses

    from jaxhydro.studies import parameters

    base = jh.default_plant()
    sub = type("StiffArm", (jh.Arm,), {})(**{f.name: getattr(base.arm, f.name) for f in dataclasses.fields(base.arm)})
    plant = jh.Plant(sub, base.actuators, base.gravity, base.u_max)
    with pytest.raises(ValueError, match=r"another chain \(StiffArm\)"):
        parameters.check_plant(plant, ["m2"])
    parameters.check_plant(base, ["m2"])  # the default arm itself is fine
