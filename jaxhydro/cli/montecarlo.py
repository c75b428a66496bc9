"""`jaxhydro montecarlo`: the robustness study (`jaxhydro.studies.robustness.run`)."""

from __future__ import annotations

import sys

from . import options, robot
from .options import nonnegative_int, positive, positive_int

UNCERTAINTY_HELP = (
    "JSON file (or inline JSON) name -> distribution, e.g. "
    '{"payload": {"dist": "uniform", "low": 0, "high": 10}, "Kt": {"dist": "normal", "mean": 1, '
    '"std": 0.05, "relative": true, "per_joint": true}}; dists: uniform (low, high), normal (mean, '
    "std), lognormal (median, sigma). Default: payload uniform 0-10 kg; beta_e, Kt, Vt, Bm, Ps one "
    "relative factor per sample, uniform 0.9-1.1"
)


MARKER = "config.json"  # what a started study leaves in its folder


def add_parser(sub) -> None:
    m = sub.add_parser(
        "montecarlo",
        help="robustness study: an arm (the default, or --robot) under sampled payload and hydraulic parameters",
        description="Monte Carlo over plant parameters: every controller designed once on the nominal arm (the "
        "default 3-DOF arm, or your own with --robot), "
        "every sample runs the paper's closed loop (chunked, sharded over all local devices, results written per "
        "chunk). Then the worst case by gradient and the sensitivity ranking. Writes OUT/summary.json, "
        "OUT/samples.csv (one row per sample), OUT/chunks/*.npz, OUT/envelope.npz and figures. On a real loop "
        "(--loop and its flags) every sample runs through it, and OUT/loop.json records it.",
    )
    m.add_argument("--samples", type=positive_int, default=1000, help="number of sampled plants (default: %(default)s)")
    options.add_uncertainty(m, UNCERTAINTY_HELP)
    m.add_argument("--controllers", type=options.controllers, default="pismc,ijc",
                   help="comma-separated: pismc, ijc (default: %(default)s)")  # fmt: skip
    options.add_seed(m)
    options.add_out(m, "montecarlo_out", "the study (summary.json, samples.csv, chunks/, figures)")
    m.add_argument("--chunk", type=positive_int, default=2048,
                   help="samples per compiled batch at most (the chunks are made equal: 10000 samples run as "
                   "5 x 2000); memory is bounded by it (default: %(default)s)")  # fmt: skip
    m.add_argument("--resume", action="store_true",
                   help="continue the study in --out: finished chunks are read back, not recomputed "
                   "(refused if the settings differ)")  # fmt: skip
    options.add_gains(m, "gains file from jaxhydro tune ({'controller': 'pismc', 'poles': ..., ...}); "
                      "repeat for each controller", repeat=True)  # fmt: skip
    options.add_t_final(m)
    options.add_dt(m)
    m.add_argument("--envelope-every", type=positive_int, default=10,
                   help="keep the tracking error every this many control periods, for the envelopes "
                   "(default: %(default)s)")  # fmt: skip
    m.add_argument("--gradient-for", type=options.controllers, default="pismc",
                   help="controllers to study by gradient (worst case, sensitivity), comma-separated, or 'none' "
                   "(default: %(default)s)")  # fmt: skip
    m.add_argument("--worst-case-starts", type=nonnegative_int, default=4,
                   help="gradient ascent starts: the worst this many of the worst samples and the box's vertices; "
                   "0 skips it (default: %(default)s)")  # fmt: skip
    m.add_argument("--worst-case-vertices", type=nonnegative_int, default=64,
                   help="vertices of the uncertainty box scored as candidate starts (all 2^d where that is no more, "
                   "else this many at random); 0: start from samples only (default: %(default)s)")  # fmt: skip
    m.add_argument("--worst-case-steps", type=positive_int, default=20,
                   help="ascent steps per start (default: %(default)s)")  # fmt: skip
    m.add_argument("--learning-rate", type=positive, default=0.05,
                   help="adam step, as a fraction of each parameter's box (default: %(default)s)")  # fmt: skip
    m.add_argument("--sensitivity-batch", type=nonnegative_int, default=32,
                   help="samples the sensitivity gradient averages over; 0 skips it (default: %(default)s)")  # fmt: skip
    robot.add_robot(m)
    options.add_loop(m)
    options.add_quiet(m)
    m.add_argument("--coordinator", metavar="HOST:PORT",
                   help="jax.distributed coordinator (e.g. 127.0.0.1:12345), with --num-processes and --process-id")
    m.add_argument("--num-processes", type=positive_int, default=1,
                   help="processes in the study (default: %(default)s)")  # fmt: skip
    m.add_argument("--process-id", type=nonnegative_int, default=0,
                   help="this process's index, below --num-processes (default: %(default)s)")  # fmt: skip
    m.set_defaults(func=run)


def _distributed(args) -> str | None:
    """Start jax.distributed for a study over several processes (before JAX starts its
    backend); the reason it cannot, or None."""
    if args.num_processes == 1:
        return None
    if not args.coordinator:
        return "--num-processes > 1 needs --coordinator HOST:PORT"
    if args.process_id >= args.num_processes:
        return f"--process-id must be below --num-processes ({args.num_processes}), got {args.process_id}"
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    return None


def run(args) -> int:
    problem = _distributed(args)
    if problem:
        print(f"jaxhydro montecarlo: {problem}", file=sys.stderr)
        return 2
    import jax

    from ..studies import gains as gains_lib
    from ..studies import robustness
    from ..studies.uncertainty import Uncertainty

    try:
        given = options.by_controller(args.gains)
        unused = set(given) - set(args.controllers)
        if unused:
            raise ValueError(f"--gains given for {sorted(unused)}, which --controllers does not run")
        if not args.controllers:
            raise ValueError("--controllers must name at least one controller")
        plant, reference = robot.setup(args, payload=robot.heaviest_payload(args.uncertainty))
        loop = options.loop_from(args, plant)
        diff = options.loop_resume_problem(args.out, loop, MARKER) if args.resume else None
        if diff:
            raise ValueError(f"cannot resume into {args.out!r}: it was made with {diff}; nothing there was changed")
        # designed on the nominal model; every sample runs through the loop
        controllers = {c: gains_lib.design(c, plant, reference, given.get(c)) for c in args.controllers}
        undo = options.record_loop(args.out, loop, MARKER) if jax.process_index() == 0 else None
        try:
            summary = robustness.run(
                loop.apply(plant), controllers, reference, args.uncertainty or Uncertainty.paper_default(),
                args.samples, out=args.out, seed=args.seed, chunk=args.chunk, resume=args.resume,
                t_final=args.t_final, dt=args.dt, envelope_every=args.envelope_every, gradient_for=args.gradient_for,
                starts=args.worst_case_starts, steps=args.worst_case_steps, vertices=args.worst_case_vertices,
                learning_rate=args.learning_rate, sensitivity_batch=args.sensitivity_batch, progress=not args.quiet,
                **loop.options,
            )  # fmt: skip
        except (ValueError, TypeError):
            if undo:
                undo()
            raise
    except (ValueError, TypeError) as exc:
        print(f"jaxhydro montecarlo: {exc}", file=sys.stderr)
        return 2
    if jax.process_index() == 0:
        options.add_loop_entry(f"{args.out}/summary.json", loop)
        print(robustness.table(summary))
        print(f"written to {args.out}/ (summary.json, samples.csv, chunks/, figures"
              + (", loop.json)" if not loop.ideal else ")"))
    return 0
