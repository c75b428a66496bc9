"""Gain tuning: the parameterisation, the guards, checkpoints and resume, the start check, the
optimisers, the margin."""

import dataclasses
import json
import re
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro import design
from jaxhydro.reproduce import PAPER_MOTION
from jaxhydro.studies import Uncertainty, Uniform, gains, tuning

REF = jh.CycloidalReference(**PAPER_MOTION)
# every tuning run here tunes the widest set (c3 too, a schedule of two knots) at the sizes of
# the gradient test below, so that this file compiles one objective's programs, not two
KW = dict(batch=2, t_final=0.2, tune_c3=True, schedule=2, eval_every=2, check_every=1, progress=False,
          log=lambda *_: None)  # fmt: skip
NO_CHECK = {k: v for k, v in KW.items() if k != "check_every"}  # with an optimiser object, which holds check_every


def _same(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12 * float(np.max(np.abs(y))))


def test_gains_round_trip_through_design_and_json(plant0):
    g = tuning.initial_gains("pismc", plant0, REF, tune_c3=True)
    a, b = g.design(plant0, REF), jh.PISMC.design(plant0, REF)
    _same(a, b)
    _same(a, gains.design("pismc", plant0, REF, gains.check(g.to_json())))  # the file's form designs the same
    ijc = tuning.initial_gains("ijc", plant0, REF)
    np.testing.assert_allclose(ijc.values()["poles"], np.broadcast_to([-70, -87.5, -105], (3, 3)))
    with pytest.raises(ValueError, match="real and negative"):
        tuning.initial_gains("pismc", plant0, REF, {"poles": [-80, -100, 5]})


def test_margin_predicts_the_chattering_boundary(plant0, plant10):
    """docs/model.md 8: m rises with gamma2 and 1/delta; the loop chatters past about 2.2
    (gamma2 = 1.3e5 chatters at 10 kg, 1e5 and 1.2e5 do not)."""
    ts = jnp.linspace(0.0, 3.0, 31)
    m = {g2: float(design.sampled_loop_margin(plant10, jh.PISMC.design(plant0, REF, gammas=(1e3, g2, 1e5)), REF, ts))
         for g2 in (1e5, 1.2e5, 1.3e5)}  # fmt: skip
    assert m[1e5] < m[1.2e5] < 2.2 < m[1.3e5]
    np.testing.assert_allclose(m[1.3e5] / m[1e5], 1.3, rtol=0.05)  # rho is nearly gamma2 ||Xd||
    half = float(design.sampled_loop_margin(plant10, jh.PISMC.design(plant0, REF, delta=4e4), REF, ts))
    np.testing.assert_allclose(half, m[1e5] / 2, rtol=1e-12)  # m ~ 1 / delta
    # evaluated on the fast kernel; the array implementation gives the same margin
    on_arrays = design._margin(plant10, jh.PISMC.design(plant0, REF, gammas=(1e3, 1e5, 1e5)), REF, ts, 1e-3, None)
    np.testing.assert_allclose(float(on_arrays), m[1e5], rtol=1e-10)


def test_tune_never_returns_worse_than_its_start_and_resumes(plant0, tmp_path, monkeypatch):
    """A run killed during its third step resumes from its last checkpoint as if never
    stopped (`method="adam"` and `optimizer=Adam()` are the same run); a resume with other
    settings is refused, naming each with both values, before anything compiles."""
    unc = Uncertainty.paper_default()
    full = tuning.tune(plant0, "pismc", REF, unc, steps=4, out=tmp_path / "a", method="adam", **KW)
    assert full.best_eval <= full.start_eval and len(full.history) == 4
    assert all(np.isfinite(h["cost"]) for h in full.history)
    assert all("directional_check" in h for h in full.history if h["accepted"])
    assert full.start_failures == dict(n_failed=0, n_samples=2, reasons={})
    gradient, calls = tuning.loop._Problem.gradient, []

    def killed_at_step_2(self, *args):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(1)
        return gradient(self, *args)

    with monkeypatch.context() as m:
        m.setattr(tuning.loop._Problem, "gradient", killed_at_step_2)
        with pytest.raises(KeyboardInterrupt):
            tuning.tune(plant0, "pismc", REF, unc, steps=4, out=tmp_path / "b", checkpoint_every=1,
                        optimizer=tuning.Adam(check_every=1), **NO_CHECK)  # fmt: skip
    assert json.loads((tmp_path / "b" / "checkpoint.json").read_text())["progress"]["steps_done"] == 2
    resumed = tuning.tune(plant0, "pismc", REF, unc, steps=4, out=tmp_path / "b", resume=True, checkpoint_every=1,
                          **KW)  # fmt: skip
    assert [h["cost"] for h in resumed.history] == [h["cost"] for h in full.history]  # as if never stopped
    assert resumed.gains.to_json() == full.gains.to_json() and resumed.best_eval == full.best_eval
    assert [p.name for p in (tmp_path / "b").glob("checkpoint_*.eqx")] == ["checkpoint_000004.eqx"]
    with pytest.raises(ValueError, match=r"^--resume: .* was made with batch=2, not 3; .*drop --resume\)$"):
        tuning.tune(plant0, "pismc", REF, unc, steps=4, out=tmp_path / "b", resume=True, **{**KW, "batch": 3})
    with pytest.raises(ValueError, match=r'controller="pismc", not "ijc"') as exc:
        tuning.tune(plant0, "ijc", REF, unc, steps=4, out=tmp_path / "b", resume=True, **KW)
    assert "\n" not in str(exc.value)
    with pytest.raises(ValueError, match=r"optimiser.learning_rate=0.02, not 0.05"):
        tuning.tune(plant0, "pismc", REF, unc, steps=4, out=tmp_path / "b", resume=True, learning_rate=0.05, **KW)
    with pytest.raises(ValueError, match=r"already holds a tuning run \(checkpoint.json\); pass resume=True"):
        tuning.tune(plant0, "pismc", REF, unc, steps=4, out=tmp_path / "b", **KW)  # never overwritten unasked
    # a run its optimiser ended (rejections in a row) takes no further step when resumed
    ends = tuning.Adam(check_every=1, jump_factor=1e-9, max_rejections=1)
    stopped = tuning.tune(plant0, "pismc", REF, unc, steps=4, out=tmp_path / "c", optimizer=ends, **NO_CHECK)
    again = tuning.tune(plant0, "pismc", REF, unc, steps=6, out=tmp_path / "c", optimizer=ends, resume=True,
                        **NO_CHECK)  # fmt: skip
    assert len(stopped.history) == len(again.history) == 2 and not again.history[-1]["accepted"]


def test_a_checkpoint_reads_back_the_state_it_wrote(plant0, tmp_path):
    """`checkpoint.save` / `load`: the gains and each optimiser's state through
    `eqx.tree_serialise_leaves` bit for bit, the progress through JSON; the settings
    compared name by name."""
    from jaxhydro.studies.tuning import checkpoint

    g0 = tuning.initial_gains("pismc", plant0, REF, tune_c3=True, schedule=2, t_final=0.2)
    grad = jax.tree_util.tree_map(lambda a: jnp.sin(jnp.arange(a.size, dtype=float)).reshape(a.shape), g0)
    adam = tuning.Adam(0.05)
    moved = adam.update(None, g0, adam.init(g0), 1.0, grad, None, k=1, history=[])  # k=1: no directional check
    lbfgs = tuning.LBFGS()
    inner = tuning.optimisers._lbfgs(lbfgs.memory_size)[1](grad, lbfgs.init(g0).inner, g0)[1]
    for opt, state in ((adam, moved.state), (lbfgs, tuning.LBFGSState(inner, jnp.asarray(2)))):
        tree = dict(gains=moved.gains, state=state, best=g0)
        progress = dict(steps_done=3, history=[{"step": 0, "cost": 1.5}], warnings=["w"], best_eval=float("inf"))
        settings = dict(controller="pismc", optimiser=opt.settings(), cost=tuning.Cost().to_json())
        checkpoint.save(tmp_path / opt.name, settings, tree, progress)
        checkpoint.save(tmp_path / opt.name, settings, tree, {**progress, "steps_done": 4})
        like = dict(gains=g0, state=opt.init(g0), best=g0)
        back, prog = checkpoint.load(tmp_path / opt.name, settings, like)
        assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(tree)
        for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(tree)):
            assert np.asarray(a).dtype == np.asarray(b).dtype and np.array_equal(a, b)
        assert prog == {**progress, "steps_done": 4}
        assert [p.name for p in (tmp_path / opt.name).glob("checkpoint_*.eqx")] == ["checkpoint_000004.eqx"]
    other = dict(settings, cost=tuning.Cost(pressure_cap=0.7).to_json())
    assert checkpoint.differences(settings, other) == ["cost.pressure_cap=0.8, not 0.7"]
    assert checkpoint.load(tmp_path / "nothing", settings, like) is None


def test_a_start_that_fails_a_large_share_of_its_batch_stops_and_says_why(plant0):
    """Start gains that fail more than `max_start_failures` of the training batch raise a
    one-line error naming how many fail, why, and the first plants' parameters; fewer go
    on with a warning that says so (here the CVaR's worst plant is a failed one)."""
    dists = Uncertainty.paper_default().dists
    hopeless = Uncertainty({**dists, "Ps": Uniform(0.001, 0.002, relative=True)})
    with pytest.raises(ValueError, match=r"^the start gains fail 2 of 2 training plants \(2 pressure beyond "
                       r"supply\), more than max_start_failures = 25 %") as exc:  # fmt: skip
        tuning.tune(plant0, "pismc", REF, hopeless, steps=2, **KW)
    msg = str(exc.value)
    assert "\n" not in msg and re.search(r"Ps=0\.00[12]\d* x nominal, .*payload=[0-9.]+ kg \(pressure beyond supply "
                                         r"at 0\.00 s\)", msg)  # fmt: skip
    # the fixed training batch's supply pressures: 0.06 and 1.02 x nominal (the step's: ~1)
    some = Uncertainty({**dists, "Ps": Uniform(0.01, 1.6, relative=True)})
    res = tuning.tune(plant0, "pismc", REF, some, steps=1, max_start_failures=0.5, **KW)
    assert res.start_failures == dict(n_failed=1, n_samples=2, reasons={"pressure beyond supply": 1})
    assert res.warnings[0].startswith("the start gains fail 1 of 2 training plants (1 pressure beyond supply); "
                                      "tuning goes on but the CVaR's worst 1 are all failed plants")  # fmt: skip


def test_an_optimiser_is_one_class_and_method_names_resolve_to_it(plant0):
    """`OPTIMISERS` maps the `--method` names to classes; `method="adam"` with settings is
    `Adam(...)`; an optax transformation runs as `Optax`; a new optimiser is one class with
    init / update / reject, which `tune` steps."""
    import optax

    assert tuning.OPTIMISERS == {"adam": tuning.Adam, "lbfgs": tuning.LBFGS}
    assert tuning.resolve_optimiser("adam", learning_rate=0.1, clip=2.0) == tuning.Adam(0.1, clip=2.0)
    assert tuning.resolve_optimiser(None) == tuning.Adam()
    assert tuning.resolve_optimiser("lbfgs", max_step=0.2, learning_rate=0.5) == tuning.LBFGS(max_step=0.2)
    assert isinstance(tuning.resolve_optimiser(optimizer=optax.sgd(0.1)), tuning.Optax)
    with pytest.raises(TypeError, match="unknown optimiser settings"):
        tuning.resolve_optimiser("adam", learnig_rate=0.1)
    with pytest.raises(ValueError, match="disagree"):
        tuning.resolve_optimiser("lbfgs", tuning.Adam())
    with pytest.raises(ValueError, match="max_step must be > 0"):
        tuning.LBFGS(max_step=0.0)
    # adam's guards: a gradient after a flat stretch (zero norms: every costly plant failed) is
    # no explosion, and judging it divides by nothing; a cost jump is rejected
    flat = [dict(accepted=True, cost=1e4, grad_norm=0.0)] * 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert tuning.Adam()._guard(1e4, 2.0, flat) is None
    assert tuning.Adam()._guard(6e4, 2.0, flat).startswith("cost jumped 6.0x")

    @dataclasses.dataclass(frozen=True)
    class SignDescent(tuning.Optimiser):
        name = "sign"
        step_size: float = 0.01

        def init(self, gains):
            return jnp.asarray(0)

        def update(self, objective, gains, state, value, grad, draws, *, k, history):
            return tuning.Step(jax.tree_util.tree_map(lambda g, d: g - self.step_size * jnp.sign(d), gains, grad),
                               state + 1)  # fmt: skip

        def reject(self, gains, state, reason, *, k):
            return tuning.Step(gains, state, reason=reason)

    res = tuning.tune(plant0, "pismc", REF, Uncertainty.paper_default(), optimizer=SignDescent(), steps=2, **NO_CHECK)
    assert [h["accepted"] for h in res.history] == [True, True]
    p0, p1 = (np.asarray(h["gains"]["poles"]) for h in res.history)
    np.testing.assert_allclose(np.abs(np.log(p1 / p0)), 0.01, rtol=1e-9)  # every raw gain moved by 0.01


def test_non_finite_steps_are_rejected_and_the_start_kept(plant0):
    # every sample fails (supply pressure far below the load) and a failed sample costs NaN
    unc = Uncertainty({**Uncertainty.paper_default().dists, "Ps": Uniform(0.001, 0.002, relative=True)})
    res = tuning.tune(plant0, "pismc", REF, unc, steps=5, max_rejections=3, cost=tuning.Cost(failure_cost=np.nan),
                      max_start_failures=1.0, **KW)  # fmt: skip
    assert [h["accepted"] for h in res.history] == [False] * 3
    assert all(h["reason"] == "non-finite cost or gradient" for h in res.history)
    assert "stopped after 3 rejected steps" in res.warnings[-1]
    assert res.gains.to_json() == res.start.to_json()


def test_baselines_spend_their_budget_on_the_same_cost(plant0):
    unc = Uncertainty.paper_default()
    g0 = tuning.initial_gains("pismc", plant0, REF, tune_c3=True, schedule=2, t_final=0.2)  # KW's
    obj = tuning.make_objective(plant0, g0, REF, unc, t_final=0.2)
    draws = unc.draws(jax.random.PRNGKey(0), np.arange(2), plant0)
    out = tuning.baselines(obj, g0, draws, budget_rollouts=24, log=lambda *_: None)
    start = float(tuning.forward(obj, g0, draws)[0])
    for m, r in out.items():
        assert r["evaluations"] == 12, m  # 24 rollouts / batch 2
        assert r["best_cost"] <= start
        again = tuning.initial_gains("pismc", plant0, REF, r["gains"])
        assert float(tuning.forward(obj, again, draws)[0]) == pytest.approx(r["best_cost"], rel=1e-9)


def test_the_cost_gradient_matches_central_differences_on_every_tunable_parameter(plant0):
    """Every raw gain of PISMC (poles, gammas, delta, c3) at each of 2 knots of a gain
    schedule (32 parameters; boundary layer, float64): reverse mode through design +
    schedule + checkpointed rollout + CVaR cost against central differences of the same
    cost, relative error below 1e-4 (h = 1e-3 in log units: below that the difference is
    rounding, above it truncation). A constant schedule is the fixed gains' controller, so
    by the chain rule the knots' gradients sum to the fixed gains' gradient: held to
    central differences of the cost moving both knots alike, and the fixed gains' own
    objective gives the same cost."""
    from jax.flatten_util import ravel_pytree

    unc = Uncertainty.paper_default()
    fixed = tuning.initial_gains("pismc", plant0, REF, tune_c3=True)
    g0 = tuning.ScheduledGains.constant(fixed, (0.0, 0.2))
    _same(g0.design(plant0, REF).at(0.13), fixed.design(plant0, REF))  # the fixed gains, at any time
    obj = tuning.make_objective(plant0, g0, REF, unc, t_final=0.2)
    draws = tuning.evaluation_draws(unc, plant0, 0, 2)
    (_, aux), grad = tuning.value_and_grad(obj, g0, draws)
    assert float(aux["terms"]["tracking"]) > 0
    flat, unravel = ravel_pytree(g0)
    g = np.asarray(ravel_pytree(grad)[0])
    assert flat.shape == (32,)  # per knot: 9 poles, 3 gammas, delta, 3 surface weights
    h = 1e-3
    cost = lambda x: float(tuning.forward(obj, unravel(x), draws)[0])
    fd = np.array([(cost(flat.at[i].add(h)) - cost(flat.at[i].add(-h))) / (2 * h) for i in range(flat.size)])
    assert np.all(np.abs(g) > 0)
    np.testing.assert_allclose(g, fd, rtol=1e-4)
    # moving a fixed gain moves both knots of the constant schedule alike (the same compiled cost)
    flat_fixed, unravel_fixed = ravel_pytree(fixed)
    cost_fixed = lambda x: cost(ravel_pytree(tuning.ScheduledGains.constant(unravel_fixed(x), g0.knots))[0])
    fd_fixed = np.array([(cost_fixed(flat_fixed.at[i].add(h)) - cost_fixed(flat_fixed.at[i].add(-h))) / (2 * h)
                         for i in range(flat_fixed.size)])  # fmt: skip
    summed = ravel_pytree(jax.tree_util.tree_map(lambda a: a.sum(0), grad.gains))[0]
    np.testing.assert_allclose(summed, fd_fixed, rtol=1e-4)
    # the fixed gains' own objective, assessed one sample at a time, gives the same batch cost
    fobj = tuning.make_objective(plant0, fixed, REF, unc, t_final=0.2)
    a = tuning.assess(fobj, fixed, draws, chunk=1)
    assert a["n_samples"] == 2 and a["n_failed"] == 0
    assert a["cost"] == pytest.approx(cost(flat), rel=1e-9)  # the schedule rounds (1 - w) a + w a
    # the outcome cost is the cost without the margin term: over 0.2 s the default gains' m stays
    # below the cap (no margin term, the two are one); with the cap near 0 (a traced leaf) the
    # cost takes a margin term and the outcome cost stays where it was
    assert a["outcome_cost"] == a["cost"]
    tight = eqx.tree_at(lambda o: o.cost.margin_cap, fobj, jnp.asarray(1e-3, dtype=float))
    b = tuning.assess(tight, fixed, draws, chunk=1)
    assert b["cost"] > 2 * a["cost"] and b["outcome_cost"] == pytest.approx(a["outcome_cost"], rel=1e-12)
    # the roughness prior: zero for a constant schedule, its weight x the squared knot-to-knot steps
    bump = unravel(flat.at[9].add(0.3))  # the second knot's first pole (raw_poles[1, 0, 0]): a step of 0.3
    assert float(g0.roughness()) == 0.0 and float(bump.roughness()) == pytest.approx(0.3**2, rel=1e-12)
    rough = eqx.tree_at(lambda o: o.cost.roughness, obj, jnp.asarray(2.0, dtype=float))  # traced, not weak: no recompile
    added = float(tuning.forward(rough, bump, draws)[0]) - float(tuning.forward(obj, bump, draws)[0])
    assert added == pytest.approx(2.0 * 0.3**2, rel=1e-9)
    # the bandwidth prior (a pole cap of 100 rad/s): per knot the three poles at -120 are 20 % over,
    # the bumped -80 e^0.3 = -108 is 8 % over, those at -100 not at all; weight 100
    capped = eqx.tree_at(lambda o: o.cost.pole_cap, obj, jnp.asarray(100.0, dtype=float))
    added = float(tuning.forward(capped, bump, draws)[0]) - float(tuning.forward(obj, bump, draws)[0])
    assert added == pytest.approx(100.0 * (6 * 0.2**2 + (0.8 * np.exp(0.3) - 1) ** 2), rel=1e-9)


def test_scheduled_gains_files(plant0):
    """`--schedule K` starts at K evenly spaced knots from the fixed gains; a scheduled
    gains file designs the same schedule, reads back as the same tunable gains, and is
    refused when malformed."""
    g0 = tuning.initial_gains("pismc", plant0, REF, schedule=3, t_final=0.2)
    assert g0.knots == (0.0, 0.1, 0.2)
    assert [a.shape for a in jax.tree_util.tree_leaves(g0)] == [(3, 3, 3), (3, 3), (3,)]
    moved = jax.tree_util.tree_map(lambda a: a + 0.01 * jnp.sin(jnp.arange(a.size)).reshape(a.shape), g0)
    file = gains.check(moved.to_json())
    _same(gains.design("pismc", plant0, REF, file).designs, moved.design(plant0, REF).designs)
    _same(tuning.initial_gains("pismc", plant0, REF, file), moved)
    with pytest.raises(ValueError, match="strictly increasing"):
        gains.check({**file, "knots": [0.0, 0.2, 0.1]})
    with pytest.raises(ValueError, match="one value per knot"):
        gains.check({**file, "gammas": [[1e3, 1e5, 1e5]] * 2})
    with pytest.raises(ValueError, match="number of knots >= 2"):
        tuning.initial_gains("pismc", plant0, REF, schedule=1)
    with pytest.raises(ValueError, match="already scheduled"):
        tuning.initial_gains("pismc", plant0, REF, file, schedule=3)


def test_lbfgs_never_raises_the_batch_cost_and_counts_what_it_spends(plant0):
    """L-BFGS with the tail gradient (tail=1 of a batch of 2: the exact CVaR at 10 % weighs
    the worse plant only): the tail gradient equals the whole batch's, every step lowers
    the fixed batch's cost, and the rollouts are counted as spent (a step after an
    accepted one reuses the line search's forward pass)."""
    unc = Uncertainty.paper_default()
    g0 = tuning.initial_gains("pismc", plant0, REF, tune_c3=True, schedule=2, t_final=0.2)  # KW's
    obj = tuning.make_objective(plant0, g0, REF, unc, t_final=0.2)
    draws = tuning.evaluation_draws(unc, plant0, 0, 2)
    (value, aux), grad = tuning.value_and_grad(obj, g0, draws)
    (tv, _), tgrad, info = tuning.tail_value_and_grad(obj, g0, draws, 1)
    assert info == dict(tail=1, dropped_weight=0.0) and float(tv) == pytest.approx(float(value), rel=1e-12)
    assert float(aux["costs"][0]) != pytest.approx(float(aux["costs"][1]), rel=1e-3)  # one plant is the worse
    _same(tgrad, grad)
    res = tuning.tune(plant0, "pismc", REF, unc, method="lbfgs", steps=3, tail=1, **KW)
    costs = [h["cost"] for h in res.history]
    assert all(b <= a for a, b in zip(costs, costs[1:]))  # the same fixed batch: an Armijo decrease each step
    assert all(h["trial_cost"] < h["cost"] for h in res.history if h["accepted"])
    assert [h["tail"] for h in res.history] == [1] * 3
    spent = res.rollouts()
    assert spent["gradient"] == 3 * 1  # the reverse pass over the costlier plant only
    for prev, h in zip([None] + res.history, res.history):
        batch_pass = 0 if prev is not None and prev["accepted"] else 2
        assert h["rollouts"]["forward"] == 2 * h["trials"] + 2 * ("eval_cost" in h) + batch_pass
    assert res.best_eval <= res.start_eval
    with pytest.raises(ValueError, match="tail needs the CVaR reduction"):
        tuning.tune(plant0, "pismc", REF, unc, tail=1, cost=tuning.Cost(reduce="mean"), **KW)
    with pytest.raises(ValueError, match="method must be one of"):
        tuning.tune(plant0, "pismc", REF, unc, method="sgd", steps=1, **KW)


def test_smoothed_cvar_bounds_the_exact_one_and_has_a_weighted_mean_gradient():
    """Cost(smoothing=s): Rockafellar-Uryasev with a softplus hinge over tau = s x CVaR (tau
    held fixed in the gradient): an upper bound of the exact CVaR within tau log 2 K / k,
    its gradient a weighted mean (weights >= 0, sum 1) equal to central differences of
    the smoothed CVaR at that tau."""
    c = jnp.asarray(np.random.default_rng(0).exponential(size=96))
    exact = float(tuning.Cost().reduce_batch(c))
    assert exact == pytest.approx(float(jnp.mean(jnp.sort(c)[-10:])), rel=1e-15)  # the worst 10 %
    for s in (0.1, 0.01, 0.001):
        v, g = jax.value_and_grad(tuning.Cost(smoothing=s).reduce_batch)(c)
        assert exact <= float(v) <= exact * (1 + s * np.log(2) * 96 / 10)
        assert np.all(g >= 0) and float(jnp.sum(g)) == pytest.approx(1.0, rel=1e-9)
        f = lambda x: tuning.cost._smooth_cvar(x, 10, s * exact + 1e-12)
        assert float(f(c)) == pytest.approx(float(v), rel=1e-12)
        for i in (int(jnp.argmax(c)), int(jnp.argsort(c)[-10]), int(jnp.argmin(c))):
            e = jnp.zeros_like(c).at[i].set(1e-6)
            np.testing.assert_allclose(g[i], (f(c + e) - f(c - e)) / 2e-6, rtol=1e-5, atol=1e-9)



def test_a_chattering_sample_is_steered_by_its_margin_term_alone():
    """Cost(chattering_gradient="margin"): a chattering sample keeps its cost's value, and
    its gradient is the margin term's (the rollout's exact gradient is chaotic there)."""
    rollout_part, margin_term = lambda x: x**3 + jnp.sin(x), lambda x: 2.0 * x**2
    f = lambda x, chat: tuning.cost._chattering_gradient(rollout_part(x) + margin_term(x), margin_term(x), chat)
    x = 0.7
    assert float(f(x, True)) == float(f(x, False)) == pytest.approx(x**3 + np.sin(x) + 2 * x**2, rel=1e-15)
    assert float(jax.grad(f)(x, True)) == pytest.approx(4.0 * x, rel=1e-15)
    assert float(jax.grad(f)(x, False)) == pytest.approx(3 * x**2 + np.cos(x) + 4 * x, rel=1e-15)
    with pytest.raises(ValueError, match="chattering_gradient must be"):
        tuning.Cost(chattering_gradient="zero")


def test_cost_settings_round_trip_through_json():
    """The report records the cost it tuned (`Cost.to_json`): every weight, cap and setting,
    read back into the same cost (an infinite cap included)."""

    c = tuning.Cost(pressure_cap=0.7, pole_cap=float("inf"), reduce="mean", smoothing=0.05)
    d = json.loads(json.dumps(c.to_json()))
    assert tuning.Cost(**d).to_json() == d
    assert d["pole_cap"] == float("inf") and d["pressure_cap"] == 0.7 and d["reduce"] == "mean"
    assert set(d) == {f.name for f in dataclasses.fields(tuning.Cost)}


def test_the_step_size_grows_back_after_rejections():
    """A rejected step halves Adam's step size (back to the last accepted gains); accepted
    steps regrow it by `recovery`, up to 1, so hard batches cannot stall a run for good."""
    from jaxhydro.studies import tuning

    opt = tuning.Adam(learning_rate=0.1, recovery=2.0)
    gains = {"a": jnp.ones(3)}
    state = opt.init(gains)
    for k in (1, 2):
        step = opt.reject(gains, state, "test", k=k)
        state = step.state
    assert float(state.scale) == 0.25 and int(state.rejections) == 2
    history = [dict(accepted=True, cost=1.0, grad_norm=1.0)] * 3
    scales = []
    for k in (3, 4, 5):
        step = opt.update(None, gains, state, 1.0, {"a": jnp.ones(3)}, None, k=k, history=history)
        assert step.reason is None
        gains, state = step.gains, step.state
        scales.append(float(state.scale))
    assert scales == [0.5, 1.0, 1.0]
    with pytest.raises(ValueError, match="recovery must be >= 1"):
        tuning.Adam(recovery=0.5)
