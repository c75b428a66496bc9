"""`jaxhydro reproduce`: the paper's experiment (`jaxhydro.reproduce.run`)."""

from __future__ import annotations

import sys

from . import options, robot


def add_parser(sub) -> None:
    r = sub.add_parser(
        "reproduce", help="run the paper's experiment (on the default arm, or your own); write figures and metrics",
        description="Run the paper's experiment on the default arm (PISMC and IJC, 0 and 10 kg, the gamma bounds, "
        "chattering) and write figures, metrics.json and report.json. The study compiles many small programs, so "
        "unless XLA_FLAGS is set, XLA starts with the flags that compile fastest. With the real loop's options every "
        "run goes through that loop, and the check against the continuous-time loop is skipped where the loop rules "
        "it out (report.json's \"loop\").",
    )  # fmt: skip
    options.add_out(r, "reproduce_out", "the figures, metrics.json and report.json")
    r.add_argument("--strict", action="store_true", help="exit 1 if any of the study's bars fails")
    options.add_gains(r, "gains file from jaxhydro tune, for PISMC or IJC; repeat for both (default: the gains of "
                      "docs/model.md)", repeat=True)  # fmt: skip
    robot.add_robot(r)
    options.add_loop(r)
    r.set_defaults(func=run)


def run(args) -> int:
    from .. import reproduce
    from ..reproduce import PAYLOADS

    given = options.by_controller(args.gains)
    try:
        reproduce.check_gains(given)
        plant, reference = robot.setup(args, payload=max(PAYLOADS))
        loop = options.loop_from(args, plant)
    except ValueError as exc:
        print(f"jaxhydro reproduce: {exc}", file=sys.stderr)
        return 2
    setup = dict(plant=plant, reference=reference) if robot.chosen(args) else {}
    report = reproduce.run(args.out, gains=given, loop=loop, **setup)
    return 0 if all(report["checks"].values()) or not args.strict else 1
