"""Robustness maps: the tracking error of each controller over a grid of valve bandwidth,
control delay and payload, `robustness_map(controllers, reference, bandwidths_hz=...,
delays=..., payloads=...)`.

Every cell is one closed loop (`jaxhydro.simulate`) on the nominal plant with its valve
replaced by a first- or second-order spool of that bandwidth and its payload set. The
(bandwidth x payload) grid of one controller and one delay runs as one batch
(`jaxhydro.simulate_batch`; the delay is static, so one compiled program per delay and
controller structure), every cell with the RK4 substeps that resolve the grid's fastest
valve (`jaxhydro.valve.substeps_for`), so that the cells of a map differ only in their
plants.

Per cell the map keeps the worst joint's max tracking error (rad, over every control
sample up to the run's stop), the run's `Status` and its chattering flag. Over payloads a
(bandwidth, delay) cell reports its worst payload's error and is failed (chattering) where
any payload failed (chattered). A failed run's error covers only the samples before it
stopped, so it is a lower bound, never an average: the map marks the cell failed instead of
reading its number as a result.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import numbers
import os
import pathlib

import jax
import numpy as np
from tqdm.auto import tqdm

from ..plant import Plant, default_plant
from ..rollout import Status, _prepare, simulate_batch
from ..valve import VALVES as _ALL_VALVES
from ..valve import FirstOrderValve, substeps_for

VALVES = {name: cls for name, cls in _ALL_VALVES.items() if cls.n_states}  # the models with a bandwidth
CSV_COLUMNS = ("controller", "delay_periods", "bandwidth_hz", "payload_kg", "max_error_rad", "status", "chattering")


# --- the grid -------------------------------------------------------------------------------
def _numbers(name: str, values, unit: str) -> list[float]:
    """`values` as a non-empty list of finite real numbers, each distinct."""
    values = list(np.ravel(np.asarray(values, dtype=object)))
    if not values:
        raise ValueError(f"{name} must hold at least one value ({unit})")
    bad = [v for v in values if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v)]
    if bad:
        raise ValueError(f"{name} must hold finite numbers ({unit}), got {bad[0]!r}")
    if len(set(float(v) for v in values)) != len(values):
        raise ValueError(f"{name} must hold distinct values, got {[float(v) for v in values]}")
    return [float(v) for v in values]


def check_grid(bandwidths_hz, delays, payloads):
    """Check the grid's axes and return them sorted ascending.

    Arguments:
        bandwidths_hz: valve bandwidths, Hz, each finite and > 0.
        delays: control delays, whole control periods, each an integer >= 0.
        payloads: payloads at the tool, kg, each finite and >= 0.

    Returns:
        (bandwidths_hz (B,) float array, delays (D,) int array, payloads (P,) float array),
        each sorted ascending.

    Raises:
        ValueError: an empty axis, a repeated value or a value outside its range, naming the
            parameter and the range.
    """
    bw = _numbers("bandwidths_hz", bandwidths_hz, "Hz")
    if min(bw) <= 0:
        raise ValueError(f"bandwidths_hz must be > 0 Hz, got {min(bw):g}")
    d = _numbers("delays", delays, "control periods")
    if any(v < 0 or v != int(v) for v in d):
        bad = next(v for v in d if v < 0 or v != int(v))
        raise ValueError(f"delays must be integers >= 0 (control periods), got {bad:g}")
    m = _numbers("payloads", payloads, "kg")
    if min(m) < 0:
        raise ValueError(f"payloads must be >= 0 kg, got {min(m):g}")
    return np.sort(np.asarray(bw)), np.sort(np.asarray(d, dtype=int)), np.sort(np.asarray(m))


def check_valve(valve: str, zeta_v) -> None:
    """Refuse an unknown valve model or a damping ratio outside [0, inf).

    Arguments:
        valve: "first-order" or "second-order".
        zeta_v: the second-order spool's damping ratio (>= 0, finite).

    Raises:
        ValueError: naming the parameter and what it accepts.
    """
    if valve not in VALVES:
        raise ValueError(f"valve must be one of {sorted(VALVES)}, got {valve!r}")
    if isinstance(zeta_v, bool) or not isinstance(zeta_v, numbers.Real) or not (math.isfinite(zeta_v) and zeta_v >= 0):
        raise ValueError(f"zeta_v must be a finite number >= 0, got {zeta_v!r}")


def make_valve(valve: str, bandwidth_hz: float, zeta_v: float = 0.7):
    """The valve model of one cell.

    Arguments:
        valve: "first-order" or "second-order".
        bandwidth_hz: the spool's bandwidth (first order) or natural frequency (second
            order), Hz.
        zeta_v: the second-order spool's damping ratio (unused for first order).

    Returns:
        A `FirstOrderValve` or `SecondOrderValve` with omega_v = 2 pi bandwidth_hz rad/s.
    """
    omega_v = 2.0 * np.pi * float(bandwidth_hz)
    cls = VALVES[valve]
    return cls(omega_v) if cls is FirstOrderValve else cls(omega_v, float(zeta_v))


def cell_plant(plant: Plant | None, valve: str, bandwidth_hz: float, payload_kg: float, zeta_v: float = 0.7) -> Plant:
    """The plant of one cell: `plant` (default: `default_plant()`) with its valve replaced and
    its payload set.

    Arguments:
        plant: the nominal plant, or None for the default arm.
        valve: "first-order" or "second-order".
        bandwidth_hz: the valve's bandwidth, Hz.
        payload_kg: the payload at the tool, kg.
        zeta_v: the second-order spool's damping ratio.

    Returns:
        The `Plant`.
    """
    import equinox as eqx

    base = default_plant() if plant is None else plant
    replaced = eqx.tree_at(lambda p: p.actuators.valve, base, make_valve(valve, bandwidth_hz, zeta_v))
    return replaced.with_payload(payload_kg)


def grid_plants(plant, valve, bandwidths_hz, payloads, zeta_v=0.7) -> Plant:
    """Every (bandwidth, payload) cell's plant as one batch, bandwidth-major: sample
    b * P + p is bandwidth b with payload p.

    Arguments:
        plant: the nominal plant, or None for the default arm.
        valve: "first-order" or "second-order".
        bandwidths_hz: (B,) Hz.
        payloads: (P,) kg.
        zeta_v: the second-order spool's damping ratio.

    Returns:
        A `Plant` with a leading batch axis of B * P on every leaf.
    """
    cells = [cell_plant(plant, valve, w, m, zeta_v) for w in bandwidths_hz for m in payloads]
    return jax.tree_util.tree_map(lambda *leaves: np.stack([np.asarray(a) for a in leaves]), *cells)


def grid_substeps(valve: str, bandwidths_hz, dt: float, zeta_v: float = 0.7) -> int:
    """The RK4 steps per control period of every cell: those that resolve the fastest valve.

    Arguments:
        valve: "first-order" or "second-order".
        bandwidths_hz: the grid's bandwidths, Hz.
        dt: the control period, s.
        zeta_v: the second-order spool's damping ratio.

    Returns:
        `jaxhydro.valve.substeps_for` of the fastest bandwidth, >= 1.
    """
    return substeps_for(make_valve(valve, max(bandwidths_hz), zeta_v), dt)


# --- the result -----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RobustnessMap:
    """What `robustness_map` returns. Arrays are (C, D, B, P): controller, delay, bandwidth,
    payload, in the order of `controllers` and of the sorted axes.

    Attributes:
        controllers: the controllers' names.
        bandwidths_hz: (B,) valve bandwidths, Hz, ascending.
        delays: (D,) control delays, control periods, ascending.
        payloads_kg: (P,) payloads, kg, ascending.
        max_error: (C, D, B, P) the worst joint's max tracking error, rad, over the samples
            up to the run's stop (inf for a run that stopped at its first sample).
        status: (C, D, B, P) `Status` codes (0 finished).
        chattering: (C, D, B, P) whether any joint's input chattered.
        t_stop: (C, D, B, P) when the run stopped, s (t_final where it finished).
        settings: valve, zeta_v, t_final_s, dt_s and substeps of every cell.
    """

    controllers: tuple
    bandwidths_hz: np.ndarray
    delays: np.ndarray
    payloads_kg: np.ndarray
    max_error: np.ndarray
    status: np.ndarray
    chattering: np.ndarray
    t_stop: np.ndarray
    settings: dict

    @property
    def failed(self) -> np.ndarray:
        """(C, D, B, P) True where the run stopped before t_final."""
        return self.status != Status.FINISHED

    @property
    def worst_max_error(self) -> np.ndarray:
        """(C, D, B) the worst payload's max error, rad (a lower bound where `cell_failed`)."""
        return self.max_error.max(axis=-1)

    @property
    def cell_failed(self) -> np.ndarray:
        """(C, D, B) True where any payload's run failed."""
        return self.failed.any(axis=-1)

    @property
    def cell_chattering(self) -> np.ndarray:
        """(C, D, B) True where any payload's input chattered."""
        return self.chattering.any(axis=-1)

    def to_json(self, path=None) -> dict:
        """The map as JSON: the grid axes with their units, the settings, and per controller
        the per-cell arrays nested [delay][bandwidth][payload] (max_error_rad, status labels,
        chattering, t_stop_s) and the worst over payloads nested [delay][bandwidth]
        (worst_max_error_rad, failed, chattering). Non-finite errors are null.

        Arguments:
            path: a file to write it to (None: only return it).

        Returns:
            The JSON-serialisable dict.
        """
        labels = np.vectorize(Status.describe, otypes=[object])(self.status)
        out = {
            "axes": {"delay_periods": self.delays.tolist(), "bandwidth_hz": self.bandwidths_hz.tolist(),
                     "payload_kg": self.payloads_kg.tolist()},
            "units": {"delay_periods": "control periods (dt)", "bandwidth_hz": "Hz", "payload_kg": "kg",
                      "max_error_rad": "rad", "t_stop_s": "s"},
            "layout": {"cells": ["delay_periods", "bandwidth_hz", "payload_kg"],
                       "worst_over_payloads": ["delay_periods", "bandwidth_hz"]},
            "settings": dict(self.settings),
            "controllers": {},
        }  # fmt: skip
        for c, name in enumerate(self.controllers):
            out["controllers"][name] = {
                "max_error_rad": _finite_or_none(self.max_error[c]),
                "status": labels[c].tolist(),
                "chattering": self.chattering[c].tolist(),
                "t_stop_s": self.t_stop[c].tolist(),
                "worst_over_payloads": {"max_error_rad": _finite_or_none(self.worst_max_error[c]),
                                        "failed": self.cell_failed[c].tolist(),
                                        "chattering": self.cell_chattering[c].tolist()},
            }  # fmt: skip
        if path is not None:
            _atomic_write(path, json.dumps(out, indent=1) + "\n")
        return out

    def rows(self) -> list[dict]:
        """One row per controller x delay x bandwidth x payload, the columns of `CSV_COLUMNS`
        (max_error_rad a float, status its label, chattering a bool).

        Returns:
            The rows, controller-major, then delay, bandwidth, payload.
        """
        rows = []
        for c, d, b, p in np.ndindex(self.max_error.shape):
            rows.append(dict(controller=self.controllers[c], delay_periods=int(self.delays[d]),
                             bandwidth_hz=float(self.bandwidths_hz[b]), payload_kg=float(self.payloads_kg[p]),
                             max_error_rad=float(self.max_error[c, d, b, p]),
                             status=Status.describe(self.status[c, d, b, p]),
                             chattering=bool(self.chattering[c, d, b, p])))  # fmt: skip
        return rows

    def to_csv(self, path) -> pathlib.Path:
        """Write `rows` as CSV (floats to full precision), atomically.

        Arguments:
            path: the file.

        Returns:
            The path.
        """
        path = pathlib.Path(path)
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
            w.writeheader()
            w.writerows({**r, "max_error_rad": repr(r["max_error_rad"])} for r in self.rows())
        os.replace(tmp, path)
        return path

    def plot(self, path=None):
        """The heatmaps of the worst payload's error (`plot_map`).

        Arguments:
            path: a PNG (or any format matplotlib writes) to save it to, or None.

        Returns:
            The `matplotlib.figure.Figure`.
        """
        return plot_map(self, path)

    def table(self) -> str:
        """A compact text table per controller: rows delay, columns bandwidth, the worst
        payload's max error in mrad; "x" marks a failed cell, "*" a chattering one.

        Returns:
            The table, lines joined by newlines.
        """
        head = f"{'delay':>5} |" + "".join(f"{w:>9g}" for w in self.bandwidths_hz) + "  <- valve bandwidth, Hz"
        lines = [f"worst max tracking error over payloads {_join(self.payloads_kg)} kg, mrad "
                 "(x: a run failed; *: a run chattered)"]  # fmt: skip
        for c, name in enumerate(self.controllers):
            lines += ["", name, head, "-" * len(head)]
            for d, delay in enumerate(self.delays):
                cells = [_cell_text(self.worst_max_error[c, d, b], self.cell_failed[c, d, b],
                                    self.cell_chattering[c, d, b]) for b in range(len(self.bandwidths_hz))]  # fmt: skip
                lines.append(f"{delay:>5d} |" + "".join(f"{s:>9}" for s in cells))
        return "\n".join(lines)


def _finite_or_none(a) -> list:
    return np.where(np.isfinite(a), a, None).tolist()


def _join(values) -> str:
    return ", ".join(f"{v:g}" for v in values)


def _cell_text(error, failed, chattering) -> str:
    text = "x" if failed else (f"{1e3 * error:.3g}" if np.isfinite(error) else "inf")
    return text + ("*" if chattering else "")


def _atomic_write(path, text: str) -> None:
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# --- the study ------------------------------------------------------------------------------
def _check_study(controllers, reference, grid, valve, zeta_v, plant, t_final, dt):
    """Every check `robustness_map` makes before anything compiles; returns the substeps."""
    if not isinstance(controllers, dict) or not controllers:
        raise ValueError("controllers must be a dict of at least one name -> designed controller")
    check_valve(valve, zeta_v)
    if plant is not None and not isinstance(plant, Plant):
        raise TypeError(f"plant must be a jaxhydro.Plant (or None for the default arm), got {type(plant).__name__}")
    if plant is not None and np.ndim(plant.arm.payload):
        raise ValueError(f"plant must be one plant, not a batch (its payload has shape {np.shape(plant.arm.payload)})")
    bandwidths, delays, payloads = grid
    first = cell_plant(plant, valve, bandwidths[-1], payloads[-1], zeta_v)
    substeps = grid_substeps(valve, bandwidths, float(dt), zeta_v)
    for c in controllers.values():  # settings, controller and reference, checked as simulate checks them
        _prepare(first, c, reference, t_final, dt, substeps=substeps, delay=int(delays[-1]), save_every=1)
    return substeps


def _run_cells(plants, controller, reference, shape, t_final, dt, substeps, delay) -> dict:
    """One batch: every (bandwidth, payload) cell of one controller at one delay, as (B, P)
    NumPy arrays (max_error, status, chattering, t_stop)."""
    n_steps = int(round(t_final / dt))
    res = simulate_batch(plants, controller, reference, t_final, dt, substeps=substeps, delay=delay,
                         save_every=n_steps)  # fmt: skip
    err = np.asarray(res.summary.max_error)
    counted = np.all(np.isfinite(err), axis=-1)
    return {
        "max_error": np.where(counted, np.where(counted[:, None], err, 0.0).max(axis=-1), np.inf).reshape(shape),
        "status": np.asarray(res.status, dtype=int).reshape(shape),
        "chattering": np.asarray(res.chattering, dtype=bool).reshape(shape),
        "t_stop": np.asarray(res.t_stop, dtype=float).reshape(shape),
    }


def robustness_map(controllers: dict, reference, *, bandwidths_hz, delays, payloads, zeta_v: float = 0.7,
                   valve: str = "second-order", t_final: float = 3.0, dt: float = 1e-3, plant: Plant | None = None,
                   progress: bool = True) -> RobustnessMap:  # fmt: skip
    """The tracking error of every controller over a grid of valve bandwidth, delay and payload.

    Every (controller, delay) runs the whole (bandwidth x payload) grid as one batch
    (`jaxhydro.simulate_batch`), each cell with the substeps of the grid's fastest valve.

    Arguments:
        controllers: name -> a controller designed on the nominal plant (e.g.
            `PISMC.design(default_plant(), reference)`).
        reference: the motion to track.
        bandwidths_hz: valve bandwidths, Hz (> 0, finite, distinct): the first-order
            spool's omega_v / 2 pi, or the second-order spool's natural frequency.
        delays: control delays, whole control periods (integers >= 0, distinct).
        payloads: payloads at the tool, kg (>= 0, finite, distinct).
        zeta_v: the second-order spool's damping ratio (>= 0; unused for first order).
        valve: "second-order" or "first-order".
        t_final: the simulated time per cell, s (a whole number of periods dt).
        dt: the control period, s.
        plant: the nominal plant whose valve and payload each cell replaces (default: the
            default arm, `default_plant()`).
        progress: show a progress bar over the (controller, delay) batches.

    Returns:
        A `RobustnessMap`, its axes sorted ascending.

    Raises:
        ValueError: an empty or repeated axis, a value outside its range, an unknown valve,
            or a setting `simulate` refuses; all before anything compiles.
        TypeError: a controller, reference or plant of the wrong kind.
    """
    grid = check_grid(bandwidths_hz, delays, payloads)
    bandwidths, delay_axis, payload_axis = grid
    substeps = _check_study(controllers, reference, grid, valve, zeta_v, plant, t_final, dt)
    plants = grid_plants(plant, valve, bandwidths, payload_axis, zeta_v)
    shape = (len(bandwidths), len(payload_axis))
    fields = {k: [] for k in ("max_error", "status", "chattering", "t_stop")}
    bar = tqdm(total=len(controllers) * len(delay_axis), desc="robustness map", unit="batch", disable=not progress)
    with bar:
        for name, controller in controllers.items():
            per_delay = []
            for delay in delay_axis:
                bar.set_postfix_str(f"{name}, delay {delay}")
                per_delay.append(_run_cells(plants, controller, reference, shape, t_final, dt, substeps, int(delay)))
                bar.update()
            for k in fields:
                fields[k].append(np.stack([r[k] for r in per_delay]))
    settings = dict(valve=valve, zeta_v=float(zeta_v) if valve == "second-order" else None, t_final_s=float(t_final),
                    dt_s=float(dt), substeps=int(substeps))  # fmt: skip
    return RobustnessMap(controllers=tuple(controllers), bandwidths_hz=bandwidths, delays=delay_axis,
                         payloads_kg=payload_axis, settings=settings,
                         **{k: np.stack(v) for k, v in fields.items()})  # fmt: skip


# --- the figure -----------------------------------------------------------------------------
def _log_edges(x) -> np.ndarray:
    """Cell edges on a log axis: geometric midpoints, the outer ones mirrored (a factor of
    sqrt(2) either side of a single value)."""
    lx = np.log10(np.asarray(x, dtype=float))
    half = np.diff(lx) / 2 if lx.size > 1 else np.array([np.log10(2) / 2])
    inner = lx[:-1] + half[: lx.size - 1]
    return 10 ** np.concatenate([[lx[0] - half[0]], inner, [lx[-1] + half[-1]]])


def _lin_edges(y) -> np.ndarray:
    y = np.asarray(y, dtype=float)
    half = np.diff(y) / 2 if y.size > 1 else np.array([0.5])
    return np.concatenate([[y[0] - half[0]], y[:-1] + half[: y.size - 1], [y[-1] + half[-1]]])


def _colour_range(log_mrad, ok) -> tuple[float, float]:
    vals = log_mrad[ok & np.isfinite(log_mrad)]
    if not vals.size:
        return -1.0, 1.0
    lo, hi = float(vals.min()), float(vals.max())
    return (lo - 0.5, hi + 0.5) if hi - lo < 1e-9 else (lo, hi)


def _draw_panel(ax, m: RobustnessMap, c: int, norm, cmap):
    """One controller's heatmap, its cells annotated, failed ones hatched with an "x" and
    their first stop time, chattering ones dotted."""
    from matplotlib.patches import Rectangle

    xe, ye = _log_edges(m.bandwidths_hz), _lin_edges(m.delays)
    log_mrad = np.log10(np.maximum(1e3 * m.worst_max_error[c], 1e-300))
    failed, chat = m.cell_failed[c], m.cell_chattering[c]
    shown = np.ma.masked_where(failed | ~np.isfinite(log_mrad), log_mrad)
    mesh = ax.pcolormesh(xe, ye, shown, cmap=cmap, norm=norm, edgecolors="white", linewidth=0.8)
    for d, b in np.ndindex(failed.shape):
        x0, x1, y0, y1 = xe[b], xe[b + 1], ye[d], ye[d + 1]
        xc, yc = np.sqrt(x0 * x1), (y0 + y1) / 2
        if failed[d, b]:
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor="0.88", edgecolor="0.45", hatch="//", lw=0))
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="white", lw=1.6))
            stop = m.t_stop[c, d, b][m.failed[c, d, b]].min()
            box = dict(boxstyle="round,pad=0.12", facecolor="white", edgecolor="none")
            ax.text(xc, yc + 0.1 * (y1 - y0), "x", ha="center", va="center", fontsize=9, fontweight="bold", bbox=box)
            ax.text(xc, yc - 0.2 * (y1 - y0), f"{stop:.2f} s", ha="center", va="center", fontsize=6.5, bbox=box)
        else:
            shade = norm(shown[d, b]) if np.isfinite(log_mrad[d, b]) else 1.0
            ax.text(xc, yc, f"{1e3 * m.worst_max_error[c, d, b]:.3g}", ha="center", va="center", fontsize=7.5,
                    color="white" if shade < 0.55 else "black")  # fmt: skip
        if chat[d, b]:
            ax.plot(x1 / (x1 / x0) ** 0.18, y1 - 0.16 * (y1 - y0), "o", ms=4.5, mfc="black", mec="white", mew=0.8)
    ax.set_xscale("log")
    ax.set_xlim(xe[0], xe[-1])
    ax.set_ylim(ye[0], ye[-1])
    ax.set_xticks(m.bandwidths_hz, [f"{w:g}" for w in m.bandwidths_hz])
    ax.xaxis.set_minor_locator(_no_ticks())
    ax.set_yticks(m.delays, [str(d) for d in m.delays])
    ax.set_title(m.controllers[c], fontsize=10)
    ax.set_xlabel("valve bandwidth (Hz)")
    return mesh


def _no_ticks():
    from matplotlib.ticker import NullLocator

    return NullLocator()


def plot_map(m: RobustnessMap, path=None):
    """The map's heatmaps: one panel per controller, x the valve bandwidth (Hz, log axis),
    y the delay (control periods), colour log10 of the worst payload's max tracking error
    in mrad on a shared colour bar (viridis, monotone in lightness, so it prints in grey),
    each cell annotated with its value in mrad; failed cells hatched and marked "x" with the
    earliest time a payload's run stopped, chattering cells with a dot in their corner.

    Arguments:
        m: the `RobustnessMap`.
        path: a file to save the figure to (dpi 120), or None.

    Returns:
        The `matplotlib.figure.Figure`.
    """
    from matplotlib import colormaps
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    n = len(m.controllers)
    panel_w = max(3.2, 0.65 * len(m.bandwidths_hz) + 0.8)
    fig = Figure(figsize=(panel_w * n + 1.6, max(2.2, 0.45 * len(m.delays)) + 1.8))
    axes = np.atleast_1d(fig.subplots(1, n, sharey=True, squeeze=False)[0])
    log_mrad = np.log10(np.maximum(1e3 * m.worst_max_error, 1e-300))
    norm = Normalize(*_colour_range(log_mrad, ~m.cell_failed))
    cmap = colormaps["viridis"]
    mesh = None
    for c, ax in enumerate(axes):
        mesh = _draw_panel(ax, m, c, norm, cmap)
    axes[0].set_ylabel("delay (control periods)")
    s = m.settings
    valve = s["valve"] + " valve" + (f" (zeta_v {s['zeta_v']:g})" if s.get("zeta_v") is not None else "")
    w, h = fig.get_size_inches()
    fig.suptitle(f"Worst max tracking error over payloads {_join(m.payloads_kg)} kg (mrad)\n{valve}, "
                 f"{s['t_final_s']:g} s at dt = {1e3 * s['dt_s']:g} ms", fontsize=10, y=1 - 0.08 / h, va="top")  # fmt: skip
    fig.text(0.1 / w, 0.08 / h, "x (hatched): a run failed, at the time shown    \u25cf: a run chattered", fontsize=8, va="bottom")
    bottom, top = 0.85 / h, 1 - 0.95 / h
    fig.subplots_adjust(left=0.75 / w, right=1 - 1.3 / w, bottom=bottom, top=top, wspace=0.08)
    cax = fig.add_axes([1 - 1.1 / w, bottom, 0.16 / w, top - bottom])
    fig.colorbar(mesh, cax=cax, label="log10(worst max error / mrad)")
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
