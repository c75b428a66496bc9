"""The command line: help for every verb, bad input refused before anything compiles."""

import os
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


def _refused(argv, capsys) -> str:
    """Run the command line, which must refuse `argv` with exit status 2 and one line on
    stderr (argparse's refusals exit through SystemExit, the verbs' return 2); that line."""
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    return err


def test_the_top_level_help_lists_every_verb(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert all(verb in text for verb in ("reproduce", "montecarlo", "tune", "bench"))


@pytest.mark.parametrize("verb", ["reproduce", "montecarlo", "tune"])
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
    # the help says what an option does, not how the code came to be
    for word in ("session", "committed", " VM", "phase"):
        assert word not in " ".join(text.split()), f"{verb} --help: {word!r}"


@pytest.mark.parametrize("verb", ["reproduce", "montecarlo", "tune"])
def test_out_under_a_file_is_refused_in_one_line_before_any_work(verb, capsys, monkeypatch, tmp_path):
    """`--out` is checked by the shared options, before the verb runs: the verb is never called."""
    verb_module = getattr(cli, verb)

    def must_not_run(args):
        raise AssertionError(f"jaxhydro {verb} started with a bad --out")

    monkeypatch.setattr(verb_module, "run", must_not_run)
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    err = _refused([verb, "--out", str(afile / "sub")], capsys)
    assert err == f"jaxhydro {verb}: --out {afile / 'sub'}: {afile} is a file, not a folder\n"
    err = _refused([verb, "--out", str(afile)], capsys)
    assert err == f"jaxhydro {verb}: --out {afile}: it is a file, not a folder\n"
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert "is not writable" in _refused([verb, "--out", str(locked / "sub")], capsys)


def test_library_writers_check_their_folder_first(tmp_path):
    from jaxhydro import reproduce

    afile = tmp_path / "afile"
    afile.write_text("")
    with pytest.raises(ValueError, match=r"^out_dir '.*afile/sub': .*afile is a file, not a folder$"):
        reproduce.run(afile / "sub", log=lambda *_: None)


@pytest.mark.parametrize(
    "verb, args, match",
    [
        ("montecarlo", ["--samples", "0"], "argument --samples: must be an integer >= 1, got 0"),
        ("montecarlo", ["--chunk", "x"], "argument --chunk: must be an integer >= 1, got 'x'"),
        ("montecarlo", ["--seed", "-1"], "argument --seed: must be an integer >= 0, got -1"),
        ("montecarlo", ["--t-final", "-1"], "argument --t-final: must be a finite number > 0 s, got -1"),
        ("montecarlo", ["--dt", "nan"], "argument --dt: must be a finite number > 0 s, got nan"),
        ("tune", ["--t-final", "inf"], "argument --t-final: must be a finite number > 0 s, got inf"),
        ("tune", ["--seed", "1.5"], "argument --seed: must be an integer >= 0, got '1.5'"),
        ("tune", ["--uncertainty", "no_such_file.json"], "argument --uncertainty: uncertainty file"),
        ("reproduce", ["--gains", "no_such_gains.json"], "argument --gains: gains file 'no_such_gains.json' does"),
    ],
)
def test_a_shared_option_refuses_a_bad_value_with_its_range(verb, args, match, capsys, tmp_path):
    assert match in _refused([verb, "--out", str(tmp_path / "o")] + args, capsys)
    assert not (tmp_path / "o").exists()


def test_pole_cap_takes_inf_for_no_cap():
    assert cli.build_parser().parse_args(["tune", "--pole-cap", "inf"]).pole_cap == float("inf")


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
        (["--samples", "0"], "argument --samples: must be an integer >= 1, got 0"),
        (["--controllers", "pismc,pid"], "argument --controllers: unknown controller 'pid'"),
        (["--gradient-for", "pidd"], "argument --gradient-for: unknown controller 'pidd'"),
        (["--uncertainty", '{"mass": {"dist": "uniform", "low": 0, "high": 1}}'], "unknown plant parameter 'mass'"),
        (["--uncertainty", '{"payload": {"dist": "uniform", "low": 3, "high": 1}}'], "low must be < high"),
        (["--uncertainty", "no_such_file.json"], "does not exist"),
        (["--gains", "no_such_gains.json"], "does not exist"),
        (["--chunk", "100000000"], "chunk=100000000 needs about"),
        (["--worst-case-steps", "0"], "argument --worst-case-steps: must be an integer >= 1, got 0"),
        (["--worst-case-vertices", "-1"], "argument --worst-case-vertices: must be an integer >= 0, got -1"),
        (["--learning-rate", "0"], "argument --learning-rate: must be a finite number > 0, got 0"),
        (["--envelope-every", "0"], "argument --envelope-every: must be an integer >= 1, got 0"),
        (["--num-processes", "2"], "--num-processes > 1 needs --coordinator HOST:PORT"),
        (["--controllers", "none"], "--controllers must name at least one controller"),
    ],
)
def test_montecarlo_bad_input_is_named(args, match, capsys, tmp_path):
    assert match in _refused(["montecarlo", "--out", str(tmp_path / "mc"), "--quiet"] + args, capsys)
    assert not (tmp_path / "mc" / "chunks").exists() or not any((tmp_path / "mc" / "chunks").iterdir())


def test_reproduce_refuses_scheduled_gains_before_it_runs(tmp_path, capsys):
    g = tmp_path / "gains.json"
    g.write_text('{"controller": "pismc", "knots": [0, 3], "delta": [2e4, 3e4]}')
    ref = jh.CycloidalReference(**PAPER_MOTION)
    assert gains.design("pismc", jh.default_plant(), ref, gains.load(g)).knots.shape == (2,)  # a valid file
    assert "the pismc gains are scheduled" in _refused(["reproduce", "--gains", str(g), "--out", str(tmp_path / "r")],
                                                       capsys)  # fmt: skip
    assert not (tmp_path / "r").exists()


def test_gains_file_for_a_controller_not_run(tmp_path, capsys):
    g = tmp_path / "gains.json"
    g.write_text('{"controller": "ijc", "poles": [-70, -87.5, -105]}')
    err = _refused(["montecarlo", "--controllers", "pismc", "--gains", str(g), "--out", str(tmp_path / "o")], capsys)
    assert "--gains given for ['ijc']" in err
    assert gains.load(g)["controller"] == "ijc"  # the file itself is valid: the refusal is about the pairing


@pytest.mark.parametrize(
    "args, match",
    [
        (["--steps", "0"], "argument --steps: must be an integer >= 1, got 0"),
        (["--batch", "0"], "argument --batch: must be an integer >= 1, got 0"),
        (["--holdout", "0"], "argument --holdout: must be an integer >= 1, got 0"),
        (["--learning-rate", "0"], "argument --learning-rate: must be a finite number > 0, got 0"),
        (["--alpha", "1.5"], "argument --alpha: must be a finite number in (0, 1], got 1.5"),
        (["--vertices", "-1"], "argument --vertices: must be an integer >= 0, got -1"),
        (["--tail", "-1"], "argument --tail: must be an integer >= 0, got -1"),
        (["--max-step", "0"], "argument --max-step: must be a finite number > 0, got 0"),
        (["--smoothing", "1.5"], "argument --smoothing: must be a finite number in [0, 1), got 1.5"),
        (["--margin-cap", "inf"], "argument --margin-cap: must be a finite number > 0, got inf"),
        (["--pressure-cap", "1.2"], "argument --pressure-cap: must be a finite number in (0, 1], got 1.2"),
        (["--pole-cap", "0"], "argument --pole-cap: must be a number > 0, got 0"),
        (["--controller", "pid"], "argument --controller: unknown controller 'pid'; choose from ['ijc', 'pismc']"),
        (["--gains", "IJC"], "--gains is for 'ijc', not --controller 'pismc'"),
        (["--gains", "RHP"], "poles must be real and negative (rad/s)"),
        (["--schedule", "1"], "argument --schedule: must be 0 (fixed gains) or a number of knots >= 2, got 1"),
        (["--roughness", "-1"], "argument --roughness: must be a finite number >= 0, got -1"),
        (["--tail", "4", "--reduce", "mean"], "--tail needs --reduce cvar"),
        (["--gains", "SCHED", "--schedule", "3"], "already scheduled"),
        (["--max-start-failures", "1.5"], "argument --max-start-failures: must be a finite number in [0, 1], got 1.5"),
        (["--baselines", "cma-es,simplex"], "argument --baselines: unknown baseline 'simplex'; choose from cma-es,"),
    ],
)
def test_tune_bad_input_is_named_before_anything_compiles(args, match, capsys, tmp_path):
    (tmp_path / "IJC").write_text('{"controller": "ijc", "poles": [-70, -87.5, -105]}')
    (tmp_path / "RHP").write_text('{"controller": "pismc", "poles": [-80, -100, 5]}')
    (tmp_path / "SCHED").write_text('{"controller": "pismc", "knots": [0, 3], "delta": [2e4, 3e4]}')
    args = [str(tmp_path / a) if a in ("IJC", "RHP", "SCHED") else a for a in args]
    assert match in _refused(["tune", "--out", str(tmp_path / "t"), "--quiet"] + args, capsys)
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
    assert flags["method"].choices == list(tuning.OPTIMISERS)  # every optimiser, by its name
    assert flags["max_start_failures"].default == tuning.DEFAULT_MAX_START_FAILURES
    from jaxhydro.cli.options import BASELINES

    assert tuple(BASELINES) == tuning.BASELINES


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


@pytest.mark.parametrize("verb", ["montecarlo", "tune"])
def test_an_interrupted_run_says_how_to_resume_in_one_line(verb, capsys, monkeypatch, tmp_path):
    """Ctrl-C during a study: one line naming --resume and the folder, exit status 130."""
    from jaxhydro.cli import montecarlo, tune

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr({"montecarlo": montecarlo, "tune": tune}[verb], "run", interrupted)
    status = cli.main([verb, "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert status == 130 and err == f"jaxhydro {verb}: interrupted; rerun with --resume to continue from {tmp_path / 'o'}"
