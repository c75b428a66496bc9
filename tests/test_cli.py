"""The command line: help for every verb, bad input refused before anything compiles."""

import pathlib

import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro import cli
from jaxhydro.reproduce import PAPER_MOTION
from jaxhydro.studies import gains


@pytest.fixture(autouse=True)
def _no_side_effects(monkeypatch):
    """cli.main sets XLA_FLAGS and JAX's persistent cache when they are unset: not here."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    monkeypatch.setenv("JAXHYDRO_XLA_CACHE", "0")


def test_with_payload_checks_concrete_values(plant0):
    with pytest.raises(ValueError, match=r"payload must be finite and in \[0, inf\) kg"):
        plant0.with_payload(-1.0)
    assert float(plant0.with_payload(2.5).arm.payload) == 2.5


@pytest.mark.parametrize("verb", ["reproduce", "montecarlo"])
def test_every_flag_is_explained(verb, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([verb, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[verb]
    for action in sub._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, f"{verb} {action.option_strings} has no help"
            assert action.option_strings[0] in text


def test_bench_help_reaches_the_suite_and_outside_a_clone_says_how(capsys, monkeypatch, tmp_path):
    root = pathlib.Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)
    with pytest.raises(SystemExit) as exc:
        cli.main(["bench", "--help"])
    assert exc.value.code == 0 and "--mc-samples" in capsys.readouterr().out  # the suite's own options
    monkeypatch.chdir(tmp_path)
    assert cli.main(["bench", "--help"]) == 2
    assert "Clone the repository" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, match",
    [
        (["--samples", "0"], "n_samples must be an integer >= 1"),
        (["--controllers", "pismc,pid"], "unknown controller 'pid'"),
        (["--uncertainty", '{"mass": {"dist": "uniform", "low": 0, "high": 1}}'], "unknown plant parameter 'mass'"),
        (["--uncertainty", '{"payload": {"dist": "uniform", "low": 3, "high": 1}}'], "low must be < high"),
        (["--uncertainty", "no_such_file.json"], "does not exist"),
        (["--gains", "no_such_gains.json"], "does not exist"),
        (["--chunk", "100000000"], "chunk=100000000 needs about"),
        (["--worst-case-steps", "0"], "steps must be an integer >= 1"),
        (["--worst-case-vertices", "-1"], "vertices must be an integer >= 0"),
        (["--learning-rate", "0"], "learning_rate must be > 0"),
    ],
)
def test_montecarlo_bad_input_is_named(args, match, capsys, tmp_path):
    assert cli.main(["montecarlo", "--out", str(tmp_path / "mc"), "--quiet"] + args) == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "mc" / "chunks").exists() or not any((tmp_path / "mc" / "chunks").iterdir())


def test_reproduce_refuses_scheduled_gains_before_it_runs(tmp_path, capsys):
    g = tmp_path / "gains.json"
    g.write_text('{"controller": "pismc", "knots": [0, 3], "delta": [2e4, 3e4]}')
    ref = jh.CycloidalReference(**PAPER_MOTION)
    assert gains.design("pismc", jh.default_plant(), ref, gains.load(g)).knots.shape == (2,)  # a valid file
    assert cli.main(["reproduce", "--gains", str(g), "--out", str(tmp_path / "r")]) == 2
    assert "the pismc gains are scheduled" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_gains_file_for_a_controller_not_run(tmp_path, capsys):
    g = tmp_path / "gains.json"
    g.write_text('{"controller": "ijc", "poles": [-70, -87.5, -105]}')
    assert cli.main(["montecarlo", "--controllers", "pismc", "--gains", str(g), "--out", str(tmp_path / "o")]) == 2
    assert "--gains given for ['ijc']" in capsys.readouterr().err
    assert gains.load(g)["controller"] == "ijc"  # the file itself is valid: the refusal is about the pairing


@pytest.mark.parametrize(
    "args, match",
    [
        (["--steps", "0"], "--steps must be >= 1"),
        (["--batch", "0"], "--batch must be >= 1"),
        (["--learning-rate", "0"], "--learning-rate must be > 0"),
        (["--alpha", "1.5"], "alpha must be in (0, 1]"),
        (["--vertices", "-1"], "--vertices must be >= 0"),
        (["--max-step", "0"], "--max-step must be > 0"),
        (["--smoothing", "1.5"], "--smoothing must be in [0, 1)"),
        (["--margin-cap", "0"], "--margin-cap must be a positive finite number"),
        (["--pressure-cap", "1.2"], "--pressure-cap must be in (0, 1]"),
        (["--pole-cap", "0"], "--pole-cap must be > 0 rad/s"),
        (["--controller", "pid"], "--controller must be one of"),
        (["--gains", "IJC"], "--gains is for 'ijc', not --controller 'pismc'"),
        (["--gains", "RHP"], "poles must be real and negative (rad/s)"),
        (["--schedule", "1"], "--schedule must be 0 (fixed gains) or a number of knots >= 2"),
        (["--roughness", "-1"], "--roughness must be a finite number >= 0"),
        (["--gains", "SCHED", "--schedule", "3"], "already scheduled"),
    ],
)
def test_tune_bad_input_is_named_before_anything_compiles(args, match, capsys, tmp_path):
    (tmp_path / "IJC").write_text('{"controller": "ijc", "poles": [-70, -87.5, -105]}')
    (tmp_path / "RHP").write_text('{"controller": "pismc", "poles": [-80, -100, 5]}')
    (tmp_path / "SCHED").write_text('{"controller": "pismc", "knots": [0, 3], "delta": [2e4, 3e4]}')
    args = [str(tmp_path / a) if a in ("IJC", "RHP", "SCHED") else a for a in args]
    assert cli.main(["tune", "--out", str(tmp_path / "t"), "--quiet"] + args) == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


def test_tune_cost_flags_default_to_the_cost_defaults():
    """The CLI builds its parser without importing JAX, so it spells the cost's defaults
    out: they must be `tuning.Cost`'s, and the help's bandwidth weight its weight."""
    from jaxhydro.studies import tuning

    sub = next(a for a in cli.build_parser()._actions if a.dest == "command").choices["tune"]
    flags = {a.dest: a for a in sub._actions}
    cost = tuning.Cost().to_json()
    for name in ("reduce", "alpha", "smoothing", "margin_cap", "pressure_cap", "roughness", "pole_cap",
                 "chattering_gradient"):  # fmt: skip
        assert flags[name].default == cost[name], name
    assert f"{cost['bandwidth']:g} x relu(|p| / cap - 1)^2" in flags["pole_cap"].help


def test_xla_cpu_flags_reach_jit_as_typed_compiler_options():
    """`_xla.CPU_FLAGS` as `jax.jit(compiler_options=)` takes them (booleans and integers
    typed, what XLA's option parser accepts), and a program compiles with them."""
    import jax
    import jax.numpy as jnp

    from jaxhydro import _xla

    options = _xla.compiler_options()
    if not options:
        pytest.skip("no CPU flags on this backend or jaxlib release")
    assert list(options) == [f.lstrip("-").split("=")[0] for f in _xla.CPU_FLAGS]
    assert options["xla_cpu_use_fusion_emitters"] is False and options["xla_cpu_prefer_vector_width"] == 512
    assert options["xla_cpu_parallel_codegen_split_count"] == 1
    f = jax.jit(lambda x: jnp.sin(x) * 2.0, compiler_options=options)
    x = jnp.linspace(0.0, 1.0, 37)
    np.testing.assert_allclose(np.asarray(f(x)), np.asarray(jnp.sin(x)) * 2.0, rtol=1e-15)
