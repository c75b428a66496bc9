"""Monte Carlo robustness studies: `monte_carlo(plant, controllers, reference, uncertainty, n_samples)`.

Every controller is designed once (by the caller) on the nominal plant; sample
i draws its parameters from `uncertainty` (by index, so chunking does not
change them), builds its plant and runs the same closed loop. Samples go in
chunks of `chunk`: each chunk is one vmapped program, compiled once per
controller (`batch.metrics_program`; ahead of time, in the background while the
first chunk is sampled, `batch.compile_in_background`) and sharded over this
process's local devices (`batch.run_batch`).
With several processes (`jax.distributed`), process p takes chunks p, p + P,
... and process 0 writes the summary once all are done.

On disk (`out`): `config.json` (the settings; a resume must match them),
`chunks/chunk_KKKKK.npz` (the chunk's sample indices, parameter values and
every controller's per-sample metrics, written atomically as each chunk
finishes), then `summary.json` and `samples.csv` (one row per sample: its
parameter values, and per controller its status and metrics; the same table as
`MonteCarloResult.to_dataframe`). A killed run resumes with `resume=True`:
finished chunks are read back, not recomputed.

Per-sample status: a `Status` (0 finished). A sample whose parameters fall
outside their physical range (a negative mass from a wide normal) is not clipped
but rejected (`Status.REJECTED`), counted and not simulated: its metrics are NaN.
Failed and rejected samples are counted by status and left out of the
statistics; chattering samples (finished, see `Summary`) are counted apart and
kept in them.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import pathlib
import time

import jax
import numpy as np
from tqdm.auto import (
    tqdm,  # at import, not inside the study: its clock runs beside a compiling thread
)

from .._checks import check_output_folder
from .._version import __version__
from ..rollout import Status
from . import batch as batch_lib
from .settings import differences
from .uncertainty import Uncertainty

REJECTED = Status.REJECTED
FAILURES = {Status.NONFINITE: "non_finite", Status.DIVERGED: "diverged", Status.OVERPRESSURE: "overpressure",
            Status.SOLVER_FAILED: "solver_failed", REJECTED: "rejected"}  # fmt: skip
QUANTILES = (("q05", 0.05), ("q50", 0.50), ("q95", 0.95), ("q99", 0.99))
MEMORY_FRACTION = 0.5  # a chunk may use at most this share of the machine's memory


def fingerprint(tree) -> str:
    """A short hash of a pytree's structure and leaf values (plants, controllers)."""
    h = hashlib.sha256(str(jax.tree_util.tree_structure(tree)).encode())
    for leaf in jax.tree_util.tree_leaves(tree):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()[:16]


def _memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def chunk_bytes(chunk: int, n_steps: int, n_joints: int, save_every: int) -> int:
    """Rough peak memory of one chunk: the saved records of the rollout (t, x, q, q_ref,
    u, sigma, P_L in float64) and the float32 error, per sample, plus working space."""
    s = n_steps // save_every + 1
    per_sample = 8 * s * (1 + 3 * n_joints + 5 * n_joints) + 4 * s * n_joints + (64 << 10)
    return chunk * per_sample


def check_settings(n_samples, chunk, n_steps, n_joints, save_every) -> None:
    if not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    need, have = chunk_bytes(chunk, n_steps, n_joints, save_every), _memory_bytes()
    if need > MEMORY_FRACTION * have:
        per = chunk_bytes(1, n_steps, n_joints, save_every)
        fit = max(1, int(MEMORY_FRACTION * have // per))
        raise ValueError(
            f"chunk={chunk} needs about {need / 2**30:.1f} GB, more than {MEMORY_FRACTION:.0%} of this machine's "
            f"{have / 2**30:.1f} GB; use a chunk <= {fit} (or a larger envelope_every)"
        )


def balanced_chunk(n_samples: int, chunk: int, n_devices: int = 1) -> int:
    """The chunk size actually run: as many chunks as `chunk` needs, made equal (so that the
    last one is not mostly padding), rounded up to a multiple of the device count, never
    above `chunk` (where chunk >= n_devices). 10,000 samples at chunk 2,048: 5 x 2,000."""
    n_chunks = -(-n_samples // chunk)
    even = -(-n_samples // n_chunks)
    return min(chunk, -(-even // n_devices) * n_devices) if chunk >= n_devices else even


@dataclasses.dataclass
class MonteCarloResult:
    """What `monte_carlo` returns.

    Attributes:
        summary: the statistics, as in summary.json.
        values: the sampled parameter values, name -> (n,) or (n, N) per joint.
        metrics: per controller, its per-sample metrics, name -> (n, ...) (`batch.metrics`:
            status codes, per-joint errors, and the saved tracking error for envelopes).
        t_envelope: (S,) s, the times of the saved errors.
        out: the study's folder, or None where it was kept in memory.
    """

    summary: dict
    values: dict
    metrics: dict
    t_envelope: np.ndarray
    out: pathlib.Path | None

    def to_dataframe(self):
        """One row per sample, indexed by the sample's index: the sampled parameter values,
        then per controller its status (a `Status` label), whether it chattered, the time it
        stopped and its per-joint metrics (the columns of `sample_columns`; samples.csv
        holds the same table).

        Returns:
            A `pandas.DataFrame` of n rows.

        Raises:
            ImportError: without pandas (`pip install jaxhydro[pandas]`).
        """
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("MonteCarloResult.to_dataframe needs pandas: pip install jaxhydro[pandas]") from None
        return pd.DataFrame(sample_columns(self.values, self.metrics)).set_index("sample")


def sample_columns(values: dict, metrics: dict) -> dict:
    """The per-sample table of a study, column name -> (n,) array.

    Columns: "sample" (the index); each parameter by its name, one column per joint
    for a per-joint one ("Kt.j1", "Kt.j2", ...); then per controller C "C.status" (the
    `Status` label), "C.chattering", "C.t_stop" (s) and its per-joint metrics
    ("C.max_error.j1", ...: `batch.PER_JOINT_METRICS`, rad, rad, V, V, Pa, s).

    Arguments:
        values: the sampled parameter values (`MonteCarloResult.values`).
        metrics: per controller, its per-sample metrics (`MonteCarloResult.metrics`).

    Returns:
        The columns, in order.
    """

    def spread(prefix, v):
        v = np.asarray(v)
        if v.ndim == 1:
            return {prefix: v}
        flat = v.reshape(len(v), -1)
        return {f"{prefix}.j{j + 1}": flat[:, j] for j in range(flat.shape[1])}

    n = len(next(iter(metrics.values()))["status"])
    cols = {"sample": np.arange(n)}
    for name, v in values.items():
        cols.update(spread(name, v))
    for ctrl, m in metrics.items():
        cols[f"{ctrl}.status"] = np.array([Status.describe(c) for c in m["status"]])
        cols[f"{ctrl}.chattering"] = np.asarray(m["chattering"], bool)
        cols[f"{ctrl}.t_stop"] = np.asarray(m["t_stop"])
        for metric in batch_lib.PER_JOINT_METRICS:
            cols.update(spread(f"{ctrl}.{metric}", m[metric]))
    return cols


def write_samples_csv(path, columns: dict) -> None:
    """Write `sample_columns`' table as CSV (floats to full precision, NaN as "nan"),
    atomically."""
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(columns))
        w.writerows(zip(*(np.asarray(v).astype(str) for v in columns.values())))
    os.replace(tmp, path)


def _config(plant, controllers, reference, uncertainty, n_samples, seed, chunk, t_final, dt, envelope_every,
            delay=0, estimator=None):
    realism = dict(delay=int(delay)) if delay else {}  # an ideal loop's config as it always was
    if estimator is not None:
        realism["estimator"] = f"{type(estimator).__name__}:{fingerprint(estimator)}"
    return dict(**realism,
        n_samples=int(n_samples), seed=int(seed), chunk=int(chunk), t_final=float(t_final), dt=float(dt),
        envelope_every=int(envelope_every), uncertainty=uncertainty.to_json(),
        controllers={name: fingerprint(c) for name, c in controllers.items()},
        plant=fingerprint(plant), reference=fingerprint(reference),
    )  # fmt: skip


def _open_store(out, config, resume) -> pathlib.Path:
    """Check (or create) the study folder; process 0 does it, the others wait at a barrier."""
    out = pathlib.Path(out)
    cfg_path = out / "config.json"
    if jax.process_index() != 0:
        pass
    elif cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        if not resume:
            raise ValueError(
                f"{str(out)!r} already holds a study (config.json); pass resume=True (--resume) to continue it, "
                "or choose another output folder"
            )
        old.pop("version", None)
        diff = differences(old, config)
        if diff:
            raise ValueError(f"cannot resume into {str(out)!r}: it was made with {'; '.join(diff)}; nothing there "
                             "was changed")  # fmt: skip
    else:
        (out / "chunks").mkdir(parents=True, exist_ok=True)
        tmp = cfg_path.with_suffix(".tmp")
        tmp.write_text(json.dumps({**config, "version": __version__}, indent=1))
        os.replace(tmp, cfg_path)
    return out


def _chunk_path(out, k) -> pathlib.Path:
    return pathlib.Path(out) / "chunks" / f"chunk_{k:05d}.npz"


def _save_chunk(path, indices, values, results):
    arrays = {"indices": indices}
    arrays.update({f"param/{n}": v for n, v in values.items()})
    for ctrl, res in results.items():
        arrays.update({f"{ctrl}/{n}": v for n, v in res.items()})
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)  # atomic: a killed run leaves no half-written chunk


def _load_chunk(path):
    with np.load(path) as z:
        values = {k[6:]: z[k] for k in z.files if k.startswith("param/")}
        results = {}
        for k in z.files:
            if "/" in k and not k.startswith("param/"):
                ctrl, name = k.split("/", 1)
                results.setdefault(ctrl, {})[name] = z[k]
        return z["indices"], values, results


def run_chunk(programs, uncertainty, plant, key, indices, devices=None, indexed=False):
    """Sample `indices`, reject the non-physical ones, run every controller's program.
    programs: controller -> a function returning its program (`batch.metrics_program`
    compiled, the waiter of `batch.compile_in_background`), called once the samples are
    drawn; `indexed`: the programs take each sample's index (`batch.SAMPLE`, for its sensor
    noise). Returns (values, {controller: metrics}) as NumPy arrays."""
    values = uncertainty.sample(key, indices, plant)
    ok = uncertainty.physical(values)
    nominal = {n: np.broadcast_to(np.asarray(batch_lib.parameters.nominal(plant, n)), v.shape[1:]) for n, v in values.items()}
    safe = {n: np.where(ok.reshape((-1,) + (1,) * (v.ndim - 1)), v, nominal[n]) for n, v in values.items()}
    if indexed:
        safe[batch_lib.SAMPLE] = np.asarray(indices, dtype=float)
    results = {}
    for name, program in programs.items():
        m = batch_lib.run_batch(program(), safe, devices)
        m["status"] = np.where(ok, m["status"], REJECTED)
        m["chattering"] = m["chattering"] & ok
        for k, v in m.items():  # a rejected sample ran the nominal plant in its place: no metrics
            if v.dtype.kind == "f":
                m[k] = np.where(ok.reshape((-1,) + (1,) * (v.ndim - 1)), v, np.nan).astype(v.dtype)
        results[name] = m
    return values, results


def monte_carlo(plant, controllers: dict, reference, uncertainty: Uncertainty, n_samples: int, *, seed: int = 0,
                chunk: int = 2048, out=None, resume: bool = False, t_final: float = 3.0, dt: float = 1e-3,
                envelope_every: int = 10, max_error: float = float(np.pi), progress: bool = True,
                devices=None, delay: int = 0, estimator=None) -> MonteCarloResult:  # fmt: skip
    """Run `n_samples` closed loops per controller (`controllers`: name -> designed controller).

    Arguments:
        plant: the nominal plant, which every sample varies.
        controllers: name -> a controller designed on the nominal plant.
        reference: the motion to track.
        uncertainty: the distributions of the sampled parameters.
        n_samples: how many plants.
        seed: the `jax.random` seed (same seed, same samples and results).
        chunk: samples per compiled batch at most; memory is bounded by it, and the chunks
            are made equal (`balanced_chunk`). The default keeps two devices busy with 1,024
            samples each.
        out: folder for the per-chunk results, summary.json and samples.csv (None: keep in
            memory only); checked before anything runs.
        resume: continue the study in `out` (its settings must match).
        t_final: the simulated time per sample (s).
        dt: the control period (s).
        envelope_every: keep the tracking error every this many control periods (for envelopes).
        max_error: a sample whose error passes this (rad) has diverged.
        progress: show a progress bar.
        devices: the devices to shard a chunk over (default: this process's).
        delay: control periods between a measurement and its command (`jaxhydro.simulate`).
        estimator: what the controllers see of the plant's `sensors` (`jaxhydro.simulate`;
            None: the exact state); sample i's noise is drawn from a key of (seed, i), so
            a sample's run does not depend on the chunk it falls in.

    Returns:
        A `MonteCarloResult`. Every setting is checked before anything compiles.
    """
    if out is not None:
        check_output_folder(out)
    if not isinstance(uncertainty, Uncertainty):
        raise TypeError(f"uncertainty must be a jaxhydro.Uncertainty, got {type(uncertainty).__name__}")
    if not controllers:
        raise ValueError("controllers must name at least one designed controller")
    rollouts = {
        name: batch_lib.SampleRollout.build(plant, c, reference, uncertainty, t_final, dt, save_every=envelope_every,
                                            max_error=max_error, delay=delay, estimator=estimator, seed=seed)  # fmt: skip
        for name, c in controllers.items()
    }
    indexed = next(iter(rollouts.values())).needs_index
    cfg = next(iter(rollouts.values())).cfg
    check_settings(n_samples, chunk, cfg.n_steps, plant.n_joints, envelope_every)
    chunk = balanced_chunk(n_samples, chunk, len(devices or jax.local_devices()))
    config = _config(plant, controllers, reference, uncertainty, n_samples, seed, chunk, t_final, dt, envelope_every,
                     delay, estimator)
    if out is None and jax.process_count() > 1:
        raise ValueError("a study over several processes needs an output folder (out) that all of them share")
    store = _open_store(out, config, resume) if out is not None else None
    _barrier("store open")

    start = time.perf_counter()  # the study's wall clock, compilation included
    key = jax.random.PRNGKey(seed)
    n_chunks = -(-n_samples // chunk)
    mine = range(jax.process_index(), n_chunks, jax.process_count())
    done = {k for k in mine if store is not None and _chunk_path(store, k).exists()}
    todo = [k for k in mine if k not in done]
    # every controller's chunk program compiles in the background while the first chunk is sampled
    # (held here until the clock stops: freeing them takes a moment)
    shapes = {n: (chunk,) + np.shape(batch_lib.parameters.nominal(plant, n)) for n in uncertainty.names}
    if indexed:
        shapes[batch_lib.SAMPLE] = (chunk,)
    programs = {name: batch_lib.compile_in_background(batch_lib.metrics_program(r), shapes, devices)
                for name, r in rollouts.items()} if todo else {}  # fmt: skip
    in_memory, marks, sizes = _run_chunks(programs, uncertainty, plant, key, todo, chunk, n_samples, store, devices,
                                          progress, indexed)  # fmt: skip
    n_run = sum(min(chunk, n_samples - k * chunk) for k in todo)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        n_run = int(np.sum(multihost_utils.process_allgather(np.asarray(n_run))))  # also a barrier
    wall = time.perf_counter() - start

    values, per_ctrl = _gather(n_samples, (in_memory.pop(k) if k in in_memory else _load_chunk(_chunk_path(store, k))
                                           for k in range(n_chunks)))  # fmt: skip
    n_devices = len(devices or jax.local_devices()) * jax.process_count()
    summary = dict(
        n_samples=int(n_samples), seed=int(seed), chunk=int(chunk), t_final=float(t_final), dt=float(dt),
        wall_s=wall, trajectories_per_s=(n_run * len(controllers) / wall) if n_run else None,
        timing=_timing(start, marks, sizes),
        samples_run=n_run, samples_resumed=n_samples - n_run,
        devices=n_devices, processes=jax.process_count(), uncertainty=uncertainty.to_json(),
        controllers={name: summarize(per_ctrl[name], values) for name in controllers},
    )  # fmt: skip
    t_env = np.arange(cfg.n_steps // envelope_every + 1) * envelope_every * cfg.dt
    if store is not None and jax.process_index() == 0:
        _write_results(store, summary, values, per_ctrl)
    return MonteCarloResult(summary=summary, values=values, metrics=per_ctrl, t_envelope=t_env, out=store)


def _write_results(store, summary, values, per_ctrl) -> None:
    """summary.json and samples.csv, each written whole or not at all."""
    tmp = store / "summary.tmp"
    tmp.write_text(json.dumps(summary, indent=1))
    os.replace(tmp, store / "summary.json")
    write_samples_csv(store / "samples.csv", sample_columns(values, per_ctrl))


def _run_chunks(programs, uncertainty, plant, key, todo, chunk, n_samples, store, devices, progress, indexed=False):
    """Run chunks `todo` with `programs` (`run_chunk`), each saved to `store` as it finishes
    (or kept in memory where store is None: returned, chunk -> (indices, values, results)),
    and the clock marks of `_timing`: now (the programs lowered), then each chunk's end,
    and each chunk's trajectories."""
    in_memory = {}
    marks, sizes = [time.perf_counter()], []
    bar = _progress(sum(min(chunk, n_samples - k * chunk) for k in todo), progress)
    for k in todo:
        lo, hi = k * chunk, min((k + 1) * chunk, n_samples)
        idx = np.arange(lo, lo + chunk)  # a full chunk (one compiled shape); the tail is dropped
        values, results = run_chunk(programs, uncertainty, plant, key, idx, devices, indexed)
        values = {n: v[: hi - lo] for n, v in values.items()}
        results = {c: {n: v[: hi - lo] for n, v in r.items()} for c, r in results.items()}
        if store is not None:
            _save_chunk(_chunk_path(store, k), idx[: hi - lo], values, results)
        else:
            in_memory[k] = (idx[: hi - lo], values, results)
        bar.update(hi - lo)
        marks.append(time.perf_counter())
        sizes.append((hi - lo) * len(programs))
    bar.close()
    return in_memory, marks, sizes


def _timing(start, marks, sizes) -> dict:
    """Where a study's wall clock went (this process): tracing and lowering the chunk
    programs (trace_s), the first chunk run here with their compilation, which runs in
    the background while it is sampled (first_chunk_s), and the trajectories per second
    of the chunks after it (steady_trajectories_per_s; None with fewer than two chunks).
    marks: the time the programs were lowered, then the end of each chunk; sizes: each
    chunk's trajectories (samples x controllers)."""
    later = marks[-1] - marks[1] if len(marks) > 2 else 0.0
    return dict(trace_s=marks[0] - start, first_chunk_s=(marks[1] - marks[0]) if len(marks) > 1 else None,
                steady_trajectories_per_s=sum(sizes[1:]) / later if later > 0 else None)  # fmt: skip


def _gather(n_samples, chunks):
    """The chunks' (indices, values, results) joined into per-sample arrays, one chunk read
    at a time into arrays made once (no list of every chunk beside its concatenation:
    the saved errors are most of a study's memory)."""
    out = None
    for idx, values, results in chunks:
        if out is None:
            alloc = lambda v: np.empty((n_samples,) + v.shape[1:], v.dtype)
            out = ({n: alloc(v) for n, v in values.items()},
                   {c: {n: alloc(v) for n, v in r.items()} for c, r in results.items()})  # fmt: skip
        for n, v in values.items():
            out[0][n][idx] = v
        for c, r in results.items():
            for n, v in r.items():
                out[1][c][n][idx] = v
    return out


def _barrier(name):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"jaxhydro montecarlo: {name}")


def _progress(total, enabled):
    return tqdm(total=total, unit="sample", disable=not enabled or jax.process_index() != 0, smoothing=0.3,
                desc="montecarlo")  # fmt: skip


def _stats(x) -> dict:
    if x.size == 0:
        return {k: None for k in ("mean", "std", "q05", "q50", "q95", "q99", "max")}
    d = dict(mean=float(np.mean(x)), std=float(np.std(x)))
    d.update({k: float(np.quantile(x, q)) for k, q in QUANTILES})
    d["max"] = float(np.max(x))
    return d


def _sample_params(values, i) -> dict:
    return {n: (v[i].tolist() if np.ndim(v[i]) else float(v[i])) for n, v in values.items()}


def summarize(m: dict, values: dict) -> dict:
    """Summary of one controller's per-sample metrics `m` (see `batch.metrics`)."""
    status = m["status"]
    ok = status == Status.FINISHED
    worst_max, worst_rms = m["max_error"].max(axis=1), m["rms_error"].max(axis=1)
    out = dict(
        n_samples=int(status.size), n_finished=int(ok.sum()), n_failed=int((~ok).sum()),
        failures={name: int((status == code).sum()) for code, name in FAILURES.items()},
        n_chattering=int((m["chattering"] & ok).sum()),
        worst_joint_max_error_rad=_stats(worst_max[ok]), worst_joint_rms_error_rad=_stats(worst_rms[ok]),
        rms_error_rad_per_joint=[_stats(m["rms_error"][ok, j]) for j in range(m["rms_error"].shape[1])],
        max_error_rad_per_joint=[_stats(m["max_error"][ok, j]) for j in range(m["max_error"].shape[1])],
        rms_u_volt=_stats(m["rms_u"].max(axis=1)[ok]),
        u_total_variation_volt=_stats(m["u_total_variation"].sum(axis=1)[ok]),
        peak_load_pressure_pa=_stats(m["peak_load_pressure"].max(axis=1)[ok]),
        time_at_valve_limit_s=_stats(m["time_at_limit"].max(axis=1)[ok]),
    )  # fmt: skip
    if ok.any():
        i = int(np.flatnonzero(ok)[np.argmax(worst_max[ok])])
        out["worst_sample"] = dict(index=i, worst_joint_max_error_rad=float(worst_max[i]),
                                   worst_joint_rms_error_rad=float(worst_rms[i]), **_sample_params(values, i))  # fmt: skip
    else:
        out["worst_sample"] = None
    return out


def envelope(m: dict, quantiles=(0.05, 0.5, 0.95), block: int = 16) -> np.ndarray:
    """(len(quantiles), S, N) quantiles of the tracking error over the finished samples,
    `block` saved times at a time (its temporaries: samples x block x N, not the whole
    samples x S x N error again)."""
    ok = m["status"] == Status.FINISHED
    err = m["error"]
    out = np.full((len(quantiles),) + err.shape[1:], np.nan)
    if ok.any():
        for s in range(0, err.shape[1], block):
            out[:, s: s + block] = np.quantile(err[ok, s: s + block].astype(float), quantiles, axis=0)
    return out
