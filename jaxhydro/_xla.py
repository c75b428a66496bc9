"""How jaxhydro configures XLA, once, when it is imported.

XLA reads its flags (`XLA_FLAGS`) and JAX its CPU device count when the first
computation starts the backend, so `import jaxhydro` sets them before that
(`configure`), unless the user has set `XLA_FLAGS` or `JAXHYDRO_CONFIGURE_XLA=0`:

* one CPU device per core (JAX's `jax_num_cpu_devices`), so batches shard over every core;
* XLA's classic CPU loop emitters (``--xla_cpu_use_fusion_emitters=false``): on these
  programs they compile and run faster than the fusion emitters;
* 512-bit vectors where the CPU has them (``--xla_cpu_prefer_vector_width=512``): the
  rollout is elementwise work on (batch,) arrays, and LLVM's default is 256 bits;
* one LLVM module per program (``--xla_cpu_parallel_codegen_split_count=1``): splitting a
  module over threads costs more than it saves on these programs;
* small loops as one kernel (`SMALL_LOOP_FLAGS`): XLA's CPU runtime otherwise runs every
  fused kernel of a loop body as a task of its own, and a control period is ~180 of them;
  a loop is one kernel only where it holds no library call (no YNNPACK fusion, no dot:
  hence `kernels.scalar.materialize`'s sum form where these flags are in force).

`docs/performance.md` gives each choice with the benchmark that shows it. The flags are
passed only on the jaxlib releases they were checked on (`CHECKED_JAXLIB`): an unknown
flag is fatal to XLA. `xla_flags()` returns the string for users who start XLA
themselves; `small_loops()` says, read once, whether XLA runs with the small-loop flags.
"""

from __future__ import annotations

import functools
import os
import warnings
from importlib import metadata

CPU_FLAGS = ("--xla_cpu_use_fusion_emitters=false", "--xla_cpu_prefer_vector_width=512",
             "--xla_cpu_parallel_codegen_split_count=1")
# XLA_FLAGS only: backend options, which `jax.jit(compiler_options=)` cannot set
SMALL_LOOP_FLAGS = ("--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000",
                    "--xla_cpu_experimental_ynn_fusion_type=")
# LLVM at -O0: compiles a quarter faster, runs slower at large batches (compile-bound work only)
FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0",)
CHECKED_JAXLIB = ("0.10.",)  # release prefixes on which XLA takes these flags
_MARK = "JAXHYDRO_XLA_FLAGS"  # the XLA_FLAGS jaxhydro set, so child processes know them as ours
_SMALL_LOOP_MIN_BYTES = 10**8


def _jaxlib_version() -> str:
    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return ""


def _checked() -> bool:
    return _jaxlib_version().startswith(CHECKED_JAXLIB)


def xla_flags(devices: int | None = None, fast_compile: bool = False) -> str:
    """The XLA_FLAGS jaxhydro runs with, for users who start XLA themselves.

    Set it before JAX starts (e.g. ``XLA_FLAGS="$(python -c 'import jaxhydro;
    print(jaxhydro.xla_flags())')" python script.py``); a plain ``import jaxhydro`` before
    any JAX computation does the same by itself.

    Arguments:
        devices: host CPU devices to ask for (default: one per core).
        fast_compile: add LLVM's optimisation level 0, for compile-bound work with small
            batches (the test suite, `jaxhydro reproduce`): programs compile faster, run slower.

    Returns:
        The flags, space-separated; only the device count on jaxlib releases the other
        flags were not checked on.
    """
    flags = [f"--xla_force_host_platform_device_count={devices or _cores()}"]
    return " ".join(flags + _compiler_flags(fast_compile))


def _compiler_flags(fast_compile: bool) -> list[str]:
    """The flags besides the device count (which `configure` sets through JAX's own config)."""
    if not _checked():
        return []
    return list(CPU_FLAGS + SMALL_LOOP_FLAGS + (FAST_COMPILE_FLAGS if fast_compile else ()))


def _ours() -> bool:
    """Whether XLA_FLAGS is unset or was set by jaxhydro (here or in a parent process)."""
    return "XLA_FLAGS" not in os.environ or os.environ.get("XLA_FLAGS") == os.environ.get(_MARK)


def configure(fast_compile: bool | None = None) -> bool:
    """Configure XLA for jaxhydro if the user has not: see the module's docstring.

    Called by ``import jaxhydro``; the CLI and the test suite call it again with
    `fast_compile`. Leaves a user's `XLA_FLAGS` alone, does nothing with
    `JAXHYDRO_CONFIGURE_XLA=0`, and warns once (with the fix) where JAX's backend has
    already started.

    Arguments:
        fast_compile: also LLVM's optimisation level 0 (see `xla_flags`); None keeps the
            flags jaxhydro set in a parent process (a test worker, a notebook's kernel),
            else takes the defaults.

    Returns:
        Whether jaxhydro's settings are the ones XLA will start with.
    """
    if os.environ.get("JAXHYDRO_CONFIGURE_XLA", "1") == "0" or not _ours():
        return False
    import jax

    from ._compat import backends_initialized

    if backends_initialized():
        _warn_started()
        return False
    inherited = "XLA_FLAGS" in os.environ
    flags = " ".join(_compiler_flags(bool(fast_compile)))
    if flags and (fast_compile is not None or not inherited):
        os.environ["XLA_FLAGS"] = os.environ[_MARK] = flags
    if "JAX_NUM_CPU_DEVICES" not in os.environ and jax.config.jax_num_cpu_devices < 0:  # unless the user chose
        try:
            jax.config.update("jax_num_cpu_devices", _cores())
        except RuntimeError:  # the backend started after all (where JAX cannot tell beforehand)
            _warn_started()
            return False
    return True


def _cores() -> int:
    """The CPUs this process may run on (a container's limit, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


@functools.cache
def _warn_started() -> None:
    warnings.warn(
        "jaxhydro was imported after JAX started its backend, so XLA runs without jaxhydro's "
        "settings (one CPU device, small batches up to 10x slower): import jaxhydro before any JAX "
        "computation, or start Python with XLA_FLAGS set to jaxhydro.xla_flags() "
        "(JAXHYDRO_CONFIGURE_XLA=0 silences this)", stacklevel=4)


def small_loops_in(flags: str) -> bool:
    """Whether an XLA_FLAGS string asks XLA to compile small loops as one kernel: a
    small-loop byte threshold of at least 1e8 and YNNPACK fusion off, in any order and
    next to any other flags or backend options.

    Arguments:
        flags: an XLA_FLAGS value.

    Returns:
        True where both settings are present.
    """
    options, ynn_off = {}, False
    for flag in flags.split():
        name, _, value = flag.lstrip("-").partition("=")
        if name == "xla_backend_extra_options":
            options.update(kv.partition("=")[::2] for kv in value.split(","))
        elif name == "xla_cpu_experimental_ynn_fusion_type":
            ynn_off = value == ""
    threshold = options.get("xla_cpu_small_while_loop_byte_threshold", "0")
    return ynn_off and threshold.isdigit() and int(threshold) >= _SMALL_LOOP_MIN_BYTES


@functools.cache
def small_loops() -> bool:
    """Whether XLA runs with `SMALL_LOOP_FLAGS`: read once, from the XLA_FLAGS in force when
    first asked (XLA reads them once, when it starts)."""
    return small_loops_in(os.environ.get("XLA_FLAGS", ""))


def compiler_options() -> dict:
    """`CPU_FLAGS` as `jax.jit(..., compiler_options=...)` takes them, for the programs
    the library compiles itself (a Monte Carlo chunk) whatever XLA_FLAGS holds.

    Returns:
        Option names to typed values; empty off the CPU or on unchecked jaxlib releases.
    """
    import jax

    if jax.default_backend() != "cpu" or not _checked():
        return {}
    options = {}
    for flag in CPU_FLAGS:
        name, value = flag.lstrip("-").split("=")
        options[name] = {"true": True, "false": False}.get(value, int(value) if value.isdigit() else value)
    return options


