"""python -m benchmarks.plain: what a user's own script gets with jaxhydro's defaults.

A plain script: it imports jaxhydro first and sets nothing (no XLA_FLAGS, no private
module), so XLA runs as `import jaxhydro` configures it. It then runs the README's idiom,
``jax.jit(jax.vmap(lambda xi: jh.simulate(plant.with_payload(xi), ...)))``, on payload
batches sharded over every device (the 3 s paper motion, dt = 1 ms, float64), and the
gradient of the batch's mean RMS error with respect to PISMC's gains (batch 64, 3 s,
reverse mode storing each step) against its forward pass. Writes results/plain.json.

Run it in a fresh process with XLA_FLAGS unset; it records what was set.
"""

from __future__ import annotations

import os
import sys
import time

_USER_FLAGS = os.environ.get("XLA_FLAGS")  # before jaxhydro sets its own

import jaxhydro as jh  # noqa: E402, I001 (first: it configures XLA before JAX starts)
import jax  # noqa: E402

from . import common, suite  # noqa: E402

BATCHES = (1, 1024)
GRAD_BATCH, GRAD_HORIZON = 64, 3.0


def _throughput(plant, ctrl, ref, batch, log) -> dict:
    devices = jax.device_count() if batch % jax.device_count() == 0 else 1
    xs = suite.sharded(suite.payloads(batch), devices)
    timing, (rms, status), _ = common.time_jax(suite.batch_rollout(plant, ctrl, ref), xs, repeats=5, budget_s=30.0)
    case = dict(batch=batch, devices=devices, **timing, trajectories_per_s=batch / timing["median_s"],
                finished=int((status == jh.Status.FINISHED).sum()))  # fmt: skip
    log(f"  batch {batch} on {devices} device(s): {case['trajectories_per_s']:,.0f} trajectories/s, "
        f"trace + compile {timing['compile_s']:.2f} s")  # fmt: skip
    return case


def _gradient(log) -> dict:
    xs = suite.sharded(suite.payloads(GRAD_BATCH), jax.device_count())
    cost = suite.gains_cost(GRAD_HORIZON, checkpoint=False)
    t0 = time.perf_counter()
    gradient = jax.jit(jax.grad(cost)).lower(suite.THETA0, xs).compile()
    grad_compile = time.perf_counter() - t0
    forward = jax.jit(cost).lower(suite.THETA0, xs).compile()
    t = common.time_interleaved(dict(gradient=gradient, forward=forward), suite.THETA0, xs, repeats=5, budget_s=60.0)
    case = dict(batch=GRAD_BATCH, horizon_s=GRAD_HORIZON, gradient_compile_s=grad_compile, **t,
                ratio=t["gradient"]["median_s"] / t["forward"]["median_s"],
                ratio_of_minima=t["gradient"]["min_s"] / t["forward"]["min_s"])  # fmt: skip
    log(f"  gradient (batch {GRAD_BATCH}, {GRAD_HORIZON:g} s): {case['ratio']:.2f}x the forward pass "
        f"(of minima {case['ratio_of_minima']:.2f}x), compile {grad_compile:.1f} s")  # fmt: skip
    return case


def main() -> int:
    log = lambda msg: print(msg, flush=True)
    log(f"devices: {jax.device_count()} ({jax.devices()[0].platform}); XLA_FLAGS set by the user: {_USER_FLAGS!r}")
    plant, ctrl, ref = suite.setup()
    res = dict(machine=common.machine(), user_xla_flags=_USER_FLAGS, devices=jax.device_count(),
               xla_flags=os.environ.get("XLA_FLAGS"), throughput={}, gradient=None)  # fmt: skip
    for b in BATCHES:
        res["throughput"][str(b)] = _throughput(plant, ctrl, ref, b, log)
        common.save("plain", res)
    res["gradient"] = _gradient(log)
    print(f"written to {common.save('plain', res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
