"""XLA's start-up flags: what the CLI, the benchmarks and the test suite set before JAX
starts its CPU backend (XLA reads XLA_FLAGS once, when the first computation runs).

* One host device per CPU core, so that batches shard over every core.
* XLA's classic CPU loop emitters instead of its fusion emitters
  (``--xla_cpu_use_fusion_emitters=false``, `CPU_FLAGS`; per program `compiler_options()`):
  on this package's programs they compile faster and run faster. Measured on the 2-core
  machine (jaxlib 0.10.2, same-phase pairs, 2026-12-17): a Monte Carlo chunk program
  (2,000 samples on 2 devices) compiles in 2.75-2.99 s instead of 3.81 s and runs a
  chunk in 1.42-1.47 s instead of 1.62-1.68 s; the 3 s rollout at batch 1,024 on one core
  1.34-1.38 s instead of 1.63-1.64 s; a tuning value-and-gradient (batch 64, 3 s)
  1.12-1.16 s instead of 1.17-1.18 s, its first call 30-32 s instead of 48-50 s; at
  batch 1 the pairs were within the VM's noise (perhaps 0-10 % slower). (Earlier code,
  before the batch-last kernel, ran slower with them, so keep measuring.)
* 512-bit vectors where the CPU has them (``--xla_cpu_prefer_vector_width=512``, also in
  `CPU_FLAGS`): LLVM's default for AVX-512 CPUs is 256-bit code, and the rollout is
  elementwise work on (B,) arrays. Measured on the 2-core Intel VM (Xeon, AVX-512,
  fourteenth session, same-phase pairs): the 3 s rollout at batch 1,024 on one device
  2.16-2.32 s -> 1.62-1.67 s; sharded over 2 devices (`python -m benchmarks throughput`)
  817 -> 1,200 trajectories/s at batch 1,024, 935 -> 1,177 at 4,096, 711 -> 924 at
  16,384; a 10,000-sample Monte Carlo 406-408 -> 498-506 trajectories/s; batch 1 and
  the tuning gradient unchanged (within the VM's noise). Results agree to rounding
  (the Monte Carlo summary to every printed digit; `jaxhydro reproduce`, at LLVM level 0,
  bit for bit). On CPUs without AVX-512 the preference changes nothing.
* Small loops as one kernel (`SMALL_LOOP_FLAGS`, XLA_FLAGS only: backend options that
  `jax.jit(compiler_options=)` cannot set): XLA's thunk runtime runs every fused kernel of
  a loop body as a task of its own, ~0.1-0.3 us each, and the rollout's period is ~180
  kernels forward (~1,200 in reverse), so small batches ran on that overhead alone.
  `xla_cpu_small_while_loop_byte_threshold` (raised from its default to 1e9 bytes per
  iteration) lets XLA compile a whole while loop into one kernel, where the loop holds no
  library call: no Eigen dot (hence `kernels.scalar.materialize`'s sum form under these
  flags) and no YNNPACK fusion (``--xla_cpu_experimental_ynn_fusion_type=`` empty: off).
  Measured on the 2-core Intel VM (twelfth session, VM phases vary by +-30 %): the 3 s
  rollout at batch 1 on one device 0.085-0.11 s -> 0.0065-0.0097 s; at batch 64 0.33-0.41 s
  -> 0.14-0.15 s; at batch 1,024 2.30-2.44 s -> 1.63-1.72 s (same-phase pairs); results
  equal to the printed digits, and the boundary-layer runs of `jaxhydro reproduce` to
  1e-9 (its chattering runs, chaotic, differ by rounding as before).
* `fast_compile`: besides, LLVM's optimisation level 0 for the machine code
  (``--xla_backend_optimization_level=0``): programs compile another 20-30 % faster
  (a tuning value-and-gradient 16.4 s -> 13.2 s, a forward rollout 4.4 s -> 3.0 s,
  reproduce 19.3 s -> 16.5 s) but run slower: the 3 s rollout 10 % slower at batch 1
  (reproduce's runs), 3.4x slower at batch 1,024, and results agree to rounding (5e-12
  on reproduce's boundary-layer metrics). So it serves compile-bound work with small
  batches only: `jaxhydro reproduce` and the test suite; the studies keep level 2.
  (Level 0 with the fusion emitters is far worse: a gradient 75x slower.)
* One LLVM module per program (``--xla_cpu_parallel_codegen_split_count=1``, in
  `CPU_FLAGS`): splitting a module to generate its code on several threads cost more
  than it saved. First seen with `fast_compile` (tenth session, same-phase pairs: the
  tuning value-and-gradient of the tests 13.9-14.1 s -> 11.2-12.1 s; reproduce
  39.1-39.9 s -> 36.1-38.0 s); then at level 2 on a 2-core AMD EPYC VM (fifteenth
  session, alternating runs): a Monte Carlo chunk program (2,000 samples, 2 devices)
  compiles in 2.5-2.8 s instead of 2.7-3.2 s, the throughput benchmark's rollouts trace
  and compile in 2.1-3.0 s instead of 2.2-3.3 s (mean of ten 2.37 vs 2.56 s), and run
  as fast (within the VM's noise).

An unknown flag in XLA_FLAGS is fatal to XLA, so these flags are only passed on
the jaxlib releases they were checked on (`CHECKED_JAXLIB`); elsewhere
only the device count is set.
"""

from __future__ import annotations

import os
from importlib import metadata

CPU_FLAGS = ("--xla_cpu_use_fusion_emitters=false", "--xla_cpu_prefer_vector_width=512",
             "--xla_cpu_parallel_codegen_split_count=1")
# XLA_FLAGS only: a backend option, which `jax.jit(compiler_options=)` cannot set
SMALL_LOOP_FLAGS = ("--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000",
                    "--xla_cpu_experimental_ynn_fusion_type=")
FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0",)
CHECKED_JAXLIB = ("0.10.",)  # release prefixes on which XLA takes these flags


def _jaxlib_version() -> str:
    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return ""


def default_flags(devices: int | None = None, fast_compile: bool = False) -> str:
    """XLA_FLAGS for `devices` host devices (default: one per core)."""
    flags = [f"--xla_force_host_platform_device_count={devices or os.cpu_count() or 1}"]
    if _jaxlib_version().startswith(CHECKED_JAXLIB):
        flags.extend(CPU_FLAGS + SMALL_LOOP_FLAGS + (FAST_COMPILE_FLAGS if fast_compile else ()))
    return " ".join(flags)


def small_loops() -> bool:
    """Whether XLA runs with `SMALL_LOOP_FLAGS` (read from XLA_FLAGS, which XLA reads once):
    `jaxhydro.kernels.scalar.materialize` takes the form that keeps a loop one kernel."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    return all(f in flags for f in SMALL_LOOP_FLAGS)


def compiler_options() -> dict:
    """`CPU_FLAGS` as `jax.jit(..., compiler_options=...)` takes them, for the programs a
    Python user compiles through the library (a Monte Carlo chunk) without the CLI's
    XLA_FLAGS; empty off the CPU or on unchecked jaxlib releases."""
    import jax

    if jax.default_backend() != "cpu" or not _jaxlib_version().startswith(CHECKED_JAXLIB):
        return {}
    options = {}
    for flag in CPU_FLAGS:
        name, value = flag.lstrip("-").split("=")
        options[name] = {"true": True, "false": False}.get(value, int(value) if value.isdigit() else value)
    return options


def set_default_flags(fast_compile: bool = False) -> None:
    """Set XLA_FLAGS to `default_flags` unless the user set it."""
    if "XLA_FLAGS" not in os.environ:
        os.environ["XLA_FLAGS"] = default_flags(fast_compile=fast_compile)
