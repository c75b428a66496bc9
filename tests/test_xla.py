"""`import jaxhydro` configures XLA (devices, flags) unless the user did, and the private
JAX uses of `jaxhydro._compat` still answer on the installed releases."""

import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import pytest

from jaxhydro import _compat, _xla

PROBE = """
import os, warnings
warnings.simplefilter("always")
{before}
import jaxhydro, jax
from jaxhydro import _xla
print(len(jax.devices()), _xla.small_loops(), repr(os.environ.get("XLA_FLAGS")))
"""


def _probe(env_changes: dict, before: str = "") -> tuple[list, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXHYDRO_XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.update(env_changes)
    out = subprocess.run([sys.executable, "-c", PROBE.format(before=before)], env=env, capture_output=True,
                         text=True, check=True, timeout=120)  # fmt: skip
    return out.stdout.strip().split(maxsplit=2), out.stderr


@pytest.mark.skipif(not _xla._checked(), reason="jaxhydro's XLA flags are passed on checked jaxlib releases only")
def test_import_configures_xla_unless_the_user_did():
    """A plain `import jaxhydro` first: one device per core and the small-loop flags; a
    user's XLA_FLAGS left alone; JAXHYDRO_CONFIGURE_XLA=0 leaves XLA as JAX starts it;
    imported after JAX started: one warning that names the fix."""
    (devices, loops, flags), _ = _probe({})
    assert int(devices) == _xla._cores() and loops == "True"
    assert all(f in flags for f in _xla.CPU_FLAGS + _xla.SMALL_LOOP_FLAGS)
    # a child of a process that jaxhydro configured (a test worker, a notebook's kernel)
    # keeps its flags, fast-compile ones included, and gets one device per core too
    fast = " ".join(_xla.xla_flags(fast_compile=True).split()[1:])
    (devices, loops, flags), _ = _probe({"XLA_FLAGS": fast, "JAXHYDRO_XLA_FLAGS": fast})
    assert (int(devices), loops, flags) == (_xla._cores(), "True", repr(fast))
    # a device count the user gave JAX itself is kept
    (devices, loops, _), _ = _probe({}, before="import jax; jax.config.update('jax_num_cpu_devices', 1)")
    assert (devices, loops) == ("1", "True")
    user = "--xla_force_host_platform_device_count=1"
    (devices, loops, flags), _ = _probe({"XLA_FLAGS": user})
    assert (devices, loops, flags) == ("1", "False", repr(user))
    (devices, loops, flags), _ = _probe({"JAXHYDRO_CONFIGURE_XLA": "0"})
    assert (devices, loops, flags) == ("1", "False", "None")
    (devices, loops, _), err = _probe({}, before="import jax.numpy as jnp; jnp.zeros(1)")
    assert (devices, loops) == ("1", "False")
    assert err.count("imported after JAX started its backend") == 1 and "jaxhydro.xla_flags()" in err


def test_small_loop_flags_are_parsed_not_matched():
    """What XLA was asked for, whatever the order, spacing or neighbouring options."""
    on = " ".join(_xla.SMALL_LOOP_FLAGS)
    assert _xla.small_loops_in(on)
    assert _xla.small_loops_in(" ".join(reversed(_xla.SMALL_LOOP_FLAGS)) + "  --xla_dump_to=/tmp/x")
    assert _xla.small_loops_in("--xla_cpu_experimental_ynn_fusion_type= --xla_backend_extra_options="
                               "foo=1,xla_cpu_small_while_loop_byte_threshold=200000000")
    assert not _xla.small_loops_in(_xla.SMALL_LOOP_FLAGS[0])  # YNNPACK fusion still on
    assert not _xla.small_loops_in("--xla_cpu_experimental_ynn_fusion_type= --xla_backend_extra_options="
                                   "xla_cpu_small_while_loop_byte_threshold=1000")
    assert not _xla.small_loops_in("")
    assert _xla.xla_flags(devices=3).startswith("--xla_force_host_platform_device_count=3")


def test_compat_under_jit_and_unwrap():
    """`_compat.under_jit` tells tracing under jit from eager transformations, and
    `unwrap_jit` gives the undecorated function of an `eqx.filter_jit`."""
    seen = []

    def probe(x):
        seen.append(_compat.under_jit())
        return x

    jax.jit(probe)(1.0)
    jax.vmap(probe)(jnp.ones(2))
    probe(1.0)
    assert seen == [True, False, False]

    def f(x):
        return 2 * x

    jitted = eqx.filter_jit(f)
    assert _compat.unwrap_jit(jitted) is f and _compat.unwrap_jit(f) is f


def test_compat_backends_initialized():
    jnp.zeros(1).block_until_ready()
    assert _compat.backends_initialized()


def test_compat_dce_jaxpr_removes_dead_equations():
    jaxpr = jax.make_jaxpr(lambda x: (jnp.cos(x), jnp.sin(x))[1])(1.0).jaxpr
    pruned = _compat.dce_jaxpr(jaxpr)
    assert pruned is not None, "jaxhydro._compat.dce_jaxpr: this JAX no longer offers the pass"
    assert [e.primitive.name for e in pruned.eqns] == ["sin"] and len(jaxpr.eqns) == 2
