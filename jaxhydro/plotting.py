"""Figures of rollouts and studies.

Every function builds a `matplotlib.figure.Figure` without pyplot (no backend
is chosen, so it works headless and leaves a notebook's inline backend alone),
writes it to `path` when one is given, and returns it (a notebook shows it).
"""

from __future__ import annotations

import jax
import numpy as np
from matplotlib.figure import Figure

STYLE = {"PISMC": dict(color="C0"), "IJC": dict(color="C3", ls="--"), "reference": dict(color="k", lw=0.8, ls=":")}


def _save(fig, path):
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


def _margins(fig, left=0.95, right=0.2, bottom=0.5, top=0.4, hspace=0.12, wspace=0.0):
    """Fixed margins in inches (hspace, wspace: fractions of an axes' height, width) for
    the rollout figures' panel grids, in place of `tight_layout`, which measures every
    text in a layout pass of its own (`jaxhydro reproduce`'s five figures 5.9-6.1 s ->
    5.0-5.4 s, alternating runs)."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h, hspace=hspace,
                        wspace=wspace)  # fmt: skip


def _on_host(results: dict) -> dict:
    """The rollout results as NumPy arrays: slicing them per joint is then host work, not
    an XLA program compiled per slice."""
    return {name: jax.tree_util.tree_map(np.asarray, r) for name, r in results.items()}


def _style(name, styles=None):
    if styles and name in styles:
        return styles[name]
    return STYLE.get(name.split(" ")[0], {})


def _per_joint(results: dict, path, title: str, draw, ylabel):
    """One panel per joint; draw(ax, j) fills panel j."""
    n = next(iter(results.values())).q.shape[-1]
    fig = Figure(figsize=(8, 2.6 * n))
    axes = fig.subplots(n, 1, sharex=True)
    axes = np.atleast_1d(axes)
    for j, ax in enumerate(axes):
        draw(ax, j)
        ax.set_ylabel(ylabel.format(j=j + 1))
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time (s)")
    _margins(fig)
    return _save(fig, path)


def tracking(results: dict, path, title: str):
    """Joint angles of each named result against the reference, one panel per joint."""
    results = _on_host(results)
    first = next(iter(results.values()))

    def draw(ax, j):
        ax.plot(first.t, first.q_ref[:, j], label="reference", **STYLE["reference"])
        for name, r in results.items():
            ax.plot(r.t, r.q[:, j], label=name, lw=1.2, **_style(name))

    return _per_joint(results, path, title, draw, "q{j} (rad)")


def errors(results: dict, path, title: str):
    """|q - q_ref| of each named result on a log axis, one panel per joint."""
    results = _on_host(results)

    def draw(ax, j):
        for name, r in results.items():
            e = np.abs(r.q[:, j] - r.q_ref[:, j])
            ax.semilogy(r.t, np.maximum(e, 1e-12), label=name, lw=1.0, **_style(name))
        ax.set_ylim(1e-9, None)

    return _per_joint(results, path, title, draw, "|e{j}| (rad)")


def inputs_and_pressures(results: dict, path, title: str, u_max=None, p_supply=None, styles=None):
    """Valve inputs U (V, left) and load pressures P_L (MPa, right), one row per joint.

    Results are drawn in order (later on top); `styles` maps names to line styles.
    """
    results = _on_host(results)
    first = next(iter(results.values()))
    n = first.q.shape[-1]
    fig = Figure(figsize=(11, 2.6 * n))
    axes = fig.subplots(n, 2, sharex=True)
    for j in range(n):
        for name, r in results.items():
            st = {"lw": 0.9, **_style(name, styles)}
            axes[j, 0].plot(r.t, r.u[:, j], label=name, **st)
            axes[j, 1].plot(r.t, r.load_pressure[:, j] / 1e6, label=name, **st)
        axes[j, 0].set_ylabel(f"U{j + 1} (V)")
        axes[j, 1].set_ylabel(f"P_L{j + 1} (MPa)")
        if u_max is not None:
            for s in (-1, 1):
                axes[j, 0].axhline(s * u_max, color="grey", lw=0.6, ls="-.")
        if p_supply is not None:
            for s in (-1, 1):
                axes[j, 1].axhline(s * p_supply / 1e6, color="grey", lw=0.6, ls="-.")
        for ax in axes[j]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=7)
    axes[0, 0].set_title("valve input (dash-dot: U_max)")
    axes[0, 1].set_title("load pressure (dash-dot: supply)")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(title)
    _margins(fig, top=0.75, wspace=0.22)
    return _save(fig, path)


# --- studies --------------------------------------------------------------------
def error_envelopes(t, bands: dict, path=None, title="Tracking error over the samples"):
    """Median and 5-95 % band of the tracking error per joint; bands: name -> (3, S, N)
    quantiles (5, 50, 95 %) in rad, drawn in mrad."""
    n = next(iter(bands.values())).shape[-1]
    fig = Figure(figsize=(8, 2.6 * n))
    axes = np.atleast_1d(fig.subplots(n, 1, sharex=True))
    colors, used = {}, set()
    for i, name in enumerate(bands):  # the controller's colour, or the next free one
        c = _style(name.upper()).get("color")
        colors[name] = c if c and c not in used else f"C{i + 4}"
        used.add(colors[name])
    for j, ax in enumerate(axes):
        for name, (lo, mid, hi) in bands.items():
            color = colors[name]
            ax.fill_between(t, 1e3 * lo[:, j], 1e3 * hi[:, j], alpha=0.25, color=color, lw=0)
            ax.plot(t, 1e3 * mid[:, j], label=f"{name} median (band 5-95 %)", color=color, lw=1.0)
        ax.set_ylabel(f"e{j + 1} (mrad)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return _save(fig, path)


def histograms(samples: dict, path=None, xlabel="worst-joint max error (mrad)", scale=1e3, title=None):
    """One histogram per name (log-spaced bins): samples name -> (K,)."""
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    data = {k: scale * np.asarray(v) for k, v in samples.items() if np.size(v)}
    pos = np.concatenate([v[v > 0] for v in data.values()]) if data else np.array([1.0])
    bins = np.geomspace(pos.min() * 0.9, pos.max() * 1.1, 60) if pos.size else 30
    for name, v in data.items():
        ax.hist(v, bins=bins, alpha=0.6, label=f"{name} (n={v.size})", color=_style(name.upper()).get("color"))
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("samples")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def scatter(points: dict, path=None, xlabel="payload (kg)", ylabel="worst-joint max error (mrad)", scale=1e3,
            title=None):  # fmt: skip
    """points: name -> (x (K,), y (K,)), drawn with a log y axis (y times `scale`)."""
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    for name, (x, y) in points.items():
        ax.scatter(x, scale * np.asarray(y), s=4, alpha=0.5, label=name, color=_style(name.upper()).get("color"))
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8, markerscale=3)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def bars(labels, values, path=None, xlabel="change of the mean worst-joint RMS error per 1-sigma shift (urad)",
         scale=1e6, title=None):  # fmt: skip
    """Horizontal bars, first label on top (a ranked table)."""
    fig = Figure(figsize=(7, 0.4 * len(labels) + 1.5))
    ax = fig.subplots()
    v = scale * np.asarray(values, dtype=float)
    y = np.arange(len(labels))[::-1]
    ax.barh(y, v, color=["C3" if x > 0 else "C0" for x in v])
    ax.set_yticks(y, labels)
    ax.axvline(0, color="k", lw=0.6)
    ax.set_xlabel(xlabel)
    ax.grid(alpha=0.3, axis="x")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def curves(series: dict, path=None, xlabel="", ylabel="", title=None, logy=True):
    """series: name -> (x, y), drawn as lines (log y by default)."""
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    for name, (x, y) in series.items():
        if len(x):
            ax.plot(x, y, marker="o" if len(x) < 30 else None, ms=3, label=name)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)
