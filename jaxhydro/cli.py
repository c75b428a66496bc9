"""The `jaxhydro` command line."""

from __future__ import annotations

import argparse
import os
import sys

from ._version import __version__


def _reproduce(args) -> int:
    from . import reproduce
    from .studies import gains as gains_lib

    try:
        given = gains_lib.load_by_controller(args.gains)
        reproduce.check_gains(given)
    except ValueError as exc:
        print(f"jaxhydro reproduce: {exc}", file=sys.stderr)
        return 2
    report = reproduce.run(args.out, gains=given)
    return 0 if all(report["checks"].values()) or not args.strict else 1


def _montecarlo(args) -> int:
    import jax

    if args.num_processes > 1:  # before JAX starts its backend
        if not args.coordinator:
            raise SystemExit("jaxhydro montecarlo: --num-processes > 1 needs --coordinator HOST:PORT")
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    from . import CycloidalReference, default_plant
    from .reproduce import PAPER_MOTION
    from .studies import gains as gains_lib
    from .studies import robustness
    from .studies.uncertainty import Uncertainty

    try:
        unc = Uncertainty.from_json(args.uncertainty) if args.uncertainty else Uncertainty.paper_default()
        names = [c.strip() for c in args.controllers.split(",") if c.strip()]
        for c in names:
            if c not in gains_lib.CONTROLLERS:
                raise ValueError(f"--controllers: unknown controller {c!r}; choose from {sorted(gains_lib.CONTROLLERS)}")
        given = gains_lib.load_by_controller(args.gains)
        unused = set(given) - set(names)
        if unused:
            raise ValueError(f"--gains given for {sorted(unused)}, which --controllers does not run")
        reference = CycloidalReference(**PAPER_MOTION)
        plant = default_plant()
        controllers = {c: gains_lib.design(c, plant, reference, given.get(c)) for c in names}
        grad_for = [] if args.gradient_for == "none" else [c.strip() for c in args.gradient_for.split(",")]
        summary = robustness.run(
            plant, controllers, reference, unc, args.samples, out=args.out, seed=args.seed, chunk=args.chunk,
            resume=args.resume, t_final=args.t_final, dt=args.dt, envelope_every=args.envelope_every,
            gradient_for=grad_for, starts=args.worst_case_starts, steps=args.worst_case_steps,
            vertices=args.worst_case_vertices,
            learning_rate=args.learning_rate, sensitivity_batch=args.sensitivity_batch, progress=not args.quiet,
        )  # fmt: skip
    except (ValueError, TypeError) as exc:
        print(f"jaxhydro montecarlo: {exc}", file=sys.stderr)
        return 2
    if jax.process_index() == 0:
        print(robustness.table(summary))
        print(f"written to {args.out}/ (summary.json, chunks/, figures)")
    return 0


def _tune(args) -> int:
    from . import CycloidalReference, default_plant
    from .reproduce import PAPER_MOTION
    from .studies import gains as gains_lib
    from .studies import tuning
    from .studies.uncertainty import Uncertainty

    try:
        unc = Uncertainty.from_json(args.uncertainty) if args.uncertainty else Uncertainty.paper_default()
        if args.controller not in gains_lib.CONTROLLERS:
            raise ValueError(f"--controller must be one of {sorted(gains_lib.CONTROLLERS)}, got {args.controller!r}")
        init = gains_lib.load(args.gains) if args.gains else None
        if init and init["controller"] != args.controller:
            raise ValueError(f"--gains is for {init['controller']!r}, not --controller {args.controller!r}")
        for name in ("steps", "batch", "holdout"):
            if getattr(args, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
        if args.schedule < 0 or args.schedule == 1:
            raise ValueError(f"--schedule must be 0 (fixed gains) or a number of knots >= 2, got {args.schedule}")
        if args.vertices < 0:
            raise ValueError(f"--vertices must be >= 0, got {args.vertices}")
        if args.tail < 0:
            raise ValueError(f"--tail must be >= 0, got {args.tail}")
        if args.tail and args.reduce != "cvar":
            raise ValueError("--tail needs --reduce cvar (the mean weighs every plant)")
        if not args.max_step > 0:
            raise ValueError(f"--max-step must be > 0, got {args.max_step}")
        if not args.learning_rate > 0:
            raise ValueError(f"--learning-rate must be > 0, got {args.learning_rate}")
        ref = CycloidalReference(**PAPER_MOTION)
        if not 0 <= args.smoothing < 1:
            raise ValueError(f"--smoothing must be in [0, 1), got {args.smoothing}")
        if not 0 < args.margin_cap < float("inf"):
            raise ValueError(f"--margin-cap must be a positive finite number, got {args.margin_cap}")
        if not 0 < args.pressure_cap <= 1:
            raise ValueError(f"--pressure-cap must be in (0, 1], got {args.pressure_cap}")
        if not args.pole_cap > 0:
            raise ValueError(f"--pole-cap must be > 0 rad/s (inf: no cap), got {args.pole_cap}")
        if not 0 <= args.roughness < float("inf"):
            raise ValueError(f"--roughness must be a finite number >= 0, got {args.roughness}")
        cost = tuning.Cost(reduce=args.reduce, alpha=args.alpha, smoothing=args.smoothing, margin_cap=args.margin_cap,
                           pressure_cap=args.pressure_cap, roughness=args.roughness, pole_cap=args.pole_cap,
                           chattering_gradient=args.chattering_gradient)  # fmt: skip
        report = tuning.run(default_plant(), args.controller, ref, unc, args.out, steps=args.steps, batch=args.batch,
                            holdout=args.holdout, seed=args.seed, learning_rate=args.learning_rate,
                            t_final=args.t_final, init=init, resume=args.resume, progress=not args.quiet,
                            cost=cost, fresh_samples=not args.fixed_batch, tune_c3=args.tune_c3,
                            method=args.method, vertices=args.vertices, max_step=args.max_step,
                            schedule=args.schedule, tail=args.tail,
                            baseline_methods=[m for m in args.baselines.split(",") if m] if args.baselines else ())  # fmt: skip
    except (ValueError, TypeError) as exc:
        print(f"jaxhydro tune: {exc}", file=sys.stderr)
        return 2
    h = report["held_out"]
    for k in [k for k in h if isinstance(h[k], dict) and "cost" in h[k]]:
        mx, rms = h[k]["worst_joint_max_error_rad"], h[k]["worst_joint_rms_error_rad"]
        print(f"{k:>11}: held-out cost {h[k]['cost']:.4g}, worst-joint max error median {1e3 * mx['q50']:.3f} mrad, "
              f"RMS median {1e3 * rms['q50']:.3f} q99 {1e3 * rms['q99']:.3f} mrad, chattering {h[k]['n_chattering']}, "
              f"failed {h[k]['n_failed']}")  # fmt: skip
    for cond, blk in report["unseen"].items():
        print(f"{cond:>11}: " + ", ".join(f"{k} cost {v['cost']:.4g} (failed {v['n_failed']}, chattering "
                                          f"{v['n_chattering']})" for k, v in blk.items() if k != "description"))
    print(f"eval-batch cost {report['eval_cost']['start']:.4g} -> {report['eval_cost']['tuned']:.4g}; "
          f"written to {args.out}/ (gains.json, report.json, history.json, figures)")
    return 0


def _bench(args) -> int:
    import pathlib

    # the suite lives in the repository's benchmarks/ folder, not in the package
    if not (pathlib.Path.cwd() / "benchmarks" / "__main__.py").exists():
        print(
            "jaxhydro bench: the benchmark suite is not part of the installed package; it lives in the "
            "benchmarks/ folder of the jaxhydro repository. Clone the repository, install it from there "
            "(pip install -e .) and run `jaxhydro bench --help` from the clone's root.",
            file=sys.stderr,
        )
        return 2
    sys.path.insert(0, os.getcwd())
    from benchmarks.__main__ import main as bench_main

    return bench_main(args.rest)


def _bench_argv(rest) -> int:
    """`jaxhydro bench ...`: everything after 'bench' goes to the suite (its --help too)."""
    return _bench(argparse.Namespace(rest=list(rest)))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxhydro",
        description="Simulate hydraulic robot manipulators under PISMC and IJC control (JAX).",
    )
    p.add_argument("--version", action="version", version=f"jaxhydro {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser(
        "reproduce", help="run the paper's experiment on the default arm; write figures and metrics",
        description="Run the paper's experiment on the default arm (PISMC and IJC, 0 and 10 kg, the gamma bounds, "
        "chattering) and write figures, metrics.json and report.json. Compile-bound: unless XLA_FLAGS is set it "
        "starts XLA with its faster-compiling CPU emitters (--xla_cpu_use_fusion_emitters=false, jaxlib 0.10).",
    )
    r.add_argument("--out", default="reproduce_out", help="output folder (default: %(default)s)")
    r.add_argument("--strict", action="store_true", help="exit 1 if any of the study's bars fails")
    r.add_argument("--gains", action="append", metavar="gains.json",
                   help="gains file from jaxhydro tune, for PISMC or IJC; repeat for both (default: docs/model.md's)")
    r.set_defaults(func=_reproduce)
    m = sub.add_parser(
        "montecarlo",
        help="robustness study: the default arm under sampled payload and hydraulic parameters",
        description="Monte Carlo over plant parameters: every controller designed once on the nominal default arm, "
        "every sample runs the paper's closed loop (chunked, sharded over all local devices, results written per "
        "chunk). Then the worst case by gradient and the sensitivity ranking. Writes OUT/summary.json, "
        "OUT/chunks/*.npz, OUT/envelope.npz and figures.",
    )
    m.add_argument("--samples", type=int, default=1000, help="number of sampled plants (default: %(default)s)")
    m.add_argument("--uncertainty", metavar="SPEC.json",
                   help="JSON file (or inline JSON) name -> distribution, e.g. "
                   '{"payload": {"dist": "uniform", "low": 0, "high": 10}, "Kt": {"dist": "normal", "mean": 1, '
                   '"std": 0.05, "relative": true, "per_joint": true}}; dists: uniform (low, high), normal (mean, '
                   "std), lognormal (median, sigma). Default: payload uniform 0-10 kg; beta_e, Kt, Vt, Bm, Ps one "
                   "relative factor per sample, uniform 0.9-1.1")  # fmt: skip
    m.add_argument("--controllers", default="pismc,ijc", help="comma-separated: pismc, ijc (default: %(default)s)")
    m.add_argument("--seed", type=int, default=0, help="jax.random seed: same seed, same samples (default: %(default)s)")
    m.add_argument("--out", default="montecarlo_out", help="output folder (default: %(default)s)")
    m.add_argument("--chunk", type=int, default=2048,
                   help="samples per compiled batch at most (the chunks are made equal: 10000 samples run as "
                   "5 x 2000); memory is bounded by it (default: %(default)s)")
    m.add_argument("--resume", action="store_true",
                   help="continue the study in --out: finished chunks are read back, not recomputed "
                   "(refused if the settings differ)")  # fmt: skip
    m.add_argument("--gains", action="append", metavar="gains.json",
                   help="gains file from jaxhydro tune ({'controller': 'pismc', 'poles': ..., ...}); "
                   "repeat for each controller")  # fmt: skip
    m.add_argument("--t-final", type=float, default=3.0, help="simulated time per sample, s (default: %(default)s)")
    m.add_argument("--dt", type=float, default=1e-3, help="control period, s (default: %(default)s)")
    m.add_argument("--envelope-every", type=int, default=10,
                   help="keep the tracking error every this many control periods, for the envelopes "
                   "(default: %(default)s)")  # fmt: skip
    m.add_argument("--gradient-for", default="pismc",
                   help="controllers to study by gradient (worst case, sensitivity), comma-separated, or 'none' "
                   "(default: %(default)s)")  # fmt: skip
    m.add_argument("--worst-case-starts", type=int, default=4,
                   help="gradient ascent starts: the worst this many of the worst samples and the box's vertices; "
                   "0 skips it (default: %(default)s)")
    m.add_argument("--worst-case-vertices", type=int, default=64,
                   help="vertices of the uncertainty box scored as candidate starts (all 2^d where that is no more, "
                   "else this many at random); 0: start from samples only (default: %(default)s)")
    m.add_argument("--worst-case-steps", type=int, default=20, help="ascent steps per start (default: %(default)s)")
    m.add_argument("--learning-rate", type=float, default=0.05,
                   help="adam step, as a fraction of each parameter's box (default: %(default)s)")
    m.add_argument("--sensitivity-batch", type=int, default=32,
                   help="samples the sensitivity gradient averages over; 0 skips it (default: %(default)s)")
    m.add_argument("--quiet", action="store_true", help="no progress bars")
    m.add_argument("--coordinator", metavar="HOST:PORT",
                   help="jax.distributed coordinator (e.g. 127.0.0.1:12345), with --num-processes and --process-id")
    m.add_argument("--num-processes", type=int, default=1, help="processes in the study (default: %(default)s)")
    m.add_argument("--process-id", type=int, default=0, help="this process's index (default: %(default)s)")
    m.set_defaults(func=_montecarlo)
    t = sub.add_parser(
        "tune",
        help="tune a controller's gains by gradient (optax) over sampled plants",
        description="Gradient-based gain tuning through the closed loop: adam on a robust cost (CVaR over a batch "
        "of sampled plants of tracking error, effort, saturation, pressure, TV(U) and the sampled-loop margin), "
        "with rejection of non-finite or jumping steps, checkpoints and resume; then a held-out Monte Carlo of "
        "the start and the tuned gains. Writes OUT/gains.json (what --gains reads), OUT/report.json, "
        "OUT/history.json, figures.",
    )
    t.add_argument("--controller", default="pismc", help="pismc or ijc (default: %(default)s)")
    t.add_argument("--steps", type=int, default=200, help="optimizer steps (default: %(default)s)")
    t.add_argument("--batch", type=int, default=64, help="sampled plants per step (default: %(default)s)")
    t.add_argument("--learning-rate", type=float, default=0.02,
                   help="adam step in log-gain units (default: %(default)s)")
    t.add_argument("--reduce", default="cvar", choices=["cvar", "mean"], help="batch reduction (default: %(default)s)")
    t.add_argument("--alpha", type=float, default=0.1, help="CVaR level: the worst fraction (default: %(default)s)")
    t.add_argument("--method", default="adam", choices=["adam", "lbfgs"],
                   help="adam (fresh plants each step unless --fixed-batch) or lbfgs (optax's L-BFGS direction on a "
                   "fixed batch, a backtracking line search on the cost: no step raises it) (default: %(default)s)")
    t.add_argument("--margin-cap", type=float, default=1.6,
                   help="PISMC: the sampled-loop margin m (docs/model.md 8) above which the cost is penalised; "
                   "chatter begins near 2.2, and a faster motion raises m, so a lower cap leaves headroom "
                   "(default: %(default)s)")
    t.add_argument("--pressure-cap", type=float, default=0.8,
                   help="peak |P_L| / Ps above which the cost is penalised, in (0, 1]: a sample beyond Ps fails, "
                   "and a lower cap keeps a pressure reserve for heavier loads and weaker supply than the "
                   "tuning box holds (default: %(default)s)")
    t.add_argument("--smoothing", type=float, default=0.0,
                   help="smooth CVaR's kinks over this fraction of its value (Rockafellar-Uryasev with a softplus "
                   "hinge; 0: the exact mean of the worst alpha; the reports always use the exact one) "
                   "(default: %(default)s)")
    t.add_argument("--tail", type=int, default=0, metavar="M",
                   help="with the CVaR reduction: take each step's gradient through the M costliest plants of the "
                   "batch only, weighted as the CVaR weighs them (a forward pass over the whole batch finds them; "
                   "exact when the others weigh nothing, as with the exact CVaR and M >= alpha x batch); the "
                   "reverse pass, the costly part, then runs over M plants instead of the batch; 0: the whole "
                   "batch (default: %(default)s)")
    t.add_argument("--chattering-gradient", default="margin", choices=["exact", "margin"],
                   help="PISMC: the gradient of a plant whose run chatters: its own (exact), or its margin term's "
                   "alone (margin: past the chattering boundary the loop is chaotic and its exact gradient is noise; "
                   "the margin term, smooth there, points out of the region; the cost's value is unchanged; IJC, "
                   "which has no switching and no margin term, always takes its own) "
                   "(default: %(default)s)")
    t.add_argument("--fixed-batch", action="store_true", help="one fixed batch instead of fresh plants each step")
    t.add_argument("--vertices", type=int, default=0,
                   help="add up to this many vertices of the uncertainty box to every batch, so the rare corners "
                   "where a plant fails are always seen (default: %(default)s)")
    t.add_argument("--max-step", type=float, default=0.5,
                   help="lbfgs: longest step in log-gain units (default: %(default)s)")
    t.add_argument("--tune-c3", action="store_true", help="also tune PISMC's surface weights c3")
    t.add_argument("--schedule", type=int, default=0, metavar="K",
                   help="schedule the gains over the motion: one set per knot at K >= 2 times evenly spaced on "
                   "[0, --t-final], the controller interpolating their designs in time (PISMC: 13 K parameters); "
                   "0: fixed gains (default: %(default)s)")
    t.add_argument("--pole-cap", type=float, default=800.0, metavar="RAD_S",
                   help="penalise poles faster than this (rad/s; the cost adds 100 x relu(|p| / cap - 1)^2 per "
                   "pole): a bandwidth limit the tuning box cannot motivate, as headroom for heavier payloads and "
                   "weaker hydraulics than it holds (without it, gains tuned on the box failed plants just beyond "
                   "it); inf: no cap, as in the tuning runs committed before the cap (default: %(default)s)")
    t.add_argument("--roughness", type=float, default=0.0,
                   help="with --schedule: add this weight x the sum of squared steps of the raw (log) gains from one "
                   "knot to the next to the cost, a prior for smooth schedules (default: %(default)s)")
    t.add_argument("--uncertainty", metavar="SPEC.json", help="as for montecarlo (default: the paper's)")
    t.add_argument("--gains", metavar="gains.json", help="start from these gains (default: the defaults)")
    t.add_argument("--holdout", type=int, default=512, help="held-out plants for the evaluation (default: %(default)s)")
    t.add_argument("--t-final", type=float, default=3.0, help="simulated time per sample, s (default: %(default)s)")
    t.add_argument("--seed", type=int, default=0, help="jax.random seed (default: %(default)s)")
    t.add_argument("--out", default="tune_out", help="output folder (default: %(default)s)")
    t.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pkl")
    t.add_argument("--baselines", default="",
                   help="also run derivative-free baselines on the same cost and budget: cma-es,nelder-mead "
                   "(needs the tune extra: cma, scipy)")  # fmt: skip
    t.add_argument("--quiet", action="store_true", help="no progress bars")
    t.set_defaults(func=_tune)
    b = sub.add_parser(
        "bench", add_help=False,  # --help goes to the suite, which lists its own options
        help="run the benchmark suite of a repository clone (python -m benchmarks); bench --help lists its options",
    )  # fmt: skip
    b.add_argument("rest", nargs=argparse.REMAINDER, help="arguments for the suite")
    b.set_defaults(func=_bench)
    return p


def host_devices(fast_compile: bool = False) -> None:
    """One XLA host device per CPU core (so batches shard over all cores), and with
    `fast_compile` XLA's faster-compiling CPU emitters (`jaxhydro._xla`), unless the
    user set XLA_FLAGS. Must run before JAX starts its CPU backend."""
    from ._xla import set_default_flags

    set_default_flags(fast_compile=fast_compile)


def compilation_cache() -> None:
    """Keep compiled programs on disk ($JAXHYDRO_CACHE/xla, default ~/.cache/jaxhydro/xla), so a
    second run of the same study skips XLA's compilation (seconds to a minute per rollout
    configuration), unless the user configured JAX's cache (JAX_COMPILATION_CACHE_DIR) or
    set JAXHYDRO_XLA_CACHE=0."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ or os.environ.get("JAXHYDRO_XLA_CACHE", "1") == "0":
        return
    import jax

    from .kernels.symbolic import cache_dir

    jax.config.update("jax_compilation_cache_dir", str(cache_dir().parent / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    host_devices(fast_compile=argv[:1] == ["reproduce"])  # compile-bound: a few runs, ~40 programs
    compilation_cache()
    if argv[:1] == ["bench"]:
        return _bench_argv(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
