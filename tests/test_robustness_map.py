"""Robustness maps (`jaxhydro.studies.robustness_map`, `jaxhydro robustness-map`): each cell is
the single closed loop it stands for, the files agree with the map, bad grids are refused by
name before anything compiles.

Every map here shares one grid (2 bandwidths, 1 payload, 0.05 s), so that its batched
programs compile once per controller and delay for the whole file."""

import argparse
import csv
import itertools
import json

import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro.cli import options
from jaxhydro.cli import robustness_map as cli_map
from jaxhydro.reproduce import PAPER_MOTION
from jaxhydro.studies import robustness_map as rm

T_FINAL, DT = 0.05, 1e-3
BANDWIDTHS, DELAYS, PAYLOADS = [20.0, 40.0], [0, 1], [10.0]


@pytest.fixture(scope="module")
def ref():
    return jh.CycloidalReference(**PAPER_MOTION)


@pytest.fixture(scope="module")
def pismc(ref):
    return jh.PISMC.design(jh.default_plant(), ref)


@pytest.fixture(scope="module")
def small_map(ref, pismc):
    # axes given out of order: the map sorts them
    return rm.robustness_map({"pismc": pismc}, ref, bandwidths_hz=BANDWIDTHS[::-1], delays=DELAYS[::-1],
                             payloads=PAYLOADS, t_final=T_FINAL, dt=DT, progress=False)  # fmt: skip


def test_cells_equal_single_simulate_runs(small_map, ref, pismc):
    m = small_map
    assert m.max_error.shape == (1, 2, 2, 1)
    assert m.bandwidths_hz.tolist() == BANDWIDTHS and m.delays.tolist() == DELAYS
    substeps = jh.valve.substeps_for(jh.SecondOrderValve(2 * np.pi * max(BANDWIDTHS), 0.7), DT)
    assert m.settings["substeps"] == substeps == 3
    for (d, delay), (b, bw) in itertools.product(list(enumerate(DELAYS))[1:], enumerate(BANDWIDTHS)):  # one compile
        plant = jh.default_plant(PAYLOADS[0], valve=jh.SecondOrderValve(2 * np.pi * bw, 0.7))
        one = jh.simulate(plant, pismc, ref, T_FINAL, DT, substeps=substeps, delay=delay)
        assert m.status[0, d, b, 0] == int(one.status)
        assert m.chattering[0, d, b, 0] == bool(one.chattering)
        assert m.t_stop[0, d, b, 0] == pytest.approx(float(one.t_stop), abs=1e-12)
        assert abs(m.max_error[0, d, b, 0] - float(np.max(one.summary.max_error))) <= 1e-12
    assert np.all(np.isfinite(m.max_error)) and np.all(m.max_error > 0)
    assert np.array_equal(m.worst_max_error, m.max_error.max(-1))


def test_json_and_csv_hold_the_map(small_map, tmp_path):
    m = small_map
    js = json.loads(json.dumps(m.to_json(tmp_path / "map.json")))
    assert js == json.loads((tmp_path / "map.json").read_text())
    assert js["axes"] == {"delay_periods": DELAYS, "bandwidth_hz": BANDWIDTHS, "payload_kg": PAYLOADS}
    assert js["units"]["bandwidth_hz"] == "Hz" and js["units"]["max_error_rad"] == "rad"
    assert js["settings"] == {"valve": "second-order", "zeta_v": 0.7, "t_final_s": T_FINAL, "dt_s": DT, "substeps": 3}
    cell = js["controllers"]["pismc"]
    np.testing.assert_array_equal(np.array(cell["max_error_rad"], float), m.max_error[0])
    assert np.array(cell["status"]).shape == (2, 2, 1)
    assert cell["worst_over_payloads"]["failed"] == m.cell_failed[0].tolist()
    rows = list(csv.DictReader((m.to_csv(tmp_path / "map.csv")).open()))
    assert tuple(rows[0]) == rm.CSV_COLUMNS and len(rows) == 4
    for row in rows:
        d, b = DELAYS.index(int(row["delay_periods"])), BANDWIDTHS.index(float(row["bandwidth_hz"]))
        assert float(row["max_error_rad"]) == cell["max_error_rad"][d][b][0]  # full precision
        assert row["status"] == cell["status"][d][b][0] and row["controller"] == "pismc"
        assert row["chattering"] == str(cell["chattering"][d][b][0]) and float(row["payload_kg"]) == 10.0


def _made_up_map():
    """A 2-controller map with a failed, a chattering and a never-counted cell, built by hand."""
    shape = (2, 2, 3, 2)
    err = np.full(shape, 1e-3) * np.arange(1, 25).reshape(shape)
    status = np.zeros(shape, int)
    status[0, 1, 2, 1] = jh.Status.OVERPRESSURE
    err[1, 0, 0, 0] = np.inf  # stopped at its first sample
    status[1, 0, 0, 0] = jh.Status.NONFINITE
    chat = np.zeros(shape, bool)
    chat[1, 1, 1, 0] = True
    return rm.RobustnessMap(("pismc (paper gains)", "ijc"), np.array([20.0, 80.0, 400.0]), np.array([0, 2]),
                            np.array([0.0, 10.0]), err, status, chat, np.full(shape, 3.0),
                            dict(valve="first-order", zeta_v=None, t_final_s=3.0, dt_s=1e-3, substeps=21))  # fmt: skip


def test_failed_and_chattering_cells_are_marked_never_averaged(tmp_path):
    m = _made_up_map()
    assert m.cell_failed[0].tolist() == [[False, False, False], [False, False, True]]
    assert m.cell_chattering[1, 1].tolist() == [False, True, False]
    assert m.worst_max_error[0, 0, 1] == m.max_error[0, 0, 1].max()
    table = m.table().splitlines()
    assert table[5].split() == ["0", "|", "2", "4", "6"] and table[6].split()[-1] == "x"
    assert table[11].split()[2] == "x" and table[12].split()[3] == "22*"
    js = m.to_json()
    assert js["controllers"]["ijc"]["max_error_rad"][0][0][0] is None
    assert js["controllers"]["pismc (paper gains)"]["status"][1][2][1] == "pressure beyond supply"
    assert js["controllers"]["ijc"]["worst_over_payloads"]["max_error_rad"][0][0] is None
    fig = m.plot(tmp_path / "fig.png")
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(fig.axes) == 3  # two panels and the shared colour bar
    assert "valve bandwidth (Hz)" == fig.axes[0].get_xlabel() and "delay (control periods)" in fig.axes[0].get_ylabel()
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert texts.count("x") == 1 and "12" not in texts and "2" in texts  # values in mrad, the failed one not shown


def test_the_map_plots_a_png(small_map, tmp_path):
    small_map.plot(tmp_path / "map.png")
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(bandwidths_hz=[]), "bandwidths_hz must hold at least one value"),
        (dict(bandwidths_hz=[20, -5]), "bandwidths_hz must be > 0 Hz, got -5"),
        (dict(bandwidths_hz=[20, float("inf")]), r"bandwidths_hz must hold finite numbers \(Hz\), got inf"),
        (dict(bandwidths_hz=[20, 20]), "bandwidths_hz must hold distinct values"),
        (dict(delays=[0, 1.5]), r"delays must be integers >= 0 \(control periods\), got 1.5"),
        (dict(delays=[-1]), "delays must be integers >= 0"),
        (dict(delays=["1"]), "delays must hold finite numbers"),
        (dict(payloads=[-1.0]), "payloads must be >= 0 kg, got -1"),
        (dict(zeta_v=-0.1), "zeta_v must be a finite number >= 0, got -0.1"),
        (dict(valve="third-order"), "valve must be one of"),
        (dict(t_final=0.0505), "t_final .* must be a whole number of control periods"),
        (dict(dt=0.0), "dt must be a positive finite number"),
    ],
)
def test_bad_input_is_refused_by_name_before_anything_compiles(change, match, ref, pismc, monkeypatch):
    def must_not_run(*a, **k):
        raise AssertionError("a refused map started running")

    monkeypatch.setattr(rm, "simulate_batch", must_not_run)
    kw = dict(bandwidths_hz=BANDWIDTHS, delays=DELAYS, payloads=PAYLOADS, t_final=T_FINAL, dt=DT, progress=False)
    with pytest.raises(ValueError, match=match):
        rm.robustness_map({"pismc": pismc}, ref, **{**kw, **change})


def test_controllers_are_checked_before_anything_compiles(ref, monkeypatch):
    monkeypatch.setattr(rm, "simulate_batch", None)
    kw = dict(bandwidths_hz=BANDWIDTHS, delays=DELAYS, payloads=PAYLOADS, t_final=T_FINAL, dt=DT, progress=False)
    with pytest.raises(ValueError, match="controllers must be a dict of at least one name"):
        rm.robustness_map({}, ref, **kw)
    with pytest.raises(TypeError, match="controller must be a jaxhydro.AbstractController"):
        rm.robustness_map({"pismc": "not a controller"}, ref, **kw)
    with pytest.raises(TypeError, match="plant must be a jaxhydro.Plant"):
        rm.robustness_map({"pismc": "not a controller"}, ref, plant="arm", **kw)


def _parser():
    parser = options.Parser(prog="jaxhydro")
    cli_map.add_parser(parser.add_subparsers(dest="command"))
    return parser


@pytest.mark.parametrize(
    "args, match",
    [
        (["--bandwidths", "20,x"], "argument --bandwidths: must be a comma-separated list of finite numbers > 0 (Hz), "
         "got 'x' in '20,x'"),
        (["--bandwidths", "20,-5"], "argument --bandwidths: must be a comma-separated list of finite numbers > 0 (Hz)"),
        (["--bandwidths", ""], "argument --bandwidths: must be a comma-separated list of finite numbers > 0 (Hz), got ''"),
        (["--bandwidths", "20,20"], "argument --bandwidths: must be a comma-separated list of finite numbers > 0 (Hz), "
         "each once"),
        (["--delays", "0,1.5"], "argument --delays: must be a comma-separated list of integers >= 0 (control periods)"),
        (["--delays", "0,,1"], "argument --delays: must be a comma-separated list of integers >= 0"),
        (["--payloads", "-1"], "argument --payloads: must be a comma-separated list of finite numbers >= 0 (kg)"),
        (["--zeta-v", "-1"], "argument --zeta-v: must be a finite number >= 0, got -1"),
        (["--valve", "ideal"], "argument --valve: invalid choice: 'ideal'"),
    ],
)
def test_the_verb_refuses_bad_lists_in_one_line(args, match, capsys):
    with pytest.raises(SystemExit) as exc:
        _parser().parse_args(["robustness-map"] + args)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.count("\n") == 1 and match in err, err


def test_the_verb_end_to_end(tmp_path, capsys):
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({"controller": "pismc", "delta": 3.0e4}))
    out = tmp_path / "map"
    args = _parser().parse_args(["robustness-map", "--out", str(out), "--bandwidths", "40,20", "--delays", "0",
                                 "--payloads", "10", "--t-final", str(T_FINAL), "--gains", str(gains), "--quiet"])  # fmt: skip
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    js = json.loads((out / "map.json").read_text())
    names = ["pismc (paper gains)", "pismc (tuned)", "ijc"]
    assert list(js["controllers"]) == names and all(n in printed for n in names)
    assert js["axes"] == {"delay_periods": [0], "bandwidth_hz": BANDWIDTHS, "payload_kg": PAYLOADS}
    rows = list(csv.DictReader((out / "map.csv").open()))
    assert len(rows) == 6 and {r["controller"] for r in rows} == set(names)
    assert (out / "fig_map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "written to" in printed and "valve bandwidth, Hz" in printed
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    bad = _parser().parse_args(["robustness-map", "--out", str(a_file), "--quiet"])
    assert bad.func(bad) == 2
    assert capsys.readouterr().err == f"jaxhydro robustness-map: --out {a_file}: it is a file, not a folder\n"


def test_argparse_lists_parse_to_values():
    args = _parser().parse_args(["robustness-map"])
    assert args.bandwidths == [20.0, 40.0, 60.0, 80.0, 120.0, 200.0, 400.0]
    assert args.delays == [0, 1, 2, 3] and args.payloads == [0.0, 5.0, 10.0]
    assert isinstance(cli_map.delays("2, 3")[0], int)
    with pytest.raises(argparse.ArgumentTypeError):
        cli_map.payloads("nan")
