"""Controller gains as JSON (what `jaxhydro tune` writes and `--gains` reads).

PISMC: {"controller": "pismc", "poles": [[p11, p12, p13], ...], "gammas": [g1, g2, g3],
"delta": d, "c3": [c1, c2, c3]} (the keyword arguments of `PISMC.design`);
IJC: {"controller": "ijc", "poles": [[...], ...]}. Keys left out take the defaults.
Scheduled gains (`jaxhydro tune --schedule K`) add "knots": [t_1, ..., t_K] (s) and
give every gain one value per knot (a leading axis of K: "poles" (K, N, 3), "gammas"
(K, 3), "delta" (K,), "c3" (K, N)); they design a `jaxhydro.schedule.Scheduled`.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from ..ijc import IJC
from ..pismc import PISMC
from ..schedule import Scheduled, check_knots

CONTROLLERS = {"pismc": PISMC, "ijc": IJC}
GAIN_KEYS = {"pismc": ("poles", "gammas", "delta", "c3"), "ijc": ("poles",)}


def load(path) -> dict:
    """Read and check a gains file.

    Arguments:
        path: the JSON file (what `jaxhydro tune` writes).

    Returns:
        The gains as a dict, with "controller".

    Raises:
        ValueError: a missing file, invalid JSON or a bad entry.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"gains file {str(path)!r} does not exist")
    try:
        gains = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"gains file {str(path)!r} is not valid JSON ({exc})") from None
    return check(gains, str(path))


def load_by_controller(paths) -> dict:
    """Several gains files (the CLI's repeated --gains).

    Arguments:
        paths: gains files, or None.

    Returns:
        controller name -> gains.
    """
    out = {}
    for path in paths or []:
        g = load(path)
        out[g["controller"]] = g
    return out


def check(gains: dict, where: str = "gains") -> dict:
    """Check a gains dict: a known controller, known keys, one value per knot where scheduled.

    Arguments:
        gains: the gains.
        where: what the error messages name.

    Returns:
        The same dict.

    Raises:
        ValueError: a bad entry.
    """
    if not isinstance(gains, dict) or gains.get("controller") not in CONTROLLERS:
        raise ValueError(f"{where}: 'controller' must be one of {sorted(CONTROLLERS)}")
    name = gains["controller"]
    extra = set(gains) - set(GAIN_KEYS[name]) - {"controller", "knots"}
    if extra:
        raise ValueError(f"{where}: unknown key(s) {sorted(extra)} for {name}; allowed: "
                         f"{list(GAIN_KEYS[name]) + ['knots']}")  # fmt: skip
    if "knots" in gains:
        check_knots(gains["knots"], f"{where}: 'knots'")
        knots = np.asarray(gains["knots"], dtype=float)
        for key in set(gains) & set(GAIN_KEYS[name]):
            if np.shape(gains[key])[:1] != knots.shape:
                raise ValueError(f"{where}: scheduled {key!r} must have one value per knot (leading axis "
                                 f"{len(knots)}), got shape {np.shape(gains[key])}")  # fmt: skip
    return gains


def design(name: str, plant, reference, gains: dict | None = None):
    """Design a controller on the nominal plant, with gains from a file if given.

    Arguments:
        name: "pismc" or "ijc".
        plant: the nominal `Plant`.
        reference: the reference motion.
        gains: the gains (a dict from `load`), or None for the defaults.

    Returns:
        The designed controller, a `jaxhydro.Scheduled` for scheduled gains.

    Raises:
        ValueError: an unknown controller, or gains for another one.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose from {sorted(CONTROLLERS)}")
    kw = {}
    if gains is not None:
        check(gains)
        if gains["controller"] != name:
            raise ValueError(f"the gains are for {gains['controller']!r}, not {name!r}")
        kw = {k: v for k, v in gains.items() if k != "controller"}
    knots, sets = per_knot(kw)
    if knots is None:
        return CONTROLLERS[name].design(plant, reference, **kw)
    return Scheduled.stack(knots, [CONTROLLERS[name].design(plant, reference, **g) for g in sets])


def per_knot(gains: dict):
    """Split scheduled gains into one gains dict per knot.

    Arguments:
        gains: the gains without their "controller" key.

    Returns:
        The knots and one gains dict per knot; (None, None) for fixed gains.
    """
    if "knots" not in gains:
        return None, None
    knots = [float(t) for t in gains["knots"]]
    rest = {k: v for k, v in gains.items() if k != "knots"}
    return knots, [{k: np.asarray(v)[i] for k, v in rest.items()} for i in range(len(knots))]

