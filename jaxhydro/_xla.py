"""XLA's start-up flags: what the CLI, the benchmarks and the test suite set before JAX
starts its CPU backend (XLA reads XLA_FLAGS once, when the first computation runs).

* One host device per CPU core, so that batches shard over every core.
* `fast_compile`: XLA's classic CPU loop emitters instead of its fusion emitters
  (``--xla_cpu_use_fusion_emitters=false``), and LLVM's optimisation level 0 for the
  machine code (``--xla_backend_optimization_level=0``). Measured on the 2-core machine:
  the emitters make programs compile 30-50 % faster (a tuning gradient 17 s -> 9 s,
  `jaxhydro reproduce` 37 s -> 28 s), the optimisation level another 20-30 % (a tuning
  value-and-gradient 16.4 s -> 13.2 s, a forward rollout 4.4 s -> 3.0 s, reproduce
  19.3 s -> 16.5 s). The machine code is slower: the 3 s rollout 10 % slower at batch 1
  (reproduce's runs) but 3.4x slower at batch 1,024 (the emitters alone: 10-25 %, the
  gradient up to 2x), and results agree to rounding (5e-12 on reproduce's boundary-layer
  metrics). So it serves compile-bound work with small batches only: `jaxhydro
  reproduce` and the test suite; the studies keep XLA's defaults. (Level 0 with the
  fusion emitters is far worse: a gradient 75x slower.)

An unknown flag in XLA_FLAGS is fatal to XLA, so these flags are only passed on
the jaxlib releases they were checked on (`FAST_COMPILE_JAXLIB`); elsewhere
`fast_compile` does nothing.
"""

from __future__ import annotations

import os
from importlib import metadata

FAST_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0")
FAST_COMPILE_JAXLIB = ("0.10.",)  # release prefixes on which XLA takes FAST_COMPILE_FLAGS


def _jaxlib_version() -> str:
    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return ""


def default_flags(devices: int | None = None, fast_compile: bool = False) -> str:
    """XLA_FLAGS for `devices` host devices (default: one per core)."""
    flags = [f"--xla_force_host_platform_device_count={devices or os.cpu_count() or 1}"]
    if fast_compile and _jaxlib_version().startswith(FAST_COMPILE_JAXLIB):
        flags.extend(FAST_COMPILE_FLAGS)
    return " ".join(flags)


def set_default_flags(fast_compile: bool = False) -> None:
    """Set XLA_FLAGS to `default_flags` unless the user set it."""
    if "XLA_FLAGS" not in os.environ:
        os.environ["XLA_FLAGS"] = default_flags(fast_compile=fast_compile)
