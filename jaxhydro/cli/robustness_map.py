"""`jaxhydro robustness-map`: the tracking error over a grid of valve bandwidth, delay and
payload (`jaxhydro.studies.robustness_map`)."""

from __future__ import annotations

import argparse
import pathlib
import sys

from . import options

DEFAULT_BANDWIDTHS = "20,40,60,80,120,200,400"
DEFAULT_DELAYS = "0,1,2,3"
DEFAULT_PAYLOADS = "0,5,10"


def number_list(item, what: str, name: str):
    """A type function for a comma-separated list of distinct values, each read by `item`.

    Arguments:
        item: a type function for one value (`options.number(...)`), raising
            `argparse.ArgumentTypeError` for a bad one.
        what: the values and their range, plural ("numbers > 0 (Hz)"), for the message.
        name: the function's name (argparse shows it for values it cannot convert).

    Returns:
        A function from the option's text to a list of values.
    """

    def parse(text: str) -> list:
        rule = f"must be a comma-separated list of {what}"
        parts = [p.strip() for p in text.split(",")]
        if not text.strip() or not all(parts):
            raise argparse.ArgumentTypeError(f"{rule}, got {text!r}")
        values = []
        for part in parts:
            try:
                values.append(item(part))
            except argparse.ArgumentTypeError:
                raise argparse.ArgumentTypeError(f"{rule}, got {part!r} in {text!r}") from None
        if len(set(values)) != len(values):
            raise argparse.ArgumentTypeError(f"{rule}, each once, got {text!r}")
        return values

    parse.__name__ = name
    return parse


bandwidths = number_list(options.number(float, lo=0, lo_open=True), "finite numbers > 0 (Hz)", "bandwidths")
delays = number_list(options.number(int, lo=0), "integers >= 0 (control periods)", "delays")
payloads = number_list(options.number(float, lo=0), "finite numbers >= 0 (kg)", "payloads")


def add_parser(sub) -> None:
    """Add the verb to the `jaxhydro` command's subparsers.

    Arguments:
        sub: the object `ArgumentParser.add_subparsers` returned.
    """
    m = sub.add_parser(
        "robustness-map",
        help="tracking error over a grid of valve bandwidth, control delay and payload",
        description="Every controller (PISMC with the paper's gains, PISMC with tuned gains where --gains gives "
        "them, IJC) designed once on the nominal default arm, then run on the paper's motion with a first- or "
        "second-order valve of each bandwidth, each control delay and each payload; one compiled batch per "
        "controller and delay. Writes OUT/map.json, OUT/map.csv (one row per controller, delay, bandwidth and "
        "payload) and OUT/fig_map.png (heatmaps of the worst payload's error), and prints the table.",
    )  # fmt: skip
    options.add_out(m, "robustness_map_out", "the map (map.json, map.csv, fig_map.png)")
    m.add_argument("--bandwidths", type=bandwidths, default=DEFAULT_BANDWIDTHS, metavar="HZ,...",
                   help="valve bandwidths, Hz, comma-separated, each > 0 (default: %(default)s)")  # fmt: skip
    m.add_argument("--delays", type=delays, default=DEFAULT_DELAYS, metavar="N,...",
                   help="control delays, whole control periods, comma-separated, each >= 0 (default: %(default)s)")  # fmt: skip
    m.add_argument("--payloads", type=payloads, default=DEFAULT_PAYLOADS, metavar="KG,...",
                   help="payloads at the tool, kg, comma-separated, each >= 0 (default: %(default)s)")  # fmt: skip
    m.add_argument("--valve", choices=("first-order", "second-order"), default="second-order",
                   help="the valve model every cell runs (default: %(default)s)")  # fmt: skip
    m.add_argument("--zeta-v", type=options.nonnegative, default=0.7,
                   help="the second-order valve's damping ratio, >= 0 (default: %(default)s)")  # fmt: skip
    options.add_gains(m, "gains file from jaxhydro tune: adds that controller with tuned gains to the map "
                      "('pismc (tuned)'); repeat for each controller", repeat=True)  # fmt: skip
    options.add_t_final(m)
    options.add_dt(m)
    options.add_quiet(m)
    m.set_defaults(func=run)


def designed_controllers(gains) -> tuple[dict, object]:
    """The map's controllers on the paper's setup: "pismc (paper gains)", "pismc (tuned)"
    where PISMC gains are given, "ijc", and "ijc (tuned)" where IJC gains are given.

    Arguments:
        gains: the repeated --gains (their contents), or None.

    Returns:
        (name -> designed controller, the reference motion).
    """
    from ..studies import gains as gains_lib

    plant, reference = options.paper_setup()
    given = options.by_controller(gains)
    controllers = {"pismc (paper gains)": gains_lib.design("pismc", plant, reference)}
    if "pismc" in given:
        controllers["pismc (tuned)"] = gains_lib.design("pismc", plant, reference, given["pismc"])
    controllers["ijc"] = gains_lib.design("ijc", plant, reference)
    if "ijc" in given:
        controllers["ijc (tuned)"] = gains_lib.design("ijc", plant, reference, given["ijc"])
    return controllers, reference


def run(args) -> int:
    """Run the verb on parsed arguments: the map, its files, the table.

    Arguments:
        args: what the parser `add_parser` added returned.

    Returns:
        The exit status: 0, or 2 for a setting refused (one line on stderr, before anything
        compiles).
    """
    from ..studies import robustness_map as rm

    problem = options.out_problem(args)
    try:
        if problem:
            raise ValueError(problem)
        rm.check_grid(args.bandwidths, args.delays, args.payloads)
        controllers, reference = designed_controllers(args.gains)
        result = rm.robustness_map(
            controllers, reference, bandwidths_hz=args.bandwidths, delays=args.delays, payloads=args.payloads,
            zeta_v=args.zeta_v, valve=args.valve, t_final=args.t_final, dt=args.dt, progress=not args.quiet,
        )  # fmt: skip
    except (ValueError, TypeError) as exc:
        print(f"jaxhydro robustness-map: {exc}", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result.to_json(out / "map.json")
    result.to_csv(out / "map.csv")
    result.plot(out / "fig_map.png")
    print(result.table())
    print(f"written to {out}/ (map.json, map.csv, fig_map.png)")
    return 0
