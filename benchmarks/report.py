"""The table and figure of the latest benchmark results."""

from __future__ import annotations

from . import common


def table() -> str:
    tp, bl, rf, gr, bd = (common.load(n) for n in ("throughput", "baselines", "roofline", "gradient", "breakdown"))
    lines = []
    if tp:
        m = tp["machine"]
        lines += [f"machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']}, {m['device']}", ""]
        lines += [f"{'dtype':<8}{'devices':>8}{'batch':>7}{'traj/s':>10}{'sample-steps/s':>16}{'median s':>10}{'spread s':>16}{'compile s':>11}"]
        for c in tp["cases"].values():
            lines.append(
                f"{c['dtype']:<8}{c.get('devices', 1):>8}{c['batch']:>7}{c['trajectories_per_s']:>10.1f}{c['sample_steps_per_s']:>16.3g}"
                f"{c['median_s']:>10.3f}{c['min_s']:>8.3f}-{c['max_s']:<7.3f}{c['compile_s']:>11.1f}"
            )
    if bd:
        lines += ["", f"one control period by component (batch {bd['batch']}, float64, us per sample):"]
        lines += [f"  {k:<44}{v:>8.3f}" for k, v in bd["parts_us_per_sample"].items()]
    if bl.get("cases"):
        lines += ["", "baselines (per trajectory of the 3 s motion):"]
        best = max((c["trajectories_per_s"] for c in tp.get("cases", {}).values() if c["dtype"] == "float64"), default=None)
        for k, c in bl["cases"].items():
            ratio = f"   jaxhydro best float64 / this = {best / c['trajectories_per_s']:.3g}x" if best else ""
            lines.append(f"  {k:<16}{c['trajectories_per_s']:>12.4g} traj/s{ratio}")
        lines.append(f"  agreement with jaxhydro (max |dq| rad): {bl.get('agreement_max_abs_rad')}")
    if rf:
        lines += ["", f"roofline (batch {rf['batch']}): {rf['flops_per_sample_step']:.0f} FLOP per sample-step "
                      f"(rhs {rf['flops_rhs']:.0f} x 4 + {rf['flops_rest_of_period']:.0f}), "
                      f"{rf['achieved_gflops']:.2f} GFLOP/s achieved, matmul {rf['matmul_gflops_float64']:.1f} GFLOP/s, "
                      f"{100 * rf['fraction_of_matmul']:.1f} % of it"]  # fmt: skip
    if gr.get("cases"):
        lines += ["", f"gradient of a batch cost (batch {next(iter(gr['cases'].values()))['batch']}):"]
        for k, c in gr["cases"].items():
            extra = c.get("skipped") or (f"grad {c['gradient']['median_s']:.2f} s, forward {c['forward']['median_s']:.2f} s, ratio {c['ratio']:.2f}"
                                            + (f" (of minima {c['ratio_of_minima']:.2f})" if "ratio_of_minima" in c else ""))
            lines.append(f"  {k:<20} peak {c['peak_memory_gb_xla']:.2f} GB   {extra}")
    ts = common.load("tuning_step")
    for k, c in ts.get("cases", {}).items():
        lines += ["", f"one step of jaxhydro tune ({k}, {c['devices']} devices), value+grad / forward:"]
        for scheme in [x for x in ("segments", "per_step", "tail") if f"{x}/gradient" in c["times"]]:
            g = c["times"][f"{scheme}/gradient"]
            lines.append(f"  {scheme:<10} {g['median_s']:.3f} s, ratio {c[scheme + '_ratio']:.2f} "
                         f"(of minima {c[scheme + '_ratio_of_minima']:.2f})")  # fmt: skip
    return "\n".join(lines)


def figure():
    tp = common.load("throughput")
    if not tp:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for dtype, style in (("float64", "o-"), ("float32", "s--")):
        for d, color in ((1, "C0"), (2, "C1")):
            cs = sorted((c for c in tp["cases"].values() if c["dtype"] == dtype and c.get("devices", 1) == d),
                        key=lambda c: c["batch"])  # fmt: skip
            if cs:
                ax.loglog([c["batch"] for c in cs], [c["trajectories_per_s"] for c in cs], style, color=color,
                          label=f"jit(vmap(simulate)), {dtype}, {d} device{'s' * (d > 1)}")  # fmt: skip
    before = common.load("before/throughput").get("cases", {})
    cs = sorted((c for c in before.values() if c["dtype"] == "float64"), key=lambda c: c["batch"])
    if cs:
        ax.loglog([c["batch"] for c in cs], [c["trajectories_per_s"] for c in cs], "x:", color="grey",
                  label="before (reference path), float64, 1 device")  # fmt: skip
    bl = common.load("baselines").get("cases", {})
    for k, c in bl.items():
        ax.axhline(c["trajectories_per_s"], lw=0.8, ls=":", color="grey")
        ax.text(1, c["trajectories_per_s"] * 1.1, k, fontsize=7, color="grey")
    ax.set_xlabel("batch (payload samples)")
    ax.set_ylabel("trajectories / s (3 s motion, 1 kHz)")
    ax.set_title("PISMC closed loop on the default arm")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = common.RESULTS / "summary.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
