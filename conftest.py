"""Repository-wide pytest setup, read before JAX is imported anywhere.

* The notebooks (run by nbmake as tests) take their small sizes (JAXHYDRO_QUICK=1)
  unless the caller chose otherwise.
* XLA as `import jaxhydro` configures it (one CPU device per core and the package's
  flags, unless XLA_FLAGS is set), so the tests run the sharded programs users run, plus
  LLVM's optimisation level 0 (`jaxhydro.xla_flags(fast_compile=True)`): the suite is
  compile-bound, and its programs then compile faster; their machine code differs, results
  only by rounding. Set XLA_FLAGS (e.g. to just the device count) to test XLA's defaults.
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
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="jaxhydro-tests-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

from jaxhydro import _xla  # noqa: E402 (after the cache settings: JAX reads them on import)

_xla.configure(fast_compile=True)
