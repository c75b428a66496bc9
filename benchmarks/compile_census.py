"""Where the test suite's time goes inside JAX, per test file: a pytest plugin.

    python -m pytest -q -n 2 -p benchmarks.compile_census

Every test process (each xdist worker) records the durations JAX reports through
`jax.monitoring` (tracing to a jaxpr, lowering to MLIR, XLA's compilation, the
persistent cache's loads) against the test that was running; at the end the pytest
process merges them into `benchmarks/results/compile_census.json` (per test and per
file, seconds) and prints the files by XLA compile time. The notebooks run in kernels
of their own, which it does not see. JAX is imported only at `pytest_sessionstart`,
after the root conftest.py has set the cache and XLA flags.
"""

from __future__ import annotations

import collections
import json
import os
import pathlib
import tempfile

EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "compile_s",
    "/jax/compilation_cache/compile_time_saved_sec": "cache_saved_s",
}
_DIR = "JAXHYDRO_CENSUS_DIR"
_current = ["(collection)"]
_totals: dict = collections.defaultdict(lambda: collections.defaultdict(float))


def _listen(event, duration, **_):
    if event in EVENTS:
        _totals[_current[0]][EVENTS[event]] += duration


def pytest_configure(config):
    if not hasattr(config, "workerinput"):  # the pytest process: a folder its workers inherit
        os.environ.setdefault(_DIR, tempfile.mkdtemp(prefix="jaxhydro-census-"))


def pytest_sessionstart(session):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_listen)


def pytest_runtest_logstart(nodeid, location):
    _current[0] = nodeid


def pytest_sessionfinish(session):
    folder = pathlib.Path(os.environ[_DIR])
    worker = getattr(session.config, "workerinput", {}).get("workerid", "main")
    if _totals:
        (folder / f"{worker}.json").write_text(json.dumps({k: dict(v) for k, v in _totals.items()}))
    if worker != "main":
        return
    tests = {}
    for part in sorted(folder.glob("*.json")):
        tests.update(json.loads(part.read_text()))
    files = collections.defaultdict(lambda: collections.defaultdict(float))
    for nodeid, times in tests.items():
        for k, v in times.items():
            files[nodeid.split("::")[0]][k] += v
    out = pathlib.Path(__file__).parent / "results" / "compile_census.json"
    out.write_text(json.dumps(dict(files={f: dict(t) for f, t in files.items()}, tests=tests), indent=1))
    rows = sorted(files.items(), key=lambda kv: -kv[1].get("compile_s", 0.0))
    lines = [f"{'file':<48}{'trace s':>9}{'lower s':>9}{'compile s':>11}"]
    lines += [f"{f:<48}{t.get('trace_s', 0):>9.1f}{t.get('lower_s', 0):>9.1f}{t.get('compile_s', 0):>11.1f}" for f, t in rows]
    print("\n[compile census]\n" + "\n".join(lines) + f"\nwritten to {out}")
