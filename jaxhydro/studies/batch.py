"""One prepared closed loop run per sample of uncertain parameters: what every study vmaps.

`SampleRollout(values)` builds the sample's plant (`parameters.apply`) and runs
the rollout (the fast kernel; the reference path for plants it cannot take),
returning the per-sample metrics of `metrics`. It is an `equinox.Module`: the
settings are static, so one compiled program serves every chunk of a study,
and the function is differentiable in `values` (worst case, sensitivity, tuning).
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .. import _xla, capacity
from ..kernels.arm import ArmSpec, UnsupportedArm
from ..kernels.plant import kernel_spec_and_reason
from ..rollout import _prepare, run_prepared
from ..rollout.feedback import Feedback
from ..utils import gc_paused, start_compiling
from ..valve import substeps_for
from . import parameters

SAMPLE = "sample"  # the values' entry with each sample's index, where the sensors' noise needs it

PER_JOINT_METRICS = ("rms_error", "max_error", "rms_u", "u_total_variation", "peak_load_pressure", "time_at_limit")


def metrics(result) -> dict:
    """Per-sample metrics of a `SimResult`: the PER_JOINT_METRICS (N,) each (rad, rad, V, V,
    Pa, s; time_at_limit = saturated fraction x t_stop), status, chattering, t_stop (s)
    and the saved tracking error (S, N) rad as float32 (for envelopes)."""
    s = result.summary
    return dict(
        rms_error=s.rms_error, max_error=s.max_error, rms_u=s.rms_u, u_total_variation=s.u_total_variation,
        peak_load_pressure=s.peak_load_pressure, time_at_limit=s.saturated_fraction * result.t_stop,
        status=result.status, chattering=result.chattering, t_stop=result.t_stop,
        error=result.error.astype(jnp.float32),
    )  # fmt: skip


def _probe_spec(plant, probes):
    """The kernel's ArmSpec for every plant the study may build: an entry is a structural
    zero only if it is zero on the nominal plant and at the ends of every support; raises
    `UnsupportedArm` where the kernel does not apply (e.g. dynamics overridden by a subclass)."""
    nominal, why = kernel_spec_and_reason(plant)
    if nominal is None:
        raise UnsupportedArm(why)
    plants = [plant] + [parameters.apply(plant, v) for v in probes]
    arm, gravity = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[(p.arm, p.gravity) for p in plants])
    return ArmSpec.from_arm(arm, gravity, batched=True)


def check_study_capacity(plant, reference, uncertainty, t_final) -> None:
    """The reference against the actuators (`jaxhydro.capacity`) for a study: an error where
    the nominal plant cannot follow it, a warning where the study's largest payload cannot
    (those samples will stop with "pressure beyond supply", counted per sample)."""
    capacity.check(plant, reference, t_final, context="study")
    high = uncertainty.support(plant).get("payload", (None, None))[1]
    if high is None or not capacity.applies(plant, reference):
        return
    high = float(np.max(high))
    problems = capacity.capacity(parameters.apply(plant, {"payload": high}), reference, t_final).problems()
    if problems:
        warnings.warn(f"at the study's largest payload ({high:g} kg) {problems}: such samples will stop with "
                      "'pressure beyond supply'", stacklevel=3)  # fmt: skip


class SampleRollout(eqx.Module):
    """The closed loop of one sample: `__call__(values) -> SimResult`; `metrics(values) -> dict`."""

    plant: object
    controller: object
    reference: object
    x0: jax.Array
    max_error: jax.Array
    cfg: object = eqx.field(static=True)
    spec: object = eqx.field(static=True)
    feedback: Feedback | None = None

    @classmethod
    def build(cls, plant, controller, reference, uncertainty, t_final=3.0, dt=1e-3, *, save_every=1,
              checkpoint=False, max_error=float(np.pi), delay=0, estimator=None, seed=0, pressure_limit=1.0):  # fmt: skip
        """Check the settings (before anything compiles) and fix the static parts (`delay`,
        `estimator`: as in `jaxhydro.simulate`; sample i's sensor noise from
        fold_in(key(seed), i)). The RK4 steps per period resolve the fastest valve the
        study may draw (`valve.substeps_for`)."""
        parameters.check_plant(plant, uncertainty.names)
        check_study_capacity(plant, reference, uncertainty, t_final)
        support = uncertainty.support(plant)
        fast = {k: hi for k, (_, hi) in support.items() if parameters.get(k).symbol == "omega_v"}
        fastest = parameters.apply(plant, fast) if fast else plant
        cfg, _, x0, max_error = _prepare(
            plant, controller, reference, t_final, dt, save_every=save_every, checkpoint=checkpoint,
            max_error=max_error, kernel="reference", delay=delay, substeps=substeps_for(fastest.valve, dt),
            pressure_limit=pressure_limit,
        )  # fmt: skip
        feedback = Feedback.of(plant, estimator, jax.random.fold_in(jax.random.key(seed), 0x5E45))
        probes = [{k: (lo if i == 0 else hi) for k, (lo, hi) in support.items()} for i in (0, 1)]
        try:
            spec = _probe_spec(plant, probes)
        except UnsupportedArm as exc:
            warnings.warn(f"the study uses the reference rollout: {exc}", stacklevel=3)
            spec = None
        return cls(plant, controller, reference, x0, max_error, cfg, spec, feedback)

    def plant_for(self, values: dict):
        """The sample's plant (`values` without its `SAMPLE` index)."""
        return parameters.apply(self.plant, {k: v for k, v in values.items() if k != SAMPLE})

    def __call__(self, values: dict):
        return self.simulate(self.plant_for(values), values.get(SAMPLE))

    def simulate(self, p, index=None):
        """The closed loop on plant p (one sample's, from `plant_for`); `index`: the sample's,
        which its sensor noise is drawn for (fold_in(key, index))."""
        feedback = self.feedback
        if feedback is not None and index is not None:
            key = jax.random.fold_in(feedback.key, jnp.asarray(index).astype(jnp.uint32))
            feedback = eqx.tree_at(lambda f: f.key, feedback, key)
        return run_prepared(p, self.controller, self.reference, self.x0, self.max_error, self.cfg, self.spec, feedback)

    @property
    def needs_index(self) -> bool:
        """Whether each sample's values must carry its index (`SAMPLE`): the sensors draw noise."""
        return self.feedback is not None and self.plant.sensors is not None

    def metrics(self, values: dict) -> dict:
        return metrics(self(values))


def metrics_program(rollout: SampleRollout):
    """`values -> jax.vmap(rollout.metrics)(values)`, jitted with the rollout (nominal
    plant, controller, reference) as constants of the program, not arguments: XLA folds
    the kernel's constants that no sample changes (less HLO, a faster compile), and with
    XLA's classic CPU emitters (`_xla.compiler_options`: faster to compile and to run).
    One per study and controller; every chunk (one shape) reuses its compilation."""
    return jax.jit(lambda values: jax.vmap(rollout.metrics)(values), compiler_options=_xla.compiler_options())


def run_batch(program, values: dict, devices=None) -> dict:
    """Metrics of every sample of `values` (name -> (K, ...)) as NumPy arrays by `program`
    (`metrics_program`, or its compiled form from `compile_in_background`), the batch
    sharded over `devices` (default: this process's local devices) on a 1-D mesh."""
    devices = devices or jax.local_devices()
    k = len(next(iter(values.values())))
    pad = (-k) % len(devices)
    if pad:
        values = {n: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) for n, v in values.items()}
    out = jax.device_get(program(shard(values, devices)))
    return {n: np.asarray(v)[:k] for n, v in out.items()}


def _sharding(k: int, devices):
    """Where `shard` places a batch of k samples: split over the devices on a 1-D mesh when
    k divides evenly, else on the first one."""
    if len(devices) == 1 or k % len(devices):
        return jax.sharding.SingleDeviceSharding(devices[0])
    return NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))


def shard(values: dict, devices=None) -> dict:
    """`values` (name -> (K, ...)) placed with the batch axis split over `devices`
    (default: this process's local devices) on a 1-D mesh; K must divide evenly, else
    the arrays stay on the first device."""
    devices = devices or jax.local_devices()
    k = len(next(iter(values.values())))
    return jax.device_put({n: jnp.asarray(v) for n, v in values.items()}, _sharding(k, devices))


def compile_in_background(program, shapes: dict, devices=None):
    """Trace and lower `program` (`metrics_program`) for a batch of `shapes` (name -> (K,
    ...), float) placed as `run_batch` places it, then start XLA's compilation in a thread
    of its own: XLA releases the GIL while it compiles, so the caller samples the first
    chunk (and other programs compile) meanwhile. Tracing and lowering stay in the
    caller's thread: they hold the GIL, and beside the sampling they slowed each other.
    Returns a function that waits for the compiled program and
    returns it (re-raising what the compilation raised)."""
    devices = devices or jax.local_devices()
    k = next(iter(shapes.values()))[0]
    k += (-k) % len(devices)  # run_batch pads to a multiple of the devices
    dtype = jnp.result_type(float)
    args = {n: jax.ShapeDtypeStruct((k,) + tuple(s[1:]), dtype, sharding=_sharding(k, devices)) for n, s in shapes.items()}
    with gc_paused():
        lowered = program.trace(args).lower()
    return start_compiling([lowered], workers=1)[0]


def in_chunks(fn, draws: dict, chunk: int):
    """fn(part) over `draws` (name -> (K, ...)) `chunk` samples at a time (one compiled
    shape: the last part padded with its last sample); the K results concatenated as
    NumPy arrays (fn returns a pytree of (chunk, ...) arrays)."""
    k = len(next(iter(draws.values())))
    parts = []
    for lo in range(0, k, chunk):
        part = {n: np.asarray(v[lo: lo + chunk]) for n, v in draws.items()}
        m = len(next(iter(part.values())))
        if m < chunk:
            part = {n: np.concatenate([v, np.repeat(v[-1:], chunk - m, 0)]) for n, v in part.items()}
        parts.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[:m], jax.device_get(fn(part))))
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)
