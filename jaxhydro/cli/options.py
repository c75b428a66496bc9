"""The options several verbs share, each defined and checked in one place.

An `add_*` function adds one option to a verb's parser. Every number goes through a type
function (`positive_int`, `fraction`, `seconds`, ...) that raises
`argparse.ArgumentTypeError` naming the allowed range, so a bad value is refused by
argparse, before any study is set up. `--out` is checked once the command line is parsed
(`out_problem`), before any work starts.
"""

from __future__ import annotations

import argparse
import math


class Parser(argparse.ArgumentParser):
    """argparse's parser with its errors on one line, the option named, and where the help is."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# --- type functions: text -> value, or ArgumentTypeError with the allowed range -------
def _bounds(lo, hi, lo_open, hi_open) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    return f"{'<' if hi_open else '<='} {hi:g}"


def number(kind=float, *, lo=None, hi=None, lo_open=False, hi_open=False, allow_inf=False, unit="", name=None):
    """A type function for numbers of `kind` (int or float) within the given bounds.

    Arguments:
        kind: `int` or `float`.
        lo: the lower bound (None: unbounded).
        hi: the upper bound (None: unbounded).
        lo_open: exclude the lower bound itself.
        hi_open: exclude the upper bound itself.
        allow_inf: accept "inf" (a float option where infinity means "no limit").
        unit: appended to the range in the error message.
        name: the function's name (argparse shows it for values it cannot convert).

    Returns:
        A function from the option's text to its value.
    """
    what = "an integer" if kind is int else ("a number" if allow_inf else "a finite number")
    what = f"{what} {_bounds(lo, hi, lo_open, hi_open)}{' ' + unit if unit else ''}"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        ok = not math.isnan(value) and (allow_inf or math.isfinite(value))
        ok = ok and (lo is None or (value > lo if lo_open else value >= lo))
        ok = ok and (hi is None or (value < hi if hi_open else value <= hi))
        if not ok:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return value

    parse.__name__ = name or f"{kind.__name__} {what}"
    return parse


positive_int = number(int, lo=1, name="positive_int")
nonnegative_int = number(int, lo=0, name="nonnegative_int")
positive = number(float, lo=0, lo_open=True, name="positive")
positive_or_inf = number(float, lo=0, lo_open=True, allow_inf=True, name="positive_or_inf")
nonnegative = number(float, lo=0, name="nonnegative")
fraction = number(float, lo=0, hi=1, lo_open=True, name="fraction")  # (0, 1]
fraction_below_one = number(float, lo=0, hi=1, hi_open=True, name="fraction_below_one")  # [0, 1)
share = number(float, lo=0, hi=1, name="share")  # [0, 1]
seconds = number(float, lo=0, lo_open=True, unit="s", name="seconds")
rad_per_s = number(float, lo=0, lo_open=True, unit="rad/s", name="rad_per_s")


BASELINES = {"cma-es": "cma", "nelder-mead": "scipy"}  # `tuning.BASELINES`, and the module each needs


def baselines(text: str) -> list[str]:
    """A comma-separated list of derivative-free baselines, each known and installed."""
    import importlib.util

    names = [n.strip() for n in text.split(",") if n.strip()]
    for name in names:
        if name not in BASELINES:
            raise argparse.ArgumentTypeError(f"unknown baseline {name!r}; choose from {', '.join(BASELINES)}")
        if importlib.util.find_spec(BASELINES[name]) is None:
            raise argparse.ArgumentTypeError(f"{name} needs {BASELINES[name]}: pip install 'jaxhydro[tune]'")
    return names


def knots(text: str) -> int:
    """A gain schedule's knot count: 0 (fixed gains) or at least 2."""
    k = nonnegative_int(text)
    if k == 1:
        raise argparse.ArgumentTypeError("must be 0 (fixed gains) or a number of knots >= 2, got 1")
    return k


def controller(text: str) -> str:
    """One controller name (pismc, ijc)."""
    from ..studies.gains import CONTROLLERS

    name = text.strip()
    if name not in CONTROLLERS:
        raise argparse.ArgumentTypeError(f"unknown controller {name!r}; choose from {sorted(CONTROLLERS)}")
    return name


def controllers(text: str) -> list[str]:
    """Comma-separated controller names; 'none' (or nothing) for none."""
    if text.strip() in ("", "none"):
        return []
    return [controller(c) for c in text.split(",") if c.strip()]


def gains_file(text: str) -> dict:
    """A gains file (`jaxhydro tune`'s gains.json), read and checked: its contents."""
    from ..studies import gains

    try:
        return gains.load(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def uncertainty_spec(text: str):
    """An uncertainty spec: a JSON file or inline JSON, as a `jaxhydro.Uncertainty`."""
    from ..studies.uncertainty import Uncertainty

    try:
        return Uncertainty.from_json(text)
    except (ValueError, TypeError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _json_object(text: str, what: str) -> dict:
    """A JSON object from a file, or inline where the text starts with "{"."""
    import json

    from ..loop import read_json

    try:
        d = json.loads(text) if text.lstrip().startswith("{") else read_json(text, what)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"{what}: not valid JSON ({str(exc).splitlines()[0]})") from None
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if not isinstance(d, dict):
        raise argparse.ArgumentTypeError(f"{what} {text} must hold a JSON object, got {type(d).__name__}")
    return d


def loop_file(text: str) -> tuple[str, dict]:
    """A loop file (or inline JSON): (what the messages call it, its object), checked by
    `loop_from` once the flags that override it are known."""
    source = "--loop (inline)" if text.lstrip().startswith("{") else f"loop file {text}"
    return source, _json_object(text, "loop file")


def sensors_file(text: str) -> dict:
    """A sensors table (a JSON file or inline JSON), checked: its JSON form."""
    from ..loop import Loop

    d = _json_object(text, "sensors file")
    source = "--sensors (inline)" if text.lstrip().startswith("{") else f"sensors file {text}"
    try:
        Loop.from_dict({"sensors": d}, source=source)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return d


# --- the shared options -----------------------------------------------------------------
def add_out(p, default: str, what: str) -> None:
    p.add_argument("--out", default=default,
                   help=f"output folder for {what}; checked before any work starts (default: %(default)s)")  # fmt: skip


def add_gains(p, help: str, repeat: bool = False) -> None:
    p.add_argument("--gains", type=gains_file, action="append" if repeat else "store", metavar="gains.json",
                   help=help)  # fmt: skip


def add_uncertainty(p, help: str) -> None:
    p.add_argument("--uncertainty", type=uncertainty_spec, metavar="SPEC.json", help=help)


def add_seed(p, help: str = "jax.random seed: same seed, same samples") -> None:
    p.add_argument("--seed", type=nonnegative_int, default=0, help=f"{help} (default: %(default)s)")


def add_t_final(p) -> None:
    p.add_argument("--t-final", type=seconds, default=3.0, help="simulated time per sample, s (default: %(default)s)")


def add_dt(p) -> None:
    p.add_argument("--dt", type=seconds, default=1e-3, help="control period, s (default: %(default)s)")


def add_loop(p) -> None:
    """The real loop's options: a loop file and the flags that override its entries."""
    from ..loop import ESTIMATORS
    from ..valve import VALVES

    g = p.add_argument_group("the real loop", "the loop a real rig runs (docs/guides/real-loop.md); each flag "
                             "overrides its entry of --loop; left out: the paper's ideal part")  # fmt: skip
    g.add_argument("--loop", type=loop_file, metavar="FILE",
                   help='loop file (JSON, or inline JSON): {"valve": {"model": "second-order", "omega_v": 502, '
                   '"zeta_v": 0.7}, "delay": 1, "friction": {...}, "sensors": {...}, "estimator": {"model": '
                   '"filtered-difference", "cutoff": 400}}; every entry optional')  # fmt: skip
    g.add_argument("--valve", choices=list(VALVES), help="valve model: ideal (the paper's static valve), "
                   "first-order or second-order (with --omega-v, or the loop file's omega_v)")  # fmt: skip
    g.add_argument("--omega-v", type=rad_per_s, metavar="RAD_S",
                   help="the valve's bandwidth (first-order) or natural frequency (second-order), rad/s (> 0)")
    g.add_argument("--zeta-v", type=nonnegative, metavar="Z",
                   help="the second-order valve's damping ratio (>= 0; default 0.7)")  # fmt: skip
    g.add_argument("--delay", type=nonnegative_int, metavar="N",
                   help="control periods between a measurement and its command (>= 0; default 0)")
    g.add_argument("--sensors", type=sensors_file, metavar="FILE",
                   help='sensors table (JSON, or inline JSON): {"angle_resolution": rad, "angle_noise": rad, '
                   '"pressure_noise": Pa}, each >= 0, a number or one per joint')  # fmt: skip
    g.add_argument("--estimator", choices=list(ESTIMATORS),
                   help="what the controller sees of the sensors: exact (the true state), filtered-difference "
                   "or levant (each with its parameters in --loop: cutoff Hz, lipschitz rad/s^3)"
                   + (", pressure (the pressure observer on the nominal model)" if "pressure" in ESTIMATORS else ""))


def loop_from(args, plant=None):
    """The `jaxhydro.loop.Loop` the parsed loop options give: the loop file's entries, each
    flag overriding its own.

    Arguments:
        args: the parsed command line (a verb with `add_loop`).
        plant: the nominal plant the loop is for (its joint count fixes per-joint lists;
            default: the default arm).

    Returns:
        The `Loop` (the paper's, with no loop option).

    Raises:
        ValueError: flags that do not fit together or with the file, or a bad entry of
            the file, in one line naming the flag or the file and its key.
    """
    from ..loop import Loop

    source, d = getattr(args, "loop", None) or ("the loop options", {})
    d = dict(d)
    valve = d.get("valve")
    if args.valve is not None:  # the model the flag names, with the file's parameters that it takes
        from ..valve import VALVES

        names = VALVES[args.valve].parameter_names()
        kept = {k: v for k, v in valve.items() if k in names} if isinstance(valve, dict) else {}
        valve = {"model": args.valve, **kept}
    model = valve.get("model") if isinstance(valve, dict) else None
    if args.omega_v is not None:
        if model not in ("first-order", "second-order"):
            raise ValueError("--omega-v needs --valve first-order or second-order (or a valve in --loop)")
        valve = {**valve, "omega_v": args.omega_v}
    if args.zeta_v is not None:
        if model != "second-order":
            raise ValueError("--zeta-v needs --valve second-order (or a second-order valve in --loop)")
        valve = {**valve, "zeta_v": args.zeta_v}
    if model in ("first-order", "second-order") and "omega_v" not in valve:
        where = f"--valve {model}" if args.valve else f"{source}: a {model} valve"
        raise ValueError(f"{where} needs --omega-v RAD_S (or valve.omega_v in --loop)")
    if valve is not None:
        d["valve"] = valve
    if args.delay is not None:
        d["delay"] = args.delay
    if args.sensors is not None:
        d["sensors"] = args.sensors
    if args.estimator is not None:
        est = d.get("estimator")
        if not (isinstance(est, dict) and est.get("model") == args.estimator):  # else: the file's, with its parameters
            d["estimator"] = {"model": args.estimator}
            Loop.from_dict({"estimator": d["estimator"]}, source=f"--estimator {args.estimator}")
    loop = Loop.from_dict(d, source=source)
    from .. import default_plant

    try:  # per-joint lists: one value per joint of the arm
        loop.apply(default_plant() if plant is None else plant)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None
    return loop


LOOP_RECORD = "loop.json"  # the loop file of a study made on a real loop, in its folder


def loop_resume_problem(out, loop, marker: str) -> str | None:
    """How the loop of the study in `out` (one was started there if `out/marker` exists)
    differs from `loop`, or None.

    The folder's loop is its loop.json (none: the paper's); each entry that differs is named
    as the studies name their settings: "loop.valve.omega_v=502, not 600".

    Arguments:
        out: the output folder.
        loop: this run's `Loop`.
        marker: the file a started study leaves ("config.json", "checkpoint.json").

    Returns:
        The differences, "; "-separated, or None.
    """
    import json
    import pathlib

    from ..studies.settings import differences

    out = pathlib.Path(out)
    if not (out / marker).exists():
        return None
    path = out / LOOP_RECORD
    old = json.loads(path.read_text()) if path.exists() else {}
    diff = differences({"loop": old}, {"loop": loop.to_dict()})
    return "; ".join(diff) or None


def record_loop(out, loop, marker: str):
    """Write the loop file of a new study made on a real loop into `out` (loop.json);
    nothing for the paper's loop or a study that continues.

    Arguments:
        out: the output folder.
        loop: the `Loop`.
        marker: as for `loop_resume_problem`.

    Returns:
        A function that takes the record back (with the folder, where this call made it)
        unless the study has started by then, for a study refused before it starts; or None
        where nothing was written.
    """
    import json
    import pathlib

    out = pathlib.Path(out)
    if (out / marker).exists():
        return None
    path = out / LOOP_RECORD
    if loop.ideal:
        path.unlink(missing_ok=True)  # a loop.json of a study that never started
        return None
    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(loop.to_dict(), indent=1))
    tmp.replace(path)

    def undo() -> None:
        if not (out / marker).exists():
            path.unlink(missing_ok=True)
            if made and not any(out.iterdir()):
                out.rmdir()

    return undo


def add_loop_entry(path, loop, **extra) -> None:
    """Add "loop": {"file": the loop file, "description": ...} to a JSON report (rewritten
    whole); nothing for the paper's loop.

    Arguments:
        path: the report (summary.json, report.json).
        loop: the `Loop`.
        **extra: more entries of "loop".
    """
    import json
    import os
    import pathlib

    if loop.ideal:
        return
    path = pathlib.Path(path)
    doc = json.loads(path.read_text())
    doc["loop"] = dict(file=loop.to_dict(), description=loop.describe(), **extra)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)


def add_quiet(p) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def by_controller(gains) -> dict:
    """The repeated --gains (their contents) as {controller: gains}."""
    return {g["controller"]: g for g in gains or []}


def paper_setup():
    """The default arm, nominal, and the paper's motion: what a verb designs and runs on
    without the robot options (`robot.setup`)."""
    from .. import CycloidalReference, default_plant
    from ..reproduce import PAPER_MOTION

    return default_plant(), CycloidalReference(**PAPER_MOTION)


# --- the output folder --------------------------------------------------------------------
def out_problem(args) -> str | None:
    """The one-line reason why the parsed `--out` cannot be written, or None (also None for
    a verb without --out)."""
    out = getattr(args, "out", None)
    if out is None:
        return None
    from .._checks import output_folder_problem

    why = output_folder_problem(out)
    return f"--out {out}: {why}" if why else None
