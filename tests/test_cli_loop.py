"""The real loop on the command line: the loop file (`jaxhydro.loop.Loop`), the flags that
override it, one-line refusals before any work, and what each verb records."""

import json

import numpy as np
import pytest
from test_cli import _refused  # the command line's one-line refusal, as test_cli checks it

import jaxhydro as jh
from jaxhydro import cli
from jaxhydro.cli import options
from jaxhydro.loop import ESTIMATORS, Loop
from jaxhydro.studies.montecarlo import fingerprint

LOOP = {"valve": {"model": "second-order", "omega_v": 502.0, "zeta_v": 0.7},
        "delay": 1,
        "friction": {"coulomb": 0.02, "speed_scale": 0.01},
        "sensors": {"angle_resolution": 6e-6, "angle_noise": 0.0, "pressure_noise": 2e4},
        "estimator": {"model": "filtered-difference", "cutoff": 400.0}}  # fmt: skip


@pytest.fixture(autouse=True)
def _no_side_effects(monkeypatch):
    """cli.main sets XLA_FLAGS and JAX's persistent cache when they are unset: not here."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    monkeypatch.setenv("JAXHYDRO_XLA_CACHE", "0")


def _file(tmp_path, name, content) -> str:
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return str(path)


def _args(argv):
    return cli.build_parser().parse_args(["montecarlo"] + argv)


# --- the loop file ----------------------------------------------------------------------
def test_a_loop_file_round_trips_and_applies_to_the_plant(tmp_path):
    loop = Loop.from_file(_file(tmp_path, "loop.json", LOOP))
    assert loop.delay == 1 and isinstance(loop.estimator, jh.FilteredDifference) and not loop.ideal
    d = loop.to_dict()
    assert d["valve"] == LOOP["valve"] and d["sensors"] == LOOP["sensors"] and d["estimator"] == LOOP["estimator"]
    assert d["friction"]["coulomb"] == 0.02 and d["friction"]["viscous"] == 0.0  # every parameter, defaults too
    assert Loop.from_file(_file(tmp_path, "again.json", d)).to_dict() == d
    assert loop.describe() == ("second-order valve 79.9 Hz (zeta 0.7), delay 1, friction (coulomb 0.02 N m, "
                               "speed scale 0.01 rad/s), sensors (resolution 6e-06 rad, pressure noise 2e+04 Pa), "
                               "filtered-difference 400 Hz")  # fmt: skip
    assert loop.options == {"delay": 1, "estimator": loop.estimator} and not loop.continuous
    plant = loop.apply(jh.default_plant())
    assert isinstance(plant.actuators.valve, jh.SecondOrderValve) and float(plant.actuators.friction.coulomb) == 0.02
    assert float(plant.sensors.pressure_noise) == 2e4
    # per joint: a list of one value per joint
    per_joint = Loop.from_dict({"valve": {"model": "first-order", "omega_v": [400.0, 500.0, 600.0]}})
    assert per_joint.to_dict()["valve"]["omega_v"] == [400.0, 500.0, 600.0]
    assert "first-order valve 63.7/79.6/95.5 Hz" == per_joint.describe()


def test_the_ideal_loop_changes_nothing():
    plant = jh.default_plant()
    ideal = Loop.from_dict({"valve": {"model": "ideal"}, "delay": 0, "sensors": {"angle_noise": 0.0},
                            "estimator": {"model": "exact"}, "friction": {}})  # fmt: skip
    for loop in (Loop(), ideal, options.loop_from(_args([]))):
        assert loop.ideal and loop.continuous and loop.to_dict() == {} and loop.options == {}
        assert fingerprint(loop.apply(plant)) == fingerprint(plant)  # the study's configs stay as they were
    assert Loop().describe().startswith("the paper's ideal loop")


@pytest.mark.parametrize(
    "d, match",
    [
        ({"valves": {}}, "loop file L: unknown key 'valves'; allowed: valve, delay, friction, sensors, estimator"),
        ({"valve": {"model": "third-order"}}, "unknown valve.model 'third-order'; choose from ideal, first-order,"),
        ({"valve": {"omega_v": 500}}, "valve.model is missing"),
        ({"valve": {"model": "second-order", "omega_v": -1.0}},
         "loop file L: valve.omega_v must be finite and in (0, inf) rad/s, got -1.0"),
        ({"valve": {"model": "first-order"}}, "a first-order valve needs valve.omega_v (rad/s)"),
        ({"valve": {"model": "first-order", "omega_v": 500, "zeta_v": 0.7}},
         "unknown key valve.zeta_v for a first-order valve; allowed: omega_v"),
        ({"valve": {"model": "second-order", "omega_v": "fast"}}, "valve.omega_v must be a number or a list"),
        ({"delay": 1.5}, "delay must be a whole number of control periods >= 0, got 1.5"),
        ({"delay": -1}, "delay must be a whole number of control periods >= 0, got -1"),
        ({"friction": {"coulomb": -0.1}}, "friction.coulomb must be finite and in [0, inf) N m, got -0.1"),
        ({"sensors": {"angle_noise": float("nan")}}, "sensors.angle_noise must be finite and in [0, inf) rad"),
        ({"sensors": {"pressure_noise": -1}}, "sensors.pressure_noise must be finite and in [0, inf) Pa, got -1.0"),
        ({"sensors": {"noise": 1}}, "unknown key sensors.noise for sensors; allowed: angle_resolution,"),
        ({"estimator": {"model": "kalman"}}, "unknown estimator.model 'kalman'; choose from exact,"),
        ({"estimator": {"model": "levant"}}, "the levant estimator needs estimator.lipschitz (rad/s^3)"),
        ({"estimator": {"model": "filtered-difference", "cutoff": 0}},
         "estimator.cutoff must be finite and in (0, inf) Hz, got 0.0"),
    ],
)
def test_a_bad_loop_entry_is_one_line_naming_its_key(d, match):
    with pytest.raises(ValueError) as exc:
        Loop.from_dict(d, source="loop file L")
    assert match in str(exc.value) and "\n" not in str(exc.value)


# --- the flags ----------------------------------------------------------------------------
def test_the_flags_override_the_loop_file(tmp_path):
    f = _file(tmp_path, "loop.json", LOOP)
    loop = options.loop_from(_args(["--loop", f, "--omega-v", "600", "--delay", "0", "--estimator", "exact"]))
    assert float(loop.valve.omega_v) == 600.0 and float(loop.valve.zeta_v) == 0.7
    assert loop.delay == 0 and loop.estimator is None and loop.sensors is not None
    # another valve model keeps the file's parameters that it takes
    loop = options.loop_from(_args(["--loop", f, "--valve", "first-order"]))
    assert loop.to_dict()["valve"] == {"model": "first-order", "omega_v": 502.0}
    assert options.loop_from(_args(["--loop", f, "--valve", "ideal"])).valve is None
    # flags alone
    loop = options.loop_from(_args(["--valve", "second-order", "--omega-v", "800", "--zeta-v", "0.5", "--delay", "2",
                                    "--sensors", '{"angle_resolution": 1e-5}']))  # fmt: skip
    assert loop.to_dict() == {"valve": {"model": "second-order", "omega_v": 800.0, "zeta_v": 0.5}, "delay": 2,
                              "sensors": {"angle_resolution": 1e-5, "angle_noise": 0.0, "pressure_noise": 0.0}}


@pytest.mark.skipif("pressure" not in ESTIMATORS, reason="this jaxhydro has no pressure observer")
def test_the_pressure_observer_computes_with_the_nominal_model():
    loop = options.loop_from(_args(["--estimator", "pressure"]))
    assert isinstance(loop.estimator.model, jh.Plant)
    assert fingerprint(loop.estimator.model) == fingerprint(jh.default_plant())
    assert loop.to_dict()["estimator"]["model"] == "pressure"
    assert Loop.from_dict(loop.to_dict()).to_dict() == loop.to_dict()


@pytest.mark.parametrize(
    "args, match",
    [
        (["--omega-v", "500"], "jaxhydro {verb}: --omega-v needs --valve first-order or second-order (or a valve in "
                               "--loop)\n"),
        (["--omega-v", "-1"], "argument --omega-v: must be a finite number > 0 rad/s, got -1"),
        (["--valve", "first-order", "--omega-v", "500", "--zeta-v", "0.5"], "--zeta-v needs --valve second-order"),
        (["--zeta-v", "-0.1", "--valve", "second-order"], "argument --zeta-v: must be a finite number >= 0, got -0.1"),
        (["--valve", "first-order"], "--valve first-order needs --omega-v RAD_S (or valve.omega_v in --loop)"),
        (["--valve", "spool"], "argument --valve: invalid choice: 'spool'"),
        (["--delay", "1.5"], "argument --delay: must be an integer >= 0, got '1.5'"),
        (["--delay", "-1"], "argument --delay: must be an integer >= 0, got -1"),
        (["--estimator", "kalman"], "argument --estimator: invalid choice: 'kalman'"),
        (["--estimator", "levant"], "--estimator levant: the levant estimator needs estimator.lipschitz (rad/s^3)"),
        (["--sensors", '{"angle_noise": -1}'],
         "argument --sensors: --sensors (inline): sensors.angle_noise must be finite and in [0, inf) rad, got -1.0"),
        (["--sensors", "no_such_sensors.json"], "argument --sensors: sensors file no_such_sensors.json does not exist"),
        (["--loop", "no_such_loop.json"], "argument --loop: loop file no_such_loop.json does not exist"),
        (["--loop", "NOTJSON"], "argument --loop: loop file NOTJSON: not valid JSON"),
        (["--loop", "LIST"], "argument --loop: loop file LIST must hold a JSON object, got list"),
        (["--loop", "BAD"], "loop file BAD: valve.omega_v must be finite and in (0, inf) rad/s, got -1.0"),
        (["--loop", '{"delay": 1, "estimator": {"model": "levant", "lipschitz": 0}}'],
         "--loop (inline): estimator.lipschitz must be finite and in (0, inf) rad/s^3, got 0.0"),
        (["--loop", '{"valve": {"model": "first-order", "omega_v": [400, 500]}}'],
         "--loop (inline): valve.omega_v must be a number or a list of 3 (one per joint), got shape (2,)"),
    ],
)
@pytest.mark.parametrize("verb", ["montecarlo", "tune", "reproduce"])
def test_a_bad_loop_option_is_refused_in_one_line_before_any_work(verb, args, match, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _file(tmp_path, "NOTJSON", "{not json")
    _file(tmp_path, "LIST", [1, 2])
    _file(tmp_path, "BAD", {"valve": {"model": "second-order", "omega_v": -1.0}})
    err = _refused([verb, "--out", str(tmp_path / "o")] + args, capsys)
    assert match.format(verb=verb) in err, err
    assert not (tmp_path / "o").exists()


def test_every_verb_has_the_loop_options():
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command").choices
    for verb in ("reproduce", "montecarlo", "tune"):
        flags = {s for a in sub[verb]._actions for s in a.option_strings}
        assert {"--loop", "--valve", "--omega-v", "--zeta-v", "--delay", "--sensors", "--estimator"} <= flags, verb


# --- what the verbs run and record --------------------------------------------------------
MC = ["montecarlo", "--samples", "4", "--chunk", "4", "--controllers", "pismc", "--gradient-for", "none",
      "--t-final", "0.1", "--uncertainty", '{"payload": {"dist": "uniform", "low": 0, "high": 10}}', "--quiet"]  # fmt: skip


def test_montecarlo_runs_the_loop_records_it_and_refuses_another_on_resume(tmp_path, capsys):
    loop_file = _file(tmp_path, "loop.json", {"valve": {"model": "first-order", "omega_v": 502.0}, "delay": 1,
                                              "estimator": {"model": "filtered-difference", "cutoff": 400.0}})  # fmt: skip
    out = tmp_path / "mc"
    assert cli.main(MC + ["--loop", loop_file, "--out", str(out)]) == 0, capsys.readouterr().err
    loop = Loop.from_file(loop_file)
    assert json.loads((out / "loop.json").read_text()) == loop.to_dict()  # reads back with --loop
    summary = json.loads((out / "summary.json").read_text())
    assert summary["loop"] == {"file": loop.to_dict(), "description": loop.describe()}
    config = json.loads((out / "config.json").read_text())
    assert config["delay"] == 1 and config["estimator"].startswith("FilteredDifference:")
    s = summary["controllers"]["pismc"]
    assert s["n_finished"] == 4 and np.isfinite(s["worst_joint_max_error_rad"]["max"])
    capsys.readouterr()

    # another loop: refused by name, nothing changed
    before = {p.name: p.stat().st_mtime_ns for p in out.rglob("*")}
    err = _refused(MC + ["--loop", str(out / "loop.json"), "--omega-v", "600", "--out", str(out), "--resume"], capsys)
    assert err == (f"jaxhydro montecarlo: cannot resume into {str(out)!r}: it was made with "
                   "loop.valve.omega_v=502, not 600; nothing there was changed\n")  # fmt: skip
    err = _refused(MC + ["--out", str(out), "--resume"], capsys)  # the paper's loop
    assert "it was made with loop={\"valve\": " in err and ", not {}" in err
    assert {p.name: p.stat().st_mtime_ns for p in out.rglob("*")} == before
    # the same loop resumes (every chunk read back)
    assert cli.main(MC + ["--loop", str(out / "loop.json"), "--out", str(out), "--resume"]) == 0
    assert json.loads((out / "summary.json").read_text())["samples_resumed"] == 4


def test_a_study_of_the_paper_loop_cannot_resume_on_a_real_loop(tmp_path, capsys):
    out = tmp_path / "mc"
    out.mkdir()
    (out / "config.json").write_text("{}")  # a started study of the paper's loop: no loop.json
    err = _refused(MC + ["--delay", "1", "--out", str(out), "--resume"], capsys)
    assert err.endswith("it was made with loop={}, not {\"delay\": 1}; nothing there was changed\n")
    (out / "checkpoint.json").write_text("{}")  # and a tuning's
    err = _refused(["tune", "--delay", "1", "--out", str(out), "--resume", "--quiet"], capsys)
    assert err == (f"jaxhydro tune: --resume: {str(out)!r} was made with loop={{}}, not {{\"delay\": 1}} "
                   "(start a new --out or drop --resume)\n")  # fmt: skip


def test_a_study_refused_before_it_starts_leaves_no_loop_record(tmp_path, capsys):
    out = tmp_path / "mc"
    no_valve = '{"omega_v": {"dist": "uniform", "low": 377, "high": 1257}}'  # refused once the study is set up
    err = _refused(MC + ["--delay", "1", "--uncertainty", no_valve, "--out", str(out)], capsys)
    assert "uncertainty on 'omega_v': the nominal plant's valve (IdealValve) has no omega_v" in err
    assert not out.exists()


def test_reproduce_runs_the_paper_study_through_the_loop(tmp_path, capsys, monkeypatch):
    """The whole study takes about a minute (it compiles some forty programs), so here the
    command line's loop reaches `reproduce.run`, and `skipped_checks` says what it skips."""
    from jaxhydro import reproduce

    seen, real_run = {}, reproduce.run

    def fake_run(out, gains=None, loop=None):
        seen.update(out=out, loop=loop)
        return {"checks": {}}

    monkeypatch.setattr(reproduce, "run", fake_run)
    assert cli.main(["reproduce", "--delay", "1", "--out", str(tmp_path / "r")]) == 0
    assert seen["loop"].to_dict() == {"delay": 1}
    assert cli.main(["reproduce", "--out", str(tmp_path / "r")]) == 0
    assert seen["loop"].ideal

    assert reproduce.skipped_checks(Loop()) == {}
    assert reproduce.skipped_checks(Loop.from_dict({"friction": {"coulomb": 0.02}})) == {}  # continuous mode runs it
    skipped = reproduce.skipped_checks(Loop(delay=1, estimator=jh.FilteredDifference(400.0)))
    assert list(skipped) == [reproduce.CONTINUOUS_CHECK]
    assert skipped[reproduce.CONTINUOUS_CHECK] == "it needs the continuous-time rollout, which cannot run a delay and an estimator"
    with pytest.raises(TypeError, match="loop must be a jaxhydro.loop.Loop or None"):
        real_run(tmp_path / "r2", log=lambda *_: None, loop={"delay": 1})
    assert not (tmp_path / "r2").exists()
