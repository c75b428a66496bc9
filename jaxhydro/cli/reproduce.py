"""`jaxhydro reproduce`: the paper's experiment (`jaxhydro.reproduce.run`)."""

from __future__ import annotations

import sys

from . import options


def add_parser(sub) -> None:
    r = sub.add_parser(
        "reproduce", help="run the paper's experiment on the default arm; write figures and metrics",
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
    options.add_loop(r)
    r.set_defaults(func=run)


def run(args) -> int:
    from .. import reproduce

    given = options.by_controller(args.gains)
    try:
        reproduce.check_gains(given)
        loop = options.loop_from(args)
    except ValueError as exc:
        print(f"jaxhydro reproduce: {exc}", file=sys.stderr)
        return 2
    report = reproduce.run(args.out, gains=given, loop=loop)
    return 0 if all(report["checks"].values()) or not args.strict else 1
