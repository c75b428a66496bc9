"""Monte Carlo studies: reproducibility, chunking, failures, resume after a kill, two
processes, and the gradient studies (short horizons: the physics bars are benchmarks)."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro.reproduce import PAPER_MOTION
from jaxhydro.studies import (
    Normal,
    Uncertainty,
    Uniform,
    gains,
    monte_carlo,
    montecarlo,
    robustness,
    worstcase,
)

T_SHORT = 0.2
REF = jh.CycloidalReference(**PAPER_MOTION)


@pytest.fixture(scope="module")
def pismc(plant0):
    return {"pismc": gains.design("pismc", plant0, REF)}


def _assert_metrics_equal(a, b, rtol):
    assert a.keys() == b.keys()
    for n in a:
        if a[n].dtype.kind in "biu":
            np.testing.assert_array_equal(a[n], b[n], err_msg=n)
        else:
            # a float32 field (the saved error) can round a 1e-16 difference to one ulp apart
            tol = max(rtol, 2 * float(np.finfo(a[n].dtype).eps))
            np.testing.assert_allclose(a[n], b[n], rtol=tol, atol=1e-300, err_msg=n)


def test_same_seed_same_results_and_chunking_does_not_matter(plant0, pismc):
    unc = Uncertainty.paper_default()
    kw = dict(t_final=T_SHORT, progress=False, seed=3)
    a = monte_carlo(plant0, pismc, REF, unc, 10, chunk=4, **kw)  # 3 chunks, the last one padded
    b = monte_carlo(plant0, pismc, REF, unc, 10, chunk=4, **kw)
    c = monte_carlo(plant0, pismc, REF, unc, 10, chunk=10, **kw)
    for n in a.values:
        np.testing.assert_array_equal(a.values[n], b.values[n])
        np.testing.assert_array_equal(a.values[n], c.values[n])
    _assert_metrics_equal(a.metrics["pismc"], b.metrics["pismc"], rtol=0)  # bitwise on one machine
    _assert_metrics_equal(a.metrics["pismc"], c.metrics["pismc"], rtol=1e-12)
    assert a.summary["controllers"] == b.summary["controllers"]
    s = a.summary["controllers"]["pismc"]
    assert s["n_finished"] == 10 and s["n_failed"] == 0
    worst = a.metrics["pismc"]["max_error"].max(axis=1)
    assert s["worst_joint_max_error_rad"]["max"] == worst.max()
    assert s["worst_sample"]["payload"] == a.values["payload"][np.argmax(worst)]
    # where the wall clock went: tracing, the first chunk (with compilation), the steady rest
    t = a.summary["timing"]
    assert 0 < t["trace_s"] and 0 < t["first_chunk_s"] and t["trace_s"] + t["first_chunk_s"] < a.summary["wall_s"]
    rest = a.summary["wall_s"] - t["trace_s"] - t["first_chunk_s"]  # the 2 chunks after the first, 6 samples
    assert t["steady_trajectories_per_s"] * rest == pytest.approx(6, rel=0.05)
    assert c.summary["timing"]["steady_trajectories_per_s"] is None  # one chunk: no steady state


@pytest.fixture(scope="module")
def failing(plant0, pismc, tmp_path_factory):
    """16 samples, some rejected, some beyond the supply pressure, written to a folder:
    payload from a wide normal (negative ones are rejected, not clipped), Ps far below
    nominal (|P_L| beyond the supply), Kt per joint."""
    unc = Uncertainty(payload=Normal(3.0, 4.0), Ps=Uniform(0.01, 1.0, relative=True),
                      Kt=Normal(1.0, 0.05, relative=True, per_joint=True))  # fmt: skip
    out = tmp_path_factory.mktemp("failing") / "mc"
    return monte_carlo(plant0, pismc, REF, unc, 16, chunk=16, t_final=T_SHORT, progress=False, out=out)


def test_failed_and_rejected_samples_are_counted_and_left_out(failing):
    r = failing
    m, s = r.metrics["pismc"], r.summary["controllers"]["pismc"]
    status = m["status"]
    rejected = r.values["payload"] < 0
    np.testing.assert_array_equal(status == montecarlo.REJECTED, rejected)
    assert np.isnan(m["max_error"][rejected]).all() and np.isnan(m["t_stop"][rejected]).all()  # never simulated
    assert rejected.any() and (status == jh.Status.OVERPRESSURE).any() and (status == jh.Status.FINISHED).any()
    assert s["failures"]["rejected"] == rejected.sum()
    assert s["failures"]["overpressure"] == (status == jh.Status.OVERPRESSURE).sum()
    assert s["n_failed"] == sum(s["failures"].values()) == (status != 0).sum()
    ok = status == 0
    worst = m["max_error"].max(axis=1)
    assert s["worst_joint_max_error_rad"]["mean"] == pytest.approx(worst[ok].mean(), rel=1e-12)
    assert s["worst_joint_max_error_rad"]["q95"] == pytest.approx(np.quantile(worst[ok], 0.95), rel=1e-12)
    assert np.isfinite(list(s["worst_joint_rms_error_rad"].values())).all()


def _columns_match(table, r):
    """`table` (column name -> sequence, one entry per sample) holds `r`'s arrays."""
    m, n = r.metrics["pismc"], len(r.metrics["pismc"]["status"])
    np.testing.assert_array_equal(np.asarray(table["sample"], int), np.arange(n))
    np.testing.assert_array_equal(np.asarray(table["payload"], float), r.values["payload"])
    assert r.values["Kt"].shape == (n, 3)
    for j in range(3):
        np.testing.assert_array_equal(np.asarray(table[f"Kt.j{j + 1}"], float), r.values["Kt"][:, j])
        for metric in ("max_error", "rms_error", "peak_load_pressure"):
            np.testing.assert_array_equal(np.asarray(table[f"pismc.{metric}.j{j + 1}"], float), m[metric][:, j])
    assert list(table["pismc.status"]) == [jh.Status(int(c)).label for c in m["status"]]
    np.testing.assert_array_equal(np.asarray(table["pismc.t_stop"], float), m["t_stop"])


def test_samples_csv_and_dataframe_hold_every_sample(failing):
    import csv

    pd = pytest.importorskip("pandas")
    r = failing
    with open(r.out / "samples.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 16 and list(rows[0]) == list(montecarlo.sample_columns(r.values, r.metrics))
    _columns_match({k: [row[k] for row in rows] for k in rows[0]}, r)  # full precision, "nan" for NaN
    assert {"finished", "rejected", "pressure beyond supply"} <= {row["pismc.status"] for row in rows}
    df = r.to_dataframe()
    assert df.index.name == "sample" and len(df) == 16
    _columns_match({"sample": df.index, **{k: df[k] for k in df.columns}}, r)
    pd.testing.assert_frame_equal(pd.read_csv(r.out / "samples.csv", index_col="sample"), df)


def test_dataframe_without_pandas_says_how_to_get_it(failing, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # `import pandas` then raises ImportError
    with pytest.raises(ImportError, match=re.escape("pip install jaxhydro[pandas]")):
        failing.to_dataframe()


def test_bad_settings_fail_before_compiling(plant0, pismc, tmp_path):
    unc = Uncertainty.paper_default()
    afile = tmp_path / "afile"
    afile.write_text("")
    with pytest.raises(ValueError, match=r"^out '.*afile/sub': .*afile is a file, not a folder$"):
        monte_carlo(plant0, pismc, REF, unc, 10, out=afile / "sub")
    with pytest.raises(ValueError, match=r"^out '.*afile': it is a file, not a folder$"):
        robustness.run(plant0, pismc, REF, unc, 10, out=afile)
    with pytest.raises(ValueError, match="n_samples must be an integer >= 1"):
        monte_carlo(plant0, pismc, REF, unc, 0)
    with pytest.raises(ValueError, match="chunk=100000000 needs about .* use a chunk <="):
        monte_carlo(plant0, pismc, REF, unc, 10, chunk=100_000_000)
    with pytest.raises(TypeError, match="uncertainty must be a jaxhydro.Uncertainty"):
        monte_carlo(plant0, pismc, REF, {"payload": 1}, 10)


# --- the command line: a real kill, resume, refusals, two processes ------------------
N, CHUNK, T_CLI = 48, 4, 1.0
CLI = [sys.executable, "-m", "jaxhydro.cli", "montecarlo", "--samples", str(N), "--chunk", str(CHUNK),
       "--controllers", "pismc", "--gradient-for", "none", "--t-final", str(T_CLI), "--quiet"]  # fmt: skip


def _env(devices):
    # this run's XLA flags with `devices` host devices; the CLI's own XLA cache off, so the
    # subprocesses use only the run's (JAX_COMPILATION_CACHE_DIR, inherited from conftest.py)
    flags = re.sub(r"--xla_force_host_platform_device_count=\d+", "", os.environ.get("XLA_FLAGS", ""))
    flags = f"{flags} --xla_force_host_platform_device_count={devices}".strip()
    return {**os.environ, "XLA_FLAGS": flags, "JAXHYDRO_XLA_CACHE": "0"}


def _chunks(out):
    return sorted((out / "chunks").glob("chunk_*[0-9].npz"))


def _per_sample(out):
    parts = [montecarlo._load_chunk(p)[2]["pismc"] for p in _chunks(out)]
    return {n: np.concatenate([p[n] for p in parts]) for n in parts[0]}


@pytest.fixture(scope="module")
def in_process(plant0, pismc):
    """The same study in this process, on one device."""
    return monte_carlo(plant0, pismc, REF, Uncertainty.paper_default(), N, chunk=CHUNK, t_final=T_CLI, progress=False)


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path, plant0, pismc, in_process):
    out = tmp_path / "mc"
    proc = subprocess.Popen(CLI + ["--out", str(out)], env=_env(2), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while not _chunks(out) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = _chunks(out)
    assert 1 <= len(done) < N // CHUNK, f"the kill should land mid-run ({len(done)} chunks on disk)"
    before = {p.name: p.stat().st_mtime_ns for p in done}

    # the CLI's study, resumed through the API (on one device, where the killed run had two);
    # refusals first: they leave everything on disk as it was
    unc, kw = Uncertainty.paper_default(), dict(chunk=CHUNK, t_final=T_CLI, progress=False, out=out)
    with pytest.raises(ValueError, match="already holds a study"):
        monte_carlo(plant0, pismc, REF, unc, N, **kw)
    with pytest.raises(ValueError, match=r"it was made with seed=0, not 1; nothing there was changed"):
        monte_carlo(plant0, pismc, REF, unc, N, seed=1, resume=True, **kw)
    with pytest.raises(ValueError, match=rf"made with n_samples={N}, not {N + 1}; uncertainty.payload.high=10, not 5; "
                       r'uncertainty.Bm=\{"dist": "uniform".*, not \(none\); .*nothing there was changed'):
        monte_carlo(plant0, pismc, REF, Uncertainty(payload=Uniform(0, 5)), N + 1, resume=True, **kw)
    assert {p.name: p.stat().st_mtime_ns for p in _chunks(out)} == before
    resumed = monte_carlo(plant0, pismc, REF, unc, N, resume=True, **kw)
    assert {p.name: p.stat().st_mtime_ns for p in done} == before  # finished chunks were not recomputed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples_resumed"] == len(done) * CHUNK and summary == resumed.summary
    # two sessions, the first sharded over 2 devices = one device, uninterrupted
    _assert_metrics_equal(_per_sample(out), in_process.metrics["pismc"], rtol=1e-8)
    assert _close(summary["controllers"], in_process.summary["controllers"])


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_give_the_summary_of_one(tmp_path, in_process):
    out = tmp_path / "mc2"
    coord = f"127.0.0.1:{_free_port()}"
    procs = [
        subprocess.Popen(CLI + ["--out", str(out), "--coordinator", coord, "--num-processes", "2", "--process-id",
                                str(i)], env=_env(1), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for i in range(2)
    ]  # fmt: skip
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    summary = json.loads((out / "summary.json").read_text())
    assert summary["processes"] == 2 and summary["devices"] == 2
    _assert_metrics_equal(_per_sample(out), in_process.metrics["pismc"], rtol=1e-8)
    one, two = in_process.summary["controllers"]["pismc"], summary["controllers"]["pismc"]
    assert json.dumps(one, sort_keys=True) == json.dumps(two, sort_keys=True) or _close(one, two)


def _close(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return a == pytest.approx(b, rel=1e-8)
    return a == b


# --- gradient studies -------------------------------------------------------------
def test_gradients_run_in_segments_where_the_per_step_scheme_would_keep_too_much(plant0, pismc):
    """The reverse-mode scheme follows the memory the per-step scheme would keep (batch x
    periods x `BYTES_PER_SAMPLE_STEP`), not the horizon alone: the default batch over the
    paper's 3 s stays per step, a batch of 1,024 over 20 s goes to segments, and the switch
    sits where the estimate crosses `SEGMENTS_FROM_BYTES`."""
    unc = Uncertainty.paper_default()
    per_step = lambda steps, batch: steps * batch * worstcase.BYTES_PER_SAMPLE_STEP
    edge = int(worstcase.SEGMENTS_FROM_BYTES // (64 * worstcase.BYTES_PER_SAMPLE_STEP))
    assert per_step(edge, 64) <= worstcase.SEGMENTS_FROM_BYTES < per_step(edge + 1, 64)
    assert not worstcase.use_segments(edge) and worstcase.use_segments(edge + 1)  # the default batch: 64
    assert not worstcase.use_segments(edge, 64) and worstcase.use_segments(edge // 16 + 1, 1024)
    assert not worstcase.use_segments(3_000) and worstcase.use_segments(20_000, 1024)
    for batch, segments in ((None, False), (10**7, True)):  # 10^7 samples over T_SHORT: 1.3 TB
        ro = worstcase.gradient_rollout(plant0, pismc["pismc"], REF, unc, T_SHORT, batch=batch)
        assert ro.cfg.checkpoint is segments
        assert ro.cfg.save_every == ro.cfg.n_steps  # nothing saved along the way


def test_sensitivity_matches_central_differences_and_ascent_never_loses(plant0, pismc):
    unc = Uncertainty.paper_default()
    ro = worstcase.gradient_rollout(plant0, pismc["pismc"], REF, unc, T_SHORT)
    draws = unc.draws(jax.random.PRNGKey(0), np.arange(5), plant0)
    # two batches (one padded), one compiled shape; batch 4 and T_SHORT as in notebook 02's small
    # version, which then loads this compiled program from the run's XLA cache
    rows = worstcase.sensitivity(ro, unc, draws, batch=4)
    assert [abs(r["effect_rad"]) for r in rows] == sorted((abs(r["effect_rad"]) for r in rows), reverse=True)
    for r in rows:
        if r["parameter"] in ("payload", "Kt"):
            h = 1e-4 * r["spread"]
            up = worstcase.mean_rms(ro, unc, draws, {r["parameter"]: h}, batch=4)
            down = worstcase.mean_rms(ro, unc, draws, {r["parameter"]: -h}, batch=4)
            assert r["gradient"] == pytest.approx((up - down) / (2 * h), rel=1e-4)
    wc = worstcase.worst_case(ro, unc, {n: v[:4] for n, v in draws.items()}, steps=3)
    start = wc["history"][0]
    assert np.all(wc["objective"] >= start) and np.all(np.isfinite(wc["objective"]))
    assert wc["objective"].max() > start.max()  # the ascent found a worse plant
    box = unc.draw_box(plant0)
    for n, (lo, hi) in box.items():
        assert np.all((wc["draws"][n] >= lo - 1e-12) & (wc["draws"][n] <= hi + 1e-12))


def test_worst_case_starts_from_the_worst_of_samples_and_vertices(plant0, pismc):
    """The study's worst case scores the worst samples and the box's vertices, ascends from
    the worst of them, never ends below its best start, and counts every rollout."""
    unc = Uncertainty.paper_default()
    mc = monte_carlo(plant0, pismc, REF, unc, 6, chunk=6, t_final=T_SHORT, progress=False)
    out = robustness.gradient_studies(plant0, pismc["pismc"], REF, unc, mc, "pismc", starts=4, steps=1, vertices=8,
                                      sensitivity_batch=0, progress=False, log=lambda *_: None)  # fmt: skip
    wc = out["worst_case"]
    assert wc["vertices_scored"] == 8 and len(wc["starts"]) == 4
    assert wc["rollouts"] == (4 + 8) + 4 * (1 + 1)  # the candidates scored, then 4 starts x (steps + 1)
    assert wc["found"] >= wc["worst_sampled"] * (1 - 1e-9)  # at least the worst sample (no chattering here)
    assert wc["found"] == pytest.approx(max(wc["per_start"]))


def test_balanced_chunks_keep_the_count_and_cap_and_drop_the_padding():
    for n in (1, 5, 7, 10, 48, 1000, 10_000, 20_001):
        for chunk in (1, 3, 4, 1024, 2048):
            for d in (1, 2, 4):
                k = montecarlo.balanced_chunk(n, chunk, d)
                chunks = -(-n // k)
                assert k <= max(chunk, d) and chunks == -(-n // chunk)  # never larger, never more chunks
                assert chunks * k - n < chunks * d  # padding below one device row per chunk
    assert montecarlo.balanced_chunk(10_000, 2048, 2) == 2000


def test_the_terminal_table_counts_rejected_apart_from_failed():
    """Rejected samples (parameters out of range, never simulated) are not failures of a controller."""
    from jaxhydro.studies import robustness

    stats = dict(q50=1e-3, q99=2e-3, max=3e-3)
    summary = dict(n_samples=10, wall_s=1.0, trajectories_per_s=10.0, controllers={"pismc": dict(
        n_finished=6, n_failed=4, failures={"overpressure": 1, "rejected": 3}, n_chattering=0,
        worst_joint_max_error_rad=stats, worst_joint_rms_error_rad=stats)})  # fmt: skip
    head, _, row, *_ = robustness.table(summary).splitlines()
    assert head.split()[:5] == ["controller", "finished", "failed", "rejected", "chatter"]
    assert row.split()[:5] == ["pismc", "6", "1", "3", "0"]


def test_a_delayed_study_runs_each_sample_as_simulate_does(plant0, pismc):
    """monte_carlo(delay=1): each sample's metrics are its own simulate(delay=1)'s."""
    unc = Uncertainty(payload=Uniform(0.0, 10.0))
    mc = monte_carlo(plant0, pismc, REF, unc, 4, chunk=4, t_final=0.2, delay=1, progress=False)
    for i, xi in enumerate(mc.values["payload"]):
        r = jh.simulate(plant0.with_payload(float(xi)), pismc["pismc"], REF, t_final=0.2, delay=1)
        np.testing.assert_allclose(mc.metrics["pismc"]["max_error"][i], r.summary.max_error, rtol=1e-9)
    ideal = monte_carlo(plant0, pismc, REF, unc, 4, chunk=4, t_final=0.2, progress=False)
    assert np.abs(ideal.metrics["pismc"]["max_error"] - mc.metrics["pismc"]["max_error"]).max() > 1e-7
    with pytest.raises(ValueError, match="delay must be a whole number of control periods >= 0"):
        monte_carlo(plant0, pismc, REF, unc, 4, delay=-1)
