"""Figures of rollouts and studies.

Every function builds a `matplotlib.figure.Figure` without pyplot (no backend
is chosen, so it works headless and leaves a notebook's inline backend alone),
writes it to `path` when one is given, and returns it (a notebook shows it).

Every line can be told apart: each controller (a name's first word: "PISMC 10 kg" and
"pismc tuned" are both PISMC) has a colour, each variant of it (a payload, start or
tuned) a line style, and lines that coincide stay visible because the earlier ones are
drawn wider. Legends sit in a band above the axes, never on the data.
"""

from __future__ import annotations

import jax
import numpy as np
from matplotlib.figure import Figure

COLORS = {"PISMC": "C0", "IJC": "C3"}
LINESTYLES = ("-", "--", ":", "-.")
WIDTHS = (2.8, 1.3, 0.8)  # the first controller's lines show as a border around the second's where they meet
# the reference: a wide pale band beneath the controllers, whose lines lie on it
REFERENCE = dict(color="0.78", lw=5.0, solid_capstyle="butt", zorder=1)
TITLE_IN, LEGEND_ROW_IN = 0.4, 0.24  # heights of the title and of a legend row (inches)


def _save(fig, path):
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


def _margins(fig, left=0.95, right=0.2, bottom=0.5, top=0.4, hspace=0.12, wspace=0.0):
    """Fixed margins in inches (hspace, wspace: fractions of an axes' height, width), in
    place of `tight_layout`, which measures every text in a layout pass of its own."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h, hspace=hspace,
                        wspace=wspace)  # fmt: skip


def _header(fig, title, handles, labels, **margins) -> None:
    """The title, then the legend in a band of its own below it, above the axes; then the
    margins (`_margins`' arguments; `top` is the space wanted below the band)."""
    w, h = fig.get_size_inches()
    if title:
        fig.suptitle(title, y=1 - 0.1 / h, va="top")
    band = 0.0
    if labels:
        chars = max(len(s) for s in labels)
        ncol = int(max(1, min(len(labels), (w - 0.4) // (0.9 + 0.065 * chars))))
        rows = -(-len(labels) // ncol)
        band = rows * LEGEND_ROW_IN + 0.08
        legend = fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 1 - TITLE_IN / h), ncol=ncol,
                            fontsize=8, frameon=False)  # fmt: skip
        for line in legend.get_lines():  # a faint line (a chattering input) stays legible in the legend
            line.set_linewidth(max(line.get_linewidth(), 1.5))
            line.set_alpha(1.0)
    _margins(fig, **{**margins, "top": TITLE_IN + band + margins.get("top", 0.1)})


def _on_host(results: dict) -> dict:
    """The rollout results as NumPy arrays: slicing them per joint is then host work, not
    an XLA program compiled per slice."""
    return {name: jax.tree_util.tree_map(np.asarray, r) for name, r in results.items()}


def line_styles(names, styles=None) -> dict:
    """A distinct style per name: a colour per controller (the name's first word), a line
    style per variant within it, and widths falling with the order of the controllers (the
    first drawn widest), so that lines lying on one another all show.

    Arguments:
        names: the names, in drawing order.
        styles: name -> style, taking the place of the computed one for that name.

    Returns:
        name -> keyword arguments for `Axes.plot`.
    """
    families = list(dict.fromkeys(n.split(" ")[0].upper() for n in names))
    fixed = [COLORS[f] for f in families if f in COLORS]
    free = (f"C{i}" for i in range(10) if f"C{i}" not in fixed)
    colors = {f: COLORS.get(f) or next(free, "k") for f in families}
    out, seen = {}, {}
    for name in names:
        f = name.split(" ")[0].upper()
        k = seen[f] = seen.get(f, -1) + 1
        i = families.index(f)
        out[name] = dict(color=colors[f], ls=LINESTYLES[k % len(LINESTYLES)], lw=WIDTHS[min(i, len(WIDTHS) - 1)],
                         zorder=2 + i)  # fmt: skip
        if styles and name in styles:
            out[name] = styles[name]
    return out


def _per_joint(results: dict, path, title: str, draw, ylabel):
    """One panel per joint; draw(ax, j) fills panel j."""
    n = next(iter(results.values())).q.shape[-1]
    fig = Figure(figsize=(8, 2.6 * n))
    axes = np.atleast_1d(fig.subplots(n, 1, sharex=True))
    for j, ax in enumerate(axes):
        draw(ax, j)
        ax.set_ylabel(ylabel.format(j=j + 1))
        ax.grid(alpha=0.3, which="both")
    axes[-1].set_xlabel("time (s)")
    _header(fig, title, *axes[0].get_legend_handles_labels())
    return _save(fig, path)


def tracking(results: dict, path, title: str):
    """Joint angles of each named result on the reference (a pale band beneath them), one
    panel per joint."""
    results = _on_host(results)
    first = next(iter(results.values()))
    style = line_styles(list(results))

    def draw(ax, j):
        ax.plot(first.t, first.q_ref[:, j], label="reference", **REFERENCE)
        for name, r in results.items():
            ax.plot(r.t, r.q[:, j], label=name, **style[name])

    return _per_joint(results, path, title, draw, "q{j} (rad)")


def errors(results: dict, path, title: str):
    """|q - q_ref| of each named result on a log axis, one panel per joint."""
    results = _on_host(results)
    style = line_styles(list(results))

    def draw(ax, j):
        for name, r in results.items():
            e = np.abs(r.q[:, j] - r.q_ref[:, j])
            ax.semilogy(r.t, np.maximum(e, 1e-12), label=name, **{**style[name], "lw": 0.6 * style[name]["lw"]})
        ax.set_ylim(1e-9, None)

    return _per_joint(results, path, title, draw, "|e{j}| (rad)")


def inputs_and_pressures(results: dict, path, title: str, u_max=None, p_supply=None, styles=None):
    """Valve inputs U (V, left) and load pressures P_L (MPa, right), one row per joint.

    Results are drawn in order (later on top); `styles` maps names to line styles, in
    place of `line_styles`' for those names.
    """
    results = _on_host(results)
    first = next(iter(results.values()))
    n = first.q.shape[-1]
    fig = Figure(figsize=(11, 2.6 * n))
    axes = fig.subplots(n, 2, sharex=True)
    style = line_styles(list(results), styles)
    for j in range(n):
        for name, r in results.items():
            axes[j, 0].plot(r.t, r.u[:, j], label=name, **style[name])
            axes[j, 1].plot(r.t, r.load_pressure[:, j] / 1e6, label=name, **style[name])
        axes[j, 0].set_ylabel(f"U{j + 1} (V)")
        axes[j, 1].set_ylabel(f"P_L{j + 1} (MPa)")
        for ax, limit in ((axes[j, 0], u_max), (axes[j, 1], None if p_supply is None else p_supply / 1e6)):
            if limit is not None:
                for s in (-1, 1):
                    ax.axhline(s * limit, color="grey", lw=0.6, ls="-.")
            ax.grid(alpha=0.3)
    axes[0, 0].set_title("valve input (dash-dot: U_max)", fontsize=10)
    axes[0, 1].set_title("load pressure (dash-dot: supply)", fontsize=10)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    _header(fig, title, *axes[0, 0].get_legend_handles_labels(), top=0.35, wspace=0.22)
    return _save(fig, path)


# --- studies --------------------------------------------------------------------
def error_envelopes(t, bands: dict, path=None, title="Tracking error over the samples"):
    """Median and 5-95 % band of the tracking error per joint; bands: name -> (3, S, N)
    quantiles (5, 50, 95 %) in rad, drawn in mrad."""
    n = next(iter(bands.values())).shape[-1]
    fig = Figure(figsize=(8, 2.6 * n))
    axes = np.atleast_1d(fig.subplots(n, 1, sharex=True))
    # a band of its own colour for each name, even two of one controller (start, tuned)
    style = line_styles(list(bands))
    taken = {st["color"] for st in style.values()}
    used = set()
    for name in bands:
        if style[name]["color"] in used:
            style[name]["color"] = next((f"C{k}" for k in range(10) if f"C{k}" not in taken | used), "k")
        used.add(style[name]["color"])
    for j, ax in enumerate(axes):
        for name, (lo, mid, hi) in bands.items():
            st = style[name]
            ax.fill_between(t, 1e3 * lo[:, j], 1e3 * hi[:, j], alpha=0.25, color=st["color"], lw=0)
            ax.plot(t, 1e3 * mid[:, j], label=f"{name} median (band 5-95 %)", color=st["color"], ls=st["ls"], lw=1.0)
        ax.set_ylabel(f"e{j + 1} (mrad)")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    _header(fig, title, *axes[0].get_legend_handles_labels())
    return _save(fig, path)


def _single(size=(7, 4.2)):
    """A figure with one axes, for `_header` to title and give a legend band."""
    fig = Figure(figsize=size)
    return fig, fig.subplots()


def histograms(samples: dict, path=None, xlabel="worst-joint max error (mrad)", scale=1e3, title=None):
    """One histogram per name (log-spaced bins, a filled area under its outline): samples
    name -> (K,)."""
    fig, ax = _single()
    data = {k: scale * np.asarray(v) for k, v in samples.items() if np.size(v)}
    pos = np.concatenate([v[v > 0] for v in data.values()]) if data else np.array([1.0])
    bins = np.geomspace(pos.min() * 0.9, pos.max() * 1.1, 60) if pos.size else 30
    style = line_styles(list(data))
    for name, v in data.items():
        color = style[name]["color"]
        ax.hist(v, bins=bins, alpha=0.3, color=color, histtype="stepfilled")
        ax.hist(v, bins=bins, color=color, histtype="step", ls=style[name]["ls"], lw=1.2, label=f"{name} (n={v.size})")
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("samples")
    ax.grid(alpha=0.3)
    _header(fig, title, *ax.get_legend_handles_labels(), left=0.95, bottom=0.55)
    return _save(fig, path)


def scatter(points: dict, path=None, xlabel="payload (kg)", ylabel="worst-joint max error (mrad)", scale=1e3,
            title=None):  # fmt: skip
    """points: name -> (x (K,), y (K,)), drawn with a log y axis (y times `scale`), a marker
    shape per name."""
    fig, ax = _single()
    style = line_styles(list(points))
    for i, (name, (x, y)) in enumerate(points.items()):
        ax.scatter(x, scale * np.asarray(y), s=5, alpha=0.5, label=name, color=style[name]["color"],
                   marker="os^Dv"[i % 5])  # fmt: skip
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    _header(fig, title, handles, labels, left=0.95, bottom=0.55)
    for handle in fig.legends[0].legend_handles if fig.legends else ():
        handle.set_alpha(1.0)
        handle.set_sizes([20])
    return _save(fig, path)


def bars(labels, values, path=None, xlabel="change of the mean worst-joint RMS error per 1-sigma shift (urad)",
         scale=1e6, title=None):  # fmt: skip
    """Horizontal bars, first label on top (a ranked table); red raises the error, blue lowers it."""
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
    """series: name -> (x, y), drawn as lines (log y by default), a colour and marker each."""
    fig, ax = _single()
    for i, (name, (x, y)) in enumerate(series.items()):
        if len(x):
            ax.plot(x, y, marker="os^Dv"[i % 5] if len(x) < 30 else None, ms=3, label=name, color=f"C{i}",
                    ls=LINESTYLES[i % len(LINESTYLES)])  # fmt: skip
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    _header(fig, title, *ax.get_legend_handles_labels(), left=0.95, bottom=0.55)
    return _save(fig, path)
