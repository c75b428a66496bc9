"""python -m benchmarks [NAMES...] [options]: run the benchmark suite.

NAMES: throughput, breakdown, baselines, roofline, gradient, thunks, tuning_step, montecarlo
(default: all but baselines, thunks, tuning_step and montecarlo, in that order; the
baselines take about 20 minutes, montecarlo (jaxhydro montecarlo end to end) about 3,
tuning_step (a step of jaxhydro tune, both reverse-mode schemes) about 3, thunks (the
thunks per control period of the forward pass and its gradient, batch --grad-batch,
the first of --horizons) about 1).

The suite runs with XLA as jaxhydro configures it for studies (one CPU device per
core and the package's flags, `jaxhydro.xla_flags()`) unless XLA_FLAGS is set, so that
throughput can be measured on 1 device and sharded over all.
Results go to benchmarks/results/<name>.json as each case finishes; rerunning
resumes (cases already there are kept) unless --fresh. A table is printed and
benchmarks/results/summary.png drawn at the end.
"""

from __future__ import annotations

import argparse
import sys

NAMES = ("throughput", "breakdown", "baselines", "roofline", "gradient", "thunks", "tuning_step", "montecarlo")
DEFAULT = ("throughput", "breakdown", "roofline", "gradient")


def parse(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n")[0])
    p.add_argument("names", nargs="*", help=f"benchmarks to run, from {', '.join(NAMES)} (default: all)")
    p.add_argument("--batches", default="1,1024,4096,16384", help="throughput batch sizes (default: %(default)s)")
    p.add_argument("--devices", default="1,all", help="device counts to shard the throughput and gradient batches over; 'all' = every host device (default: %(default)s)")
    p.add_argument("--breakdown-batch", type=int, default=1024, help="batch of the per-component timing (default: %(default)s)")
    p.add_argument("--baseline-batches", default="16,256", help="NumPy baseline batch sizes (default: %(default)s)")
    p.add_argument("--horizons", default="1,3,10", help="gradient horizons in s (default: %(default)s)")
    p.add_argument("--grad-batch", type=int, default=64, help="batch of the gradient and tuning_step benchmarks (default: %(default)s)")
    p.add_argument("--roofline-batch", type=int, default=4096, help="batch whose throughput the roofline uses (default: %(default)s)")
    p.add_argument("--mc-samples", default="2048,10000,20000", help="Monte Carlo study sizes (default: %(default)s)")
    p.add_argument("--mc-chunk", type=int, default=2048, help="Monte Carlo chunk (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats after warm-up (default: %(default)s)")
    p.add_argument("--budget", type=float, default=60.0, help="seconds of repeats per case before stopping early")
    p.add_argument("--fresh", action="store_true", help="discard earlier results instead of resuming")
    args = p.parse_args(argv)
    unknown = [n for n in args.names if n not in NAMES]
    if unknown:
        p.error(f"unknown benchmark(s) {unknown}; choose from {', '.join(NAMES)}")

    def sizes(text, what):
        try:
            vals = [int(v) for v in text.split(",") if v]
        except ValueError:
            p.error(f"{what} must be comma-separated integers, got {text!r}")
        if not vals or min(vals) < 1:
            p.error(f"{what} must be integers >= 1, got {text!r}")
        return vals

    args.batches = sizes(args.batches, "--batches")
    args.baseline_batches = sizes(args.baseline_batches, "--baseline-batches")
    args.mc_samples = sizes(args.mc_samples, "--mc-samples")
    for what in ("grad_batch", "roofline_batch", "breakdown_batch", "repeats", "mc_chunk"):
        if getattr(args, what) < 1:
            p.error(f"--{what.replace('_', '-')} must be >= 1, got {getattr(args, what)}")
    try:
        args.horizons = [float(v) for v in args.horizons.split(",") if v]
    except ValueError:
        p.error(f"--horizons must be comma-separated seconds, got {args.horizons!r}")
    if not args.horizons or min(args.horizons) <= 0:
        p.error("--horizons must be positive")
    return args


def main(argv=None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    from jaxhydro import _xla

    _xla.configure(fast_compile=False)  # the studies' settings, even under a fast-compiling parent
    import jax

    from . import report, suite  # after parsing: bad arguments fail before JAX starts

    n_dev = jax.device_count()
    devices = sorted({n_dev if d == "all" else int(d) for d in args.devices.split(",") if d})
    if not devices or min(devices) < 1 or max(devices) > n_dev:
        print(f"--devices must name counts from 1 to {n_dev} (or 'all'), got {args.devices!r}", file=sys.stderr)
        return 2
    names = args.names or list(DEFAULT)
    log = lambda msg: print(msg, flush=True)
    results = {}
    for name in names:
        log(f"[{name}]")
        if name == "throughput":
            results[name] = suite.throughput(args.batches, devices, args.repeats, args.budget, args.fresh, log)
        elif name == "breakdown":
            results[name] = suite.breakdown(args.breakdown_batch, log)
        elif name == "baselines":
            results[name] = suite.baselines(args.baseline_batches, args.repeats, args.budget, args.fresh, log)
        elif name == "roofline":
            results[name] = suite.roofline(args.roofline_batch, args.fresh, log, results.get("throughput"))
        elif name == "gradient":
            results[name] = suite.gradient(args.horizons, args.grad_batch, args.repeats, args.budget, args.fresh, log, devices)
        elif name == "thunks":
            results[name] = suite.thunks(args.grad_batch, args.horizons[0], args.repeats, args.budget, log)
        elif name == "tuning_step":
            results[name] = suite.tuning_step(args.grad_batch, args.repeats, args.budget, args.fresh, log)
        elif name == "montecarlo":
            results[name] = suite.montecarlo(args.mc_samples, args.mc_chunk, args.fresh, log)
    print(report.table())
    report.figure()
    return 0


if __name__ == "__main__":
    sys.exit(main())
