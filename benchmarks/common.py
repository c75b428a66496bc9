"""Timing, machine description and result files shared by the benchmarks."""

from __future__ import annotations

import json
import os
import pathlib
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

RESULTS = pathlib.Path(__file__).parent / "results"


def matmul_gflops(n: int = 2048, repeats: int = 5) -> float:
    """The n x n matrix product's rate on the default device (float64 under JAX's x64 mode,
    as the benchmarks run), GFLOP/s of the median run: the machine's arithmetic, to compare
    results across machines."""
    a = jnp.asarray(np.random.default_rng(0).normal(size=(n, n)))
    timing, _, _ = time_jax(lambda x: x @ x, a, repeats=repeats)
    return 2 * n**3 / timing["median_s"] / 1e9


def _cpuinfo() -> dict:
    """'model name', 'cpu family' and 'model' of the first CPU in /proc/cpuinfo (where there is one)."""
    info = {}
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "cpu family", "model") and key not in info:
                info[key] = value.strip()
            if not line.strip() and info:
                break
    except OSError:
        pass
    return info


def machine() -> dict:
    """The machine and software of a result, with the machine's float64 matrix-product rate
    at the time (`matmul_gflops`, 1,024^2: under a second), since machines differ and a
    shared one's speed drifts within minutes."""
    import jaxlib

    info = _cpuinfo()
    return dict(
        cpu=info.get("model name") or platform.processor() or "",
        cpu_family_model=f"{info.get('cpu family', '?')}/{info.get('model', '?')}",
        cores=os.cpu_count(),
        jax=jax.__version__,
        jaxlib=jaxlib.__version__,
        numpy=np.__version__,
        device=str(jax.devices()[0]),
        n_devices=jax.device_count(),
        x64=bool(jax.config.jax_enable_x64),
        python=platform.python_version(),
        date=time.strftime("%Y-%m-%d %H:%M:%S"),
        matmul_gflops_1024=round(matmul_gflops(1024), 2),
    )


def stats(times: list[float]) -> dict:
    return dict(
        median_s=statistics.median(times),
        min_s=min(times),
        max_s=max(times),
        repeats=len(times),
    )


def time_jax(fn, *args, repeats: int = 3, budget_s: float = 60.0) -> dict:
    """Compile `jax.jit(fn)` for `args` (timed apart), then time executions.

    The first execution is a warm-up and not counted unless a single run
    already takes more than `budget_s` / 2 (then it is the one measurement).
    """
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    first = time.perf_counter() - t0
    times = []
    if first > budget_s / 2:
        times = [first]
    else:
        n = max(1, min(repeats, int(budget_s / max(first, 1e-9))))
        for _ in range(n):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            times.append(time.perf_counter() - t0)
    return dict(compile_s=compile_s, **stats(times)), out, compiled


def time_interleaved(compiled: dict, *args, repeats: int = 3, budget_s: float = 60.0) -> dict:
    """Time already compiled functions (name -> compiled) on `args` in alternation, one
    warm-up each, then `repeats` rounds (fewer if a round takes over budget_s / repeats):
    a shared machine's speed drifts by tens of percent within minutes, and a drift then shifts
    every function alike instead of one of a pair. Returns name -> `stats`."""
    for fn in compiled.values():
        jax.block_until_ready(fn(*args))
    times = {name: [] for name in compiled}
    t_start = time.perf_counter()
    while min(map(len, times.values())) < repeats:
        for name, fn in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append(time.perf_counter() - t0)
        if time.perf_counter() - t_start > budget_s:
            break
    return {name: stats(t) for name, t in times.items()}


def time_python(fn, repeats: int = 3, budget_s: float = 60.0) -> dict:
    times = []
    t_start = time.perf_counter()
    while len(times) < repeats and (not times or time.perf_counter() - t_start < budget_s):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return stats(times)


def load(name: str) -> dict:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else {}


def save(name: str, result: dict) -> pathlib.Path:
    """Write results/<name>.json (atomically: a killed run leaves the last good file)."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1, default=float))
    tmp.replace(path)
    return path
