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


def add_quiet(p) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def by_controller(gains) -> dict:
    """The repeated --gains (their contents) as {controller: gains}."""
    return {g["controller"]: g for g in gains or []}


def paper_setup():
    """The default arm, nominal, and the paper's motion: what every verb designs and runs on."""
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
