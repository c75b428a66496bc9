"""python -m benchmarks.headline [--check]: the headline results table, from the results files.

Reads the committed `benchmarks/results/*.json` and writes one Markdown table between the
markers ``<!-- headline:start -->`` and ``<!-- headline:end -->`` of README.md and
docs/performance.md, so that every figure the documentation quotes comes from a result file
(rerun a benchmark, then this script). With ``--check`` it writes nothing and exits 1 where a
page's table differs from what the results give (the test suite checks the same).
Needs no JAX: it only reads JSON.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PAGES = (ROOT / "README.md", ROOT / "docs" / "performance.md")
START, END = "<!-- headline:start -->", "<!-- headline:end -->"


def _load(name: str) -> dict:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def machine(result: dict) -> str:
    """The machine of a result by its CPU model: "AMD EPYC (family 26, model 2), 2 cores"."""
    m = result.get("machine", {})
    cpu = m.get("cpu") or "unknown CPU"
    family, _, model = str(m.get("cpu_family_model", "")).partition("/")
    if family and family != "?" and model and model != "?":
        cpu += f" (family {family}, model {model})"
    cores = m.get("cores")
    return f"{cpu}, {cores} cores" if cores else cpu


def _n(x: float, digits: int = 0) -> str:
    return f"{x:,.{digits}f}"


def _e(x: float) -> str:
    """1 significant digit in scientific notation without padding: 5e-9."""
    mantissa, _, exponent = f"{x:.0e}".partition("e")
    return f"{mantissa}e{int(exponent)}"


def _span(values, digits: int = 1, unit: str = " s") -> str:
    lo, hi = min(values), max(values)
    return (
        f"{lo:.{digits}f}{unit}"
        if f"{lo:.{digits}f}" == f"{hi:.{digits}f}"
        else f"{lo:.{digits}f}-{hi:.{digits}f}{unit}"
    )


def _plain() -> list:
    pl = _load("plain")
    tp, gr = pl.get("throughput", {}), pl.get("gradient")
    if "1024" not in tp or "1" not in tp or not gr:
        return []
    return [(
        f"a plain script with the defaults (`import jaxhydro` first, no XLA_FLAGS; {pl['devices']} devices): "
        "batch 1,024 sharded, batch 1, trace + compile at 1,024, gradient (batch 64, 3 s) against forward",
        f"{_n(tp['1024']['trajectories_per_s'])} / {_n(tp['1']['trajectories_per_s'])} trajectories/s, "
        f"{tp['1024']['compile_s']:.1f} s, {gr['ratio']:.2f}x",
        machine(pl), "`python -m benchmarks.plain`",
    )]  # fmt: skip


def _throughput() -> list:
    out = []
    tp = _load("throughput")
    cases = tp.get("cases", {})
    for dtype in ("float64", "float32"):
        big = sorted((c for c in cases.values() if c["dtype"] == dtype and c["devices"] > 1 and c["batch"] >= 1024),
                     key=lambda c: c["batch"])  # fmt: skip
        if not big:
            continue
        what = (f"`jax.jit(jax.vmap(simulate))`, the paper's 3 s motion at 1 kHz, float64, batch over {big[0]['devices']} "
                "devices" if dtype == "float64" else "the same in float32")  # fmt: skip
        out.append((
            what,
            " / ".join(_n(c["trajectories_per_s"]) for c in big) + " trajectories/s at batch "
            + " / ".join(_n(c["batch"]) for c in big),
            machine(tp), "`python -m benchmarks throughput`",
        ))  # fmt: skip
    one = [
        c
        for c in cases.values()
        if c["dtype"] == "float64" and c["devices"] == 1 and c["batch"] == 1
    ]
    if one:
        out.append(("the same at batch 1, one device", f"{_n(one[0]['trajectories_per_s'])} trajectories/s",
                    machine(tp), "`python -m benchmarks throughput`"))  # fmt: skip
    if cases:
        parts = []
        for dtype in ("float64", "float32"):
            cs = [c["compile_s"] for c in cases.values() if c["dtype"] == dtype]
            if cs:
                parts.append(f"{_span(cs)} ({dtype})")
        out.append(("trace + compile of one forward configuration", ", ".join(parts), machine(tp),
                    "`python -m benchmarks throughput`"))  # fmt: skip
    return out


def _roofline() -> list:
    out = []
    rf = _load("roofline")
    if rf:
        out.append((
            f"arithmetic of the forward pass (batch {_n(rf['batch'])})",
            f"{_n(rf['flops_per_sample_step'])} FLOP per sample and control period, {rf['achieved_gflops']:.1f} GFLOP/s "
            f"({100 * rf['fraction_of_matmul']:.0f} % of the float64 matrix product's rate)",
            machine(rf), "`python -m benchmarks roofline`",
        ))  # fmt: skip
    return out


def _gradient() -> list:
    out = []
    gr = _load("gradient").get("cases", {})
    for horizon in ("3s",):
        plain, seg = gr.get(f"{horizon}/plain"), gr.get(f"{horizon}/checkpoint")
        if plain and seg:
            out.append((
                f"gradient of a batch-{plain['batch']} cost over {plain['horizon_s']:g} s, one device, against its forward pass",
                f"{plain['ratio']:.2f}x per step ({plain['peak_memory_gb_xla']:.3f} GB), "
                f"{seg['ratio']:.2f}x in sqrt(n) segments ({seg['peak_memory_gb_xla']:.3f} GB)",
                machine(_load("gradient")), "`python -m benchmarks gradient`",
            ))  # fmt: skip
    if gr:
        horizons = ", ".join(f"{h:g}" for h in sorted({c["horizon_s"] for c in gr.values()}))
        devices = " or ".join(str(d) for d in sorted({c["devices"] for c in gr.values()}))
        out.append((
            f"trace + compile of one gradient configuration ({horizons} s; {devices} devices)",
            _span([c["gradient_compile_s"] for c in gr.values()]),
            machine(_load("gradient")), "`python -m benchmarks gradient`",
        ))  # fmt: skip
    bd = _load("breakdown")
    if bd:
        key = next(
            (k for k in bd.get("vjp_over_forward", {}) if k.startswith("control period")), None
        )
        if key:
            out.append((f"one control period as differentiated (PISMC + RK4 step, batch {_n(bd['batch'])}): "
                        "its VJP against its forward pass", f"{bd['vjp_over_forward'][key]:.2f}x", machine(bd),
                        "`python -m benchmarks breakdown`"))  # fmt: skip
    return out


def _tuning_step() -> list:
    out = []
    ts = _load("tuning_step")
    for c in ts.get("cases", {}).values():
        schemes = [(s, label) for s, label in (("per_step", "per step"), ("segments", "in segments"), ("tail", "with the tail gradient"))
                   if f"{s}_ratio" in c]  # fmt: skip
        out.append((
            f"one step of `jaxhydro tune` (batch {c['batch']}, {c['t_final_s']:g} s, {c['devices']} devices): "
            "value and gradient against the forward pass",
            ", ".join(f"{c[s + '_ratio']:.2f}x {label}" for s, label in schemes),
            machine(ts), "`python -m benchmarks tuning_step`",
        ))  # fmt: skip
    return out


def _montecarlo() -> list:
    out = []
    mc = _load("montecarlo")
    mcc = sorted(mc.get("cases", {}).values(), key=lambda c: c["n_samples"])
    if mcc:
        out.append((
            "`jaxhydro montecarlo`, PISMC, compilation included",
            " / ".join(_n(c["trajectories_per_s"]) for c in mcc) + " trajectories/s at "
            + " / ".join(_n(c["n_samples"]) for c in mcc) + " samples",
            machine(mc), "`python -m benchmarks montecarlo`",
        ))  # fmt: skip
        last = mcc[-1]
        mx, failed = last["worst_joint_max_error_rad"], last.get("n_failed", 0)
        uncertainty = mc.get("setup", {}).get("uncertainty", "")
        out.append((
            f"PISMC over {_n(last['n_samples'])} sampled plants"
            + (" (the paper's uncertainty)" if uncertainty == "paper default" else ""),
            f"worst-joint max error median / q99 / max {1e3 * mx['q50']:.3f} / {1e3 * mx['q99']:.3f} / "
            f"{1e3 * mx['max']:.3f} mrad; {last['n_chattering']} chattering, {failed} failed",
            machine(mc), "`python -m benchmarks montecarlo`",
        ))  # fmt: skip
    return out


def _baselines() -> list:
    out = []
    bl = _load("baselines")
    blc = bl.get("cases", {})
    if "numpy/256" in blc and "solve_ivp" in blc:
        agree = bl.get("agreement_max_abs_rad", {})
        out.append((
            "baselines: vectorised NumPy (batch 256), SciPy `solve_ivp`",
            f"{blc['numpy/256']['trajectories_per_s']:.2f} trajectories/s; "
            f"{blc['solve_ivp']['s_per_trajectory']:.0f} s per trajectory "
            f"(agree with jaxhydro to {_e(agree.get('numpy', float('nan')))} and {_e(agree.get('solve_ivp', float('nan')))} rad)",
            machine(bl), "`python -m benchmarks baselines`",
        ))  # fmt: skip
    return out


SECTIONS = (_plain, _throughput, _roofline, _gradient, _tuning_step, _montecarlo, _baselines)


def rows() -> list[tuple[str, str, str, str]]:
    """(what, result, machine, command) for each headline figure the results hold."""
    return [row for section in SECTIONS for row in section()]


def table() -> str:
    """The Markdown table of `rows`, with the machine most rows ran on named above it (a row
    from another machine names its own)."""
    found = rows()
    machines = [where for _, _, where, _ in found]
    main = max(machines, key=machines.count) if machines else ""
    lines = [f"Machine: {main}, unless a row names another.", "",
             "| measure | result | command |", "|---|---|---|"]  # fmt: skip
    for what, result, where, command in found:
        lines.append(
            f"| {what} | {result}{'' if where == main else f' (on {where})'} | {command} |"
        )
    return "\n".join(lines)


def block() -> str:
    """The table between its markers, as the pages hold it."""
    return f"{START}\n{table()}\n{END}"


def current(text: str) -> str | None:
    """The marked block of a page's text (markers included), None where it has none."""
    i, j = text.find(START), text.find(END)
    if i < 0 or j < i:
        return None
    return text[i : j + len(END)]


def update(path: pathlib.Path, check: bool = False) -> bool:
    """Write the table into `path` between its markers (or, with `check`, only compare).
    Returns whether the page already held the current table."""
    text = path.read_text()
    old = current(text)
    if old is None:
        raise ValueError(f"{path}: no {START} ... {END} markers")
    new = block()
    if old != new and not check:
        path.write_text(text.replace(old, new))
    return old == new


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.headline", description=__doc__.split("\n")[0]
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="only compare: exit 1 where a page's table is out of date",
    )
    args = p.parse_args(argv)
    stale = [path for path in PAGES if not update(path, check=args.check)]
    for path in stale:
        print(f"{path.relative_to(ROOT)}: {'out of date' if args.check else 'updated'}")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
