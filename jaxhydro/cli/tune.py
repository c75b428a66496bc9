"""`jaxhydro tune`: gradient-based gain tuning (`jaxhydro.studies.tuning.run`)."""

from __future__ import annotations

import sys

from . import options, robot
from .options import (
    fraction,
    fraction_below_one,
    knots,
    nonnegative,
    nonnegative_int,
    positive,
    positive_int,
)

DESCRIPTION = (
    "Gradient-based gain tuning through the closed loop: adam on a robust cost (CVaR over a batch of sampled "
    "plants of tracking error, effort, saturation, pressure, TV(U) and the sampled-loop margin), with rejection "
    "of non-finite or jumping steps, checkpoints and resume; then a held-out Monte Carlo of the start and the "
    "tuned gains. Writes OUT/gains.json (what --gains reads), OUT/report.json, OUT/history.json, figures. On a real "
    "loop (--loop and its flags) the training, the held-out evaluation and the baselines all run through it, and "
    "OUT/loop.json records it."
)
MARKER = "checkpoint.json"  # what a started tuning leaves in its folder


def _add_cost(t) -> None:
    """The options that build `tuning.Cost` (their defaults are the cost's defaults)."""
    t.add_argument("--reduce", default="cvar", choices=["cvar", "mean"], help="batch reduction (default: %(default)s)")
    t.add_argument("--alpha", type=fraction, default=0.1,
                   help="CVaR level: the worst fraction, in (0, 1] (default: %(default)s)")  # fmt: skip
    t.add_argument("--margin-cap", type=positive, default=1.6,
                   help="PISMC: the sampled-loop margin m (docs/model.md 8) above which the cost is penalised; "
                   "chatter begins near 2.2, and a faster motion raises m, so a lower cap leaves headroom "
                   "(default: %(default)s)")  # fmt: skip
    t.add_argument("--pressure-cap", type=fraction, default=0.8,
                   help="peak |P_L| / Ps above which the cost is penalised, in (0, 1]: a sample beyond Ps fails, "
                   "and a lower cap keeps a pressure reserve for heavier loads and weaker supply than the "
                   "tuning box holds (default: %(default)s)")  # fmt: skip
    t.add_argument("--pressure-weight", type=options.number(lo=0.0, name="weight"), default=100.0,
                   help="the weight of the pressure term sum_j relu(peak |P_L| / Ps - cap)^2, >= 0 "
                   "(default: %(default)s)")  # fmt: skip
    t.add_argument("--pressure-limit", type=options.number(lo=1.0, allow_inf=True, name="limit"), default=1.0,
                   help="the training runs stop where |P_L| > this x Ps, >= 1; inf: never, the pressure term "
                   "steers the gains instead (a stopped run's flat failure cost has no gradient); the held-out "
                   "evaluation always stops at Ps (default: %(default)s)")  # fmt: skip
    t.add_argument("--smoothing", type=fraction_below_one, default=0.0,
                   help="smooth CVaR's kinks over this fraction of its value, in [0, 1) (Rockafellar-Uryasev with "
                   "a softplus hinge; 0: the exact mean of the worst alpha; the reports always use the exact one) "
                   "(default: %(default)s)")  # fmt: skip
    t.add_argument("--chattering-gradient", default="margin", choices=["exact", "margin"],
                   help="PISMC: the gradient of a plant whose run chatters: its own (exact), or its margin term's "
                   "alone (margin: past the chattering boundary the loop is chaotic and its exact gradient is noise; "
                   "the margin term, smooth there, points out of the region; the cost's value is unchanged; IJC, "
                   "which has no switching and no margin term, always takes its own) (default: %(default)s)")  # fmt: skip
    t.add_argument("--pole-cap", type=options.positive_or_inf, default=800.0, metavar="RAD_S",
                   help="penalise poles faster than this (rad/s; the cost adds 100 x relu(|p| / cap - 1)^2 per "
                   "pole): a bandwidth limit the tuning box cannot motivate, as headroom for heavier payloads and "
                   "weaker hydraulics than it holds (gains tuned without it can fail plants just beyond the box); "
                   "inf: no cap (default: %(default)s)")  # fmt: skip
    t.add_argument("--roughness", type=nonnegative, default=0.0,
                   help="with --schedule: add this weight x the sum of squared steps of the raw (log) gains from one "
                   "knot to the next to the cost, a prior for smooth schedules (default: %(default)s)")  # fmt: skip


def add_parser(sub) -> None:
    t = sub.add_parser("tune", help="tune a controller's gains by gradient (optax) over sampled plants",
                       description=DESCRIPTION)  # fmt: skip
    t.add_argument("--controller", type=options.controller, default="pismc", help="pismc or ijc (default: %(default)s)")
    t.add_argument("--steps", type=positive_int, default=200, help="optimizer steps (default: %(default)s)")
    t.add_argument("--batch", type=positive_int, default=64, help="sampled plants per step (default: %(default)s)")
    t.add_argument("--learning-rate", type=positive, default=0.02,
                   help="adam step in log-gain units (default: %(default)s)")  # fmt: skip
    t.add_argument("--method", default="adam", choices=["adam", "lbfgs"],
                   help="adam (fresh plants each step unless --fixed-batch) or lbfgs (optax's L-BFGS direction on a "
                   "fixed batch, a backtracking line search on the cost: no step raises it) (default: %(default)s)")
    _add_cost(t)
    t.add_argument("--tail", type=nonnegative_int, default=0, metavar="M",
                   help="with the CVaR reduction: take each step's gradient through the M costliest plants of the "
                   "batch only, weighted as the CVaR weighs them (a forward pass over the whole batch finds them; "
                   "exact when the others weigh nothing, as with the exact CVaR and M >= alpha x batch); the "
                   "reverse pass, the costly part, then runs over M plants instead of the batch; 0: the whole "
                   "batch (default: %(default)s)")  # fmt: skip
    t.add_argument("--fixed-batch", action="store_true", help="one fixed batch instead of fresh plants each step")
    t.add_argument("--max-start-failures", type=options.share, default=0.25, metavar="SHARE",
                   help="stop before the first step, naming the failing plants and why, if the start gains fail "
                   "more than this share of the training batch, in [0, 1] (a failed plant has a flat cost and "
                   "no gradient) (default: %(default)s)")  # fmt: skip
    t.add_argument("--vertices", type=nonnegative_int, default=0,
                   help="add up to this many vertices of the uncertainty box to every batch, so the rare corners "
                   "where a plant fails are always seen (default: %(default)s)")  # fmt: skip
    t.add_argument("--max-step", type=positive, default=0.5,
                   help="lbfgs: longest step in log-gain units (default: %(default)s)")  # fmt: skip
    t.add_argument("--tune-c3", action="store_true", help="also tune PISMC's surface weights c3")
    t.add_argument("--schedule", type=knots, default=0, metavar="K",
                   help="schedule the gains over the motion: one set per knot at K >= 2 times evenly spaced on "
                   "[0, --t-final], the controller interpolating their designs in time (PISMC: 13 K parameters); "
                   "0: fixed gains (default: %(default)s)")  # fmt: skip
    options.add_uncertainty(t, "as for montecarlo (default: the paper's)")
    options.add_gains(t, "start from these gains (default: the defaults)")
    t.add_argument("--holdout", type=positive_int, default=512,
                   help="held-out plants for the evaluation (default: %(default)s)")  # fmt: skip
    options.add_t_final(t)
    options.add_seed(t, "jax.random seed")
    options.add_out(t, "tune_out", "gains.json, report.json, history.json and the figures")
    t.add_argument("--resume", action="store_true",
                   help="continue the tuning in --out from its checkpoint (refused if the settings differ)")  # fmt: skip
    t.add_argument("--baselines", type=options.baselines, default=[],
                   help="also run derivative-free baselines on the same cost and budget: cma-es,nelder-mead "
                   "(needs the tune extra: cma, scipy)")  # fmt: skip
    robot.add_robot(t)
    options.add_loop(t)
    options.add_quiet(t)
    t.set_defaults(func=run)


def _check(args) -> None:
    """What no single option's type can check: options that must agree."""
    if args.gains and args.gains["controller"] != args.controller:
        raise ValueError(f"--gains is for {args.gains['controller']!r}, not --controller {args.controller!r}")
    if args.tail and args.reduce != "cvar":
        raise ValueError("--tail needs --reduce cvar (the mean weighs every plant)")


def _mrad(value) -> str:
    """A statistic in mrad; "n/a" where no sample finished (the statistics are None)."""
    return "n/a" if value is None else f"{1e3 * value:.3f} mrad"


def _print_report(report: dict, out) -> None:
    h = report["held_out"]
    for k in [k for k in h if isinstance(h[k], dict) and "cost" in h[k]]:
        mx, rms = h[k]["worst_joint_max_error_rad"], h[k]["worst_joint_rms_error_rad"]
        print(f"{k:>11}: held-out cost {h[k]['cost']:.4g}, worst-joint max error median {_mrad(mx['q50'])}, "
              f"RMS median {_mrad(rms['q50'])} q99 {_mrad(rms['q99'])}, chattering {h[k]['n_chattering']}, "
              f"failed {h[k]['n_failed']}")  # fmt: skip
    for cond, blk in report["unseen"].items():
        print(f"{cond:>11}: " + ", ".join(f"{k} cost {v['cost']:.4g} (failed {v['n_failed']}, chattering "
                                          f"{v['n_chattering']})" for k, v in blk.items() if k != "description"))
    print(f"eval-batch cost {report['eval_cost']['start']:.4g} -> {report['eval_cost']['tuned']:.4g}; "
          f"written to {out}/ (gains.json, report.json, history.json, figures)")


def run(args) -> int:
    from ..studies import tuning
    from ..studies.uncertainty import Uncertainty

    try:
        _check(args)
        plant, reference = robot.setup(args, payload=robot.heaviest_payload(args.uncertainty))
        loop = options.loop_from(args, plant)
        diff = options.loop_resume_problem(args.out, loop, MARKER) if args.resume else None
        if diff:
            raise ValueError(f"--resume: {args.out!r} was made with {diff} (start a new --out or drop --resume)")
        plant = loop.apply(plant)
        cost = tuning.Cost(reduce=args.reduce, alpha=args.alpha, smoothing=args.smoothing, margin_cap=args.margin_cap,
                           pressure_cap=args.pressure_cap, roughness=args.roughness, pole_cap=args.pole_cap,
                           chattering_gradient=args.chattering_gradient, pressure=args.pressure_weight)  # fmt: skip
        undo = options.record_loop(args.out, loop, MARKER)
        try:
            report = tuning.run(plant, args.controller, reference, args.uncertainty or Uncertainty.paper_default(),
                                args.out, steps=args.steps, batch=args.batch, holdout=args.holdout, seed=args.seed,
                                learning_rate=args.learning_rate, t_final=args.t_final, init=args.gains,
                                resume=args.resume, progress=not args.quiet, cost=cost,
                                fresh_samples=not args.fixed_batch, tune_c3=args.tune_c3, method=args.method,
                                vertices=args.vertices, max_step=args.max_step, schedule=args.schedule, tail=args.tail,
                                max_start_failures=args.max_start_failures, pressure_limit=args.pressure_limit,
                                baseline_methods=args.baselines, **loop.options)  # fmt: skip
        except (ValueError, TypeError):
            if undo:
                undo()
            raise
    except (ValueError, TypeError) as exc:
        print(f"jaxhydro tune: {exc}", file=sys.stderr)
        return 2
    options.add_loop_entry(f"{args.out}/report.json", loop)
    _print_report(report, args.out)
    return 0
