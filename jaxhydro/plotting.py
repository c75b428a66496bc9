"""Figures of rollouts (matplotlib, Agg backend: files only, no screen needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STYLE = {"PISMC": dict(color="C0"), "IJC": dict(color="C3", ls="--"), "reference": dict(color="k", lw=0.8, ls=":")}


def _style(name, styles=None):
    if styles and name in styles:
        return styles[name]
    return STYLE.get(name.split(" ")[0], {})


def _per_joint(results: dict, path, title: str, draw, ylabel):
    """One panel per joint; draw(ax, j) fills panel j."""
    n = next(iter(results.values())).q.shape[-1]
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.6 * n), sharex=True)
    axes = np.atleast_1d(axes)
    for j, ax in enumerate(axes):
        draw(ax, j)
        ax.set_ylabel(ylabel.format(j=j + 1))
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def tracking(results: dict, path, title: str):
    """Joint angles of each named result against the reference, one panel per joint."""
    first = next(iter(results.values()))

    def draw(ax, j):
        ax.plot(first.t, first.q_ref[:, j], label="reference", **STYLE["reference"])
        for name, r in results.items():
            ax.plot(r.t, r.q[:, j], label=name, lw=1.2, **_style(name))

    _per_joint(results, path, title, draw, "q{j} (rad)")


def errors(results: dict, path, title: str):
    """|q - q_ref| of each named result on a log axis, one panel per joint."""

    def draw(ax, j):
        for name, r in results.items():
            e = np.abs(np.asarray(r.q[:, j] - r.q_ref[:, j]))
            ax.semilogy(r.t, np.maximum(e, 1e-12), label=name, lw=1.0, **_style(name))
        ax.set_ylim(1e-9, None)

    _per_joint(results, path, title, draw, "|e{j}| (rad)")


def inputs_and_pressures(results: dict, path, title: str, u_max=None, p_supply=None, styles=None):
    """Valve inputs U (V, left) and load pressures P_L (MPa, right), one row per joint.

    Results are drawn in order (later on top); `styles` maps names to line styles.
    """
    first = next(iter(results.values()))
    n = first.q.shape[-1]
    fig, axes = plt.subplots(n, 2, figsize=(11, 2.6 * n), sharex=True)
    for j in range(n):
        for name, r in results.items():
            st = {"lw": 0.9, **_style(name, styles)}
            axes[j, 0].plot(r.t, r.u[:, j], label=name, **st)
            axes[j, 1].plot(r.t, np.asarray(r.load_pressure[:, j]) / 1e6, label=name, **st)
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
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
