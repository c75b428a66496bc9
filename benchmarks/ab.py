"""python -m benchmarks.ab OTHER_FAST_PY [options]: the current `jaxhydro/rollout/fast.py`
against another version of it, both compiled in one process and timed in alternation.

On a shared machine whose speed drifts by tens of percent within minutes, runs in separate
processes compare badly; here both versions' programs run in turn in the same process, so a
drift shifts both alike. OTHER_FAST_PY is a file, e.g. the last commit's:

    git show HEAD:jaxhydro/rollout/fast.py > /tmp/fast_head.py
    python -m benchmarks.ab /tmp/fast_head.py --case gains --batch 64 --horizon 1

Cases: `gains`, the gradient benchmark's cost (mean RMS error of a batch of payloads, PISMC
designed from (poles, log gammas, log delta), one device) and its gradient; `tuning`, one
step of `jaxhydro tune` (`tuning.value_and_grad` and `tuning.forward` of the default
objective, the batch sharded over every device). Prints each program's trace + compile
time, the largest relative difference between the versions' results, and the minimum and
median of the timed runs. `--other-setup` runs Python statements before the other version
is traced, for changes outside `fast.py` (say, a monkeypatched kernel function).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time

from jaxhydro import _xla


def _load(path):
    spec = importlib.util.spec_from_file_location("jaxhydro.rollout._fast_other", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.ab", description=__doc__.split("\n")[0])
    p.add_argument("other", help="path of the other version of jaxhydro/rollout/fast.py")
    p.add_argument("--case", choices=("gains", "tuning"), default="gains", help="what to compile and time (default: %(default)s)")
    p.add_argument("--batch", type=int, default=64, help="samples (default: %(default)s)")
    p.add_argument("--horizon", type=float, default=1.0, help="rollout horizon in s (default: %(default)s)")
    p.add_argument("--only", choices=("forward", "gradient"), help="compile and time only this program")
    p.add_argument("--checkpoint", action="store_true",
                   help="the rollout in sqrt(n) rematerialised segments (`checkpoint=True`) instead of per step")
    p.add_argument("--other-setup", metavar="PYTHON",
                   help="Python statements run before the other version is traced (JAX's caches cleared "
                        "after), e.g. with OTHER_FAST_PY = jaxhydro/rollout/fast.py to compare materialize's forms: "
                        "'from jaxhydro.kernels import scalar; scalar._sum_form = scalar._product_form'")
    p.add_argument("--repeats", type=int, default=10, help="timed runs of each program (default: %(default)s)")
    p.add_argument("--census", action="store_true",
                   help="also print each program's thunks per control period and its multiplies/adds/subtracts, "
                        "lowered and optimised (`benchmarks.hlo`)")
    args = p.parse_args(argv)
    if args.batch < 1 or args.horizon <= 0 or args.repeats < 1:
        p.error("--batch and --repeats must be >= 1 and --horizon > 0")
    _xla.configure(fast_compile=False)

    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import jaxhydro.rollout as rollout

    from . import common, hlo, suite

    other = _load(args.other)
    # make() builds fresh functions for each version: jit caches its traces by function
    if args.case == "gains":
        arguments = (suite.THETA0, suite.payloads(args.batch))

        def make():
            cost = suite.gains_cost(args.horizon, args.checkpoint)
            return {"forward": cost, "gradient": jax.grad(cost)}
    else:
        import jaxhydro as jh
        from jaxhydro._compat import unwrap_jit
        from jaxhydro.reproduce import PAPER_MOTION
        from jaxhydro.studies import Uncertainty, tuning

        ref, plant, unc = jh.CycloidalReference(**PAPER_MOTION), jh.default_plant(), Uncertainty.paper_default()
        g0 = tuning.initial_gains("pismc", plant, ref)
        arguments = (g0, tuning.evaluation_draws(unc, plant, 0, args.batch))
        objective = tuning.make_objective(plant, g0, ref, unc, t_final=args.horizon, checkpoint=args.checkpoint)
        forward, value_and_grad = unwrap_jit(tuning.forward), unwrap_jit(tuning.value_and_grad)
        make = lambda: {"forward": lambda g, d: forward(objective, g, d),
                        "gradient": lambda g, d: value_and_grad(objective, g, d)}  # fmt: skip
    programs = {}
    for version, fn in (("current", rollout.fast.simulate_fast), ("other", other.simulate_fast)):
        rollout.simulate_fast = fn  # what run_prepared calls
        if version == "other" and args.other_setup:
            exec(args.other_setup, {})
            jax.clear_caches()  # JAX keeps the traces (and batched jaxprs) of the first version
        for kind, f in make().items():
            if args.only and kind != args.only:
                continue
            t0 = time.perf_counter()
            lowered = jax.jit(f).lower(*arguments)
            programs[f"{version}/{kind}"] = lowered.compile()
            print(f"{version} {kind}: trace + compile {time.perf_counter() - t0:.1f} s", flush=True)
            if args.census:
                text = programs[f"{version}/{kind}"].as_text()
                periods = hlo.per_period(text, int(round(args.horizon / suite.DT)))
                ops = (sum(hlo.arithmetic(t).values()) for t in (lowered.as_text(dialect="hlo"), text))
                print(f"  thunks per period {periods['total']} {periods['loops']}; arithmetic lowered "
                      f"{next(ops)}, optimised {next(ops)}")
    rollout.simulate_fast = rollout.fast.simulate_fast
    for kind in ("forward", "gradient"):
        if f"current/{kind}" in programs:
            a, b = (jax.tree.leaves(programs[f"{v}/{kind}"](*arguments)) for v in ("current", "other"))
            diff = max(float(np.max(np.abs(x - y) / np.maximum(np.abs(y), 1e-300))) for x, y in zip(a, b))
            print(f"{kind}: largest relative difference {diff:.2e}")
    times = common.time_interleaved(programs, *arguments, repeats=args.repeats, budget_s=120)
    for name, t in times.items():
        print(f"{name}: min {t['min_s'] * 1e3:.2f} ms, median {t['median_s'] * 1e3:.2f} ms")


if __name__ == "__main__":
    sys.exit(main())
