"""Repository-wide pytest setup, read before JAX is imported anywhere.

* The notebooks (run by nbmake as tests) take their small sizes (JAXHYDRO_QUICK=1)
  unless the caller chose otherwise.
* One host device per CPU core (unless XLA_FLAGS is set), as the CLI and the notebooks
  start XLA, so tests run the sharded programs users run and compile the same programs
  the notebooks do; and XLA's faster-compiling CPU code (`jaxhydro._xla`, jaxlib 0.10:
  classic emitters, LLVM optimisation level 0): the suite is compile-bound, and its
  wall time falls by a quarter for each (emitters 4:48 -> 3:35 on 2 cores; optimisation
  level 4:42 -> 3:40). The programs are the same; their machine code differs, results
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

from jaxhydro._xla import set_default_flags  # noqa: E402 (after the cache settings: JAX reads them on import)

set_default_flags(fast_compile=True)
