"""Timing, machine description and result files shared by the benchmarks."""

from __future__ import annotations

import json
import os
import pathlib
import platform
import statistics
import time

import jax
import numpy as np

RESULTS = pathlib.Path(__file__).parent / "results"


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import jaxlib

    return dict(
        cpu=cpu,
        cores=os.cpu_count(),
        jax=jax.__version__,
        jaxlib=jaxlib.__version__,
        numpy=np.__version__,
        device=str(jax.devices()[0]),
        n_devices=jax.device_count(),
        x64=bool(jax.config.jax_enable_x64),
        python=platform.python_version(),
        date=time.strftime("%Y-%m-%d %H:%M:%S"),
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
    the VM's speed drifts by tens of percent within minutes, and a drift then shifts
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
