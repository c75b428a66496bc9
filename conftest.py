"""Repository-wide pytest setup, read before JAX is imported anywhere.

* The notebooks (run by nbmake as tests) take their small sizes (JAXHYDRO_QUICK=1)
  unless the caller chose otherwise.
* One host device per CPU core (unless XLA_FLAGS is set), as the CLI and the notebooks
  start XLA, so tests run the sharded programs users run and compile the same programs
  the notebooks do.
* One persistent XLA compilation cache for the whole run: a fresh temporary folder made
  by the pytest process and inherited (an environment variable) by the xdist workers
  and the notebooks' kernels, so a program compiled by one of them (the same rollout
  configuration) is loaded, not compiled again, by the others. Set
  JAX_COMPILATION_CACHE_DIR to choose the folder (and keep it between runs).
"""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAXHYDRO_QUICK", "1")
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="jaxhydro-tests-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
