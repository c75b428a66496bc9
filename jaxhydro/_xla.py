"""XLA's start-up flags: what the CLI, the benchmarks and the test suite set before JAX
starts its CPU backend (XLA reads XLA_FLAGS once, when the first computation runs).

* One host device per CPU core, so that batches shard over every core.
* `fast_compile`: XLA's classic CPU loop emitters instead of its fusion emitters
  (``--xla_cpu_use_fusion_emitters=false``). Measured on the 2-core machine: programs
  compile 30-50 % faster (a tuning gradient 17 s -> 9 s, `jaxhydro reproduce` 37 s -> 28 s)
  but the rollout runs 10-15 % slower and its gradient up to 2x slower, and results agree
  to rounding (1e-13 on reproduce's metrics). So it serves compile-bound work only:
  `jaxhydro reproduce` and the test suite; the studies keep XLA's defaults.

An unknown flag in XLA_FLAGS is fatal to XLA, so the emitter flag is only passed on
the jaxlib releases it was checked on (`FAST_COMPILE_JAXLIB`); elsewhere `fast_compile`
does nothing.
"""

from __future__ import annotations

import os
from importlib import metadata

FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"
FAST_COMPILE_JAXLIB = ("0.10.",)  # release prefixes on which XLA takes FAST_COMPILE_FLAG


def _jaxlib_version() -> str:
    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return ""


def default_flags(devices: int | None = None, fast_compile: bool = False) -> str:
    """XLA_FLAGS for `devices` host devices (default: one per core)."""
    flags = [f"--xla_force_host_platform_device_count={devices or os.cpu_count() or 1}"]
    if fast_compile and _jaxlib_version().startswith(FAST_COMPILE_JAXLIB):
        flags.append(FAST_COMPILE_FLAG)
    return " ".join(flags)


def set_default_flags(fast_compile: bool = False) -> None:
    """Set XLA_FLAGS to `default_flags` unless the user set it."""
    if "XLA_FLAGS" not in os.environ:
        os.environ["XLA_FLAGS"] = default_flags(fast_compile=fast_compile)
