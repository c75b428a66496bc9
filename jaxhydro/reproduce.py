"""The paper's experiment (sections III-IV) from one call: `jaxhydro reproduce`.

PISMC and IJC on the default arm at 0 kg and 10 kg (Figs. 1-3), plus what the
paper does not show: the unit-vector switching's chattering against the
boundary layer's, the certified gammas from alpha, beta and mu and a rollout at
them, the hitting condition along the runs, and the sampled-data loop against
the continuous-time one.

Outputs in `out_dir`: fig1_tracking.png, fig2_error_0kg.png,
fig3_error_10kg.png, fig4_inputs_pressures.png, fig5_chattering.png,
metrics.json (one record per controller, payload and joint) and report.json
(everything else, with the pass/fail of each bar).

On a real loop (`jaxhydro.loop.Loop`: a valve with dynamics, a delay, friction, sensors,
an estimator) every run goes through it; the controllers and the bounds stay those of the
nominal model, and the check against the continuous-time loop, which a valve with
dynamics, a delay, sensors or an estimator rule out, is skipped (report.json's "loop").
"""

from __future__ import annotations

import concurrent.futures
import json
import time

import numpy as np

from . import design, metrics, plotting
from ._checks import check_output_folder
from .ijc import IJC
from .loop import Loop
from .pismc import PISMC
from .plant import default_plant
from .reference import CycloidalReference
from .rollout import Status, compile_ahead, simulate

PAPER_MOTION = dict(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)
PAYLOADS = (0.0, 10.0)
T_FINAL, DT = 3.0, 1e-3
CONTINUOUS = dict(mode="continuous", rtol=1e-9, atol=1e-9)  # the check of the sampled loop


CONTINUOUS_CHECK = "sampled vs continuous < 10 % of PISMC's max error, 0 and 10 kg"


def _batched(plant, controller, reference, payloads, t_final=T_FINAL, **kw):
    """One rollout per payload. A loop, not vmap: the payload is a traced leaf, so
    one compiled rollout serves every payload and compiling dominates here."""
    return [simulate(plant.with_payload(xi), controller, reference, t_final, DT, **kw) for xi in payloads]


def _f(x):
    return np.asarray(x).tolist()


def _finite(x):
    """As a list, infinities as None (JSON has no infinity): an uncertified gamma."""
    return [v if np.isfinite(v) else None for v in _f(x)]


def check_gains(gains: dict) -> None:
    """The study's gains are fixed gains: its certified gammas, unit-vector run and hitting
    condition are those of one PISMC design, so a schedule (a gains file with "knots") is
    refused."""
    for name, g in (gains or {}).items():
        if "knots" in g:
            raise ValueError(f"the {name} gains are scheduled (they have 'knots'); the paper's study takes fixed "
                             "gains (run a schedule with jaxhydro montecarlo --gains, or jh.simulate)")  # fmt: skip


def _tv(runs, name, i) -> float:
    """TV(U) of run `name` at payload index i, summed over the joints (V)."""
    return float(np.sum(runs[name][i].summary.u_total_variation))  # on the host: no XLA program


def _figures(out, runs, plant):
    """Figures 1-5 from the closed-loop runs (name -> one result per payload)."""
    at = lambda name, i: runs[name][i]
    plotting.tracking({"PISMC": at("PISMC", 0), "IJC": at("IJC", 0)}, out / "fig1_tracking.png",
                      "Fig. 1: joint tracking, payload 0 kg (the errors, too small to see here: Figs. 2-3)")
    plotting.errors({"PISMC": at("PISMC", 0), "IJC": at("IJC", 0)}, out / "fig2_error_0kg.png",
                    "Fig. 2: tracking error, payload 0 kg")
    plotting.errors({"PISMC": at("PISMC", 1), "IJC": at("IJC", 1)}, out / "fig3_error_10kg.png",
                    "Fig. 3: tracking error, payload 10 kg")
    plotting.inputs_and_pressures(  # a colour per controller, a line style per payload
        {f"{c} {xi:.0f} kg": at(c, i) for c in ("PISMC", "IJC") for i, xi in enumerate(PAYLOADS)},
        out / "fig4_inputs_pressures.png", "Valve inputs and load pressures, 0 and 10 kg",
        u_max=float(plant.u_max), p_supply=float(plant.actuators.Ps[0]),
    )  # fmt: skip
    unit_name = f"unit vector sigma/||sigma|| (TV(U) {_tv(runs, 'PISMC unit-vector', 1):.3g} V)"
    bl_name = f"boundary layer delta = 2e4 (TV(U) {_tv(runs, 'PISMC', 1):.3g} V)"
    plotting.inputs_and_pressures(
        {unit_name: at("PISMC unit-vector", 1), bl_name: at("PISMC", 1)},
        out / "fig5_chattering.png", "PISMC chattering at 10 kg, same gammas (1e3, 1e5, 1e5)",
        u_max=float(plant.u_max), p_supply=float(plant.actuators.Ps[0]),
        styles={unit_name: dict(color="C1", lw=0.4, alpha=0.6), bl_name: dict(color="C0", lw=1.5)},
    )  # fmt: skip


def _design(plant, ref, kw) -> dict:
    """The study's controllers: PISMC and IJC, and PISMC with the unit-vector switching."""
    return {
        "PISMC": PISMC.design(plant, ref, **kw["pismc"]),
        "IJC": IJC.design(plant, ref, **kw["ijc"]),
        "PISMC unit-vector": PISMC.design(plant, ref, switching="unit",
                                          **{k: v for k, v in kw["pismc"].items() if k != "delta"}),
    }  # fmt: skip


def _summary(r) -> dict:
    return dict(status=Status.describe(r.status), rms_error_rad=_f(r.summary.rms_error),
                max_error_rad=_f(r.summary.max_error), saturated_fraction=_f(r.summary.saturated_fraction),
                u_total_variation=_f(r.summary.u_total_variation),
                peak_load_pressure_pa=_f(r.summary.peak_load_pressure))  # fmt: skip


def _checks(runs, gap, ps) -> dict:
    """The study's bars, name -> passed."""
    rms = lambda name, i: np.asarray(runs[name][i].summary.rms_error)
    maxe = lambda name, i: np.asarray(runs[name][i].summary.max_error)
    return {
        "PISMC rms error <= IJC/10 on every joint, 0 and 10 kg": bool(
            all(np.all(rms("PISMC", i) <= rms("IJC", i) / 10) for i in range(2))
        ),
        "PISMC max error < 1e-3 rad, 0 and 10 kg": bool(all(np.all(maxe("PISMC", i) < 1e-3) for i in range(2))),
        "PISMC |P_L| < Ps and no valve saturation": bool(
            all(
                int(runs["PISMC"][i].status) != Status.OVERPRESSURE
                and np.all(np.asarray(runs["PISMC"][i].summary.peak_load_pressure) < ps)
                and np.all(np.asarray(runs["PISMC"][i].summary.saturated_fraction) == 0)
                for i in range(2)
            )
        ),
        "all default runs finished": bool(all(int(r.status) == Status.FINISHED for rs in runs.values() for r in rs)),
        # the zero-order hold moves the arm by O(dt) (3e-5 rad at 10 kg, halving with dt;
        # tests/test_rollout.py): small against the tracking error it is part of
        **({} if gap is None else {CONTINUOUS_CHECK: bool(
            all(g < 0.1 * float(np.max(maxe("PISMC", i))) for i, g in enumerate(gap))
        )}),
    }  # fmt: skip


def _report(kw, runs, bounds, worst, g_cert, g_paper, hitting, gap, checks, motion, t_final=T_FINAL) -> dict:
    """report.json, but for its "seconds"."""
    rms = lambda name, i: np.asarray(runs[name][i].summary.rms_error)
    return dict(
        setup=dict(motion=motion, t_final_s=t_final, dt_s=DT, payloads_kg=list(PAYLOADS),
                   pismc=kw["pismc"] or dict(poles=[-80, -100, -120], gammas=[1e3, 1e5, 1e5], delta=2e4),
                   ijc=kw["ijc"] or dict(poles=[-70, -87.5, -105])),
        runs={name: {f"{xi:.0f}kg": _summary(runs[name][i]) for i, xi in enumerate(PAYLOADS)} for name in runs},
        ratio_ijc_over_pismc_rms={f"{xi:.0f}kg": _f(rms("IJC", i) / rms("PISMC", i)) for i, xi in enumerate(PAYLOADS)},
        chattering_total_variation_v={
            f"{xi:.0f}kg": dict(boundary_layer=_tv(runs, "PISMC", i), unit_vector=_tv(runs, "PISMC unit-vector", i))
            for i, xi in enumerate(PAYLOADS)
        },
        bounds=dict(
            payloads_kg=_f(bounds.payloads), alpha=_f(bounds.alpha_per_payload), beta=_f(bounds.beta_per_payload),
            mu_closed_loop_signs=_f(bounds.mu_per_payload), mu_worst_sign_pattern=_f(worst.mu_per_payload),
            kappa_CB=float(bounds.kappa),
        ),
        certified_gammas=dict(mu_based=_finite(g_cert), paper_1_plus_beta=_finite(g_paper), working=[1e3, 1e5, 1e5]),
        hitting_condition={
            name: {f"{xi:.0f}kg": dict(samples=int(h.n_samples), outside_boundary_layer=int(h.n_outside),
                                        fraction_held_outside=float(h.fraction_held))
                   for xi, h in zip(PAYLOADS, hs)}
            for name, hs in hitting.items()
        },  # fmt: skip
        **({} if gap is None else dict(sampled_vs_continuous_max_rad={f"{xi:.0f}kg": g for xi, g in zip(PAYLOADS, gap)})),
        checks=checks,
    )  # fmt: skip


def _log_results(log, rows, report, bounds, worst, runs, out) -> None:
    g_cert, g_paper = report["certified_gammas"]["mu_based"], report["certified_gammas"]["paper_1_plus_beta"]
    gap = list(report.get("sampled_vs_continuous_max_rad", {}).values())
    log("")
    log(metrics.format_table(rows))
    log("")
    log(f"alpha = {float(bounds.alpha):.3g}, beta = {float(bounds.beta):.3g}, kappa(C B_bar) = {float(bounds.kappa):.3g}")
    log("mu (closed-loop signs) per payload 0..10 kg: " + " ".join(f"{m:.3g}" for m in _f(bounds.mu_per_payload)))
    log(f"mu over all sign patterns: min {float(worst.mu):.3g}")
    log("certified gammas (mu-based): " + ", ".join("none" if g is None else f"{g:.3g}" for g in g_cert)
        + "  | paper's (1+beta) form: " + ", ".join("none" if g is None else f"{g:.3g}" for g in g_paper)
        + "  | working: 1e3, 1e5, 1e5")  # fmt: skip
    for i, xi in enumerate(PAYLOADS if "PISMC certified" in runs else ()):
        r = runs["PISMC certified"][i]
        log(f"  certified run at {xi:.0f} kg: saturated {100 * float(np.mean(r.summary.saturated_fraction)):.1f} % "
            f"of samples, max error {float(np.max(r.summary.max_error)):.3g} rad, "
            f"TV(U) {float(np.sum(r.summary.u_total_variation)):.3g} V")  # fmt: skip
    if gap:
        log("sampled vs continuous loop, max |dq|: " + ", ".join(f"{xi:.0f} kg {g:.3g} rad" for xi, g in zip(PAYLOADS, gap)))
    for name, why in report.get("loop", {}).get("skipped_checks", {}).items():
        log(f"  [skip] {name}: {why}")
    for name, ok in report["checks"].items():
        log(f"  [{'pass' if ok else 'FAIL'}] {name}")
    log(f"wrote {out}/ (figures, metrics.json, report.json) in {report['seconds']['total']:.1f} s")


def skipped_checks(loop: Loop) -> dict:
    """The study's checks that `loop` rules out: name -> why (none on the paper's loop).

    Arguments:
        loop: the loop the runs go through.

    Returns:
        {check name: the reason}.
    """
    if loop.continuous:
        return {}
    why = [what for what, on in (("a valve with dynamics", loop.valve is not None), ("a delay", loop.delay),
                                 ("sensors", loop.sensors is not None), ("an estimator", loop.estimator is not None))
           if on]  # fmt: skip
    listed = ", ".join(why[:-1]) + " and " + why[-1] if len(why) > 1 else why[0]
    return {CONTINUOUS_CHECK: f"it needs the continuous-time rollout, which cannot run {listed}"}


def _analysis(plant, rig, ref, ctrls, runs, pismc_gains, real, skipped, t_final, log):
    """The uncertainty bounds and certified gammas (docs/model.md 4-5), the certified run (added
    to `ctrls` and `runs` where the gammas are finite) and the sampled against continuous gap."""
    payloads = np.linspace(0, 10, 11)
    bounds = design.uncertainty_bounds(plant, ctrls["PISMC"], ref, payloads=payloads)
    worst = design.uncertainty_bounds(plant, ctrls["PISMC"], ref, payloads=payloads, signs="all")
    g_cert = design.certified_gammas(ctrls["PISMC"], bounds)
    g_paper = design.certified_gammas(ctrls["PISMC"], bounds, paper=True)
    if np.all(np.isfinite(np.asarray(g_cert))):
        ctrls["PISMC certified"] = PISMC.design(plant, ref, **{**pismc_gains, "gammas": g_cert})
        runs["PISMC certified"] = _batched(rig, ctrls["PISMC certified"], ref, PAYLOADS, t_final, **real)
        log("bounds and certified run done")
    else:  # mu <= 0 somewhere on the payload range: no finite gamma satisfies (35)
        log("the uncertainty bounds certify no finite gammas on this arm (mu <= 0): no certified run")
    gap = None
    if not skipped:  # sampled against continuous (boundary layer, adaptive Tsit5)
        cont = _batched(rig, ctrls["PISMC"], ref, PAYLOADS, t_final, **CONTINUOUS)
        gap = [float(np.max(np.abs(np.asarray(s.q) - np.asarray(c.q)))) for s, c in zip(runs["PISMC"], cont)]
        log("continuous-time check done")
    return bounds, worst, g_cert, g_paper, gap


def _motion(reference) -> dict:
    """The motion as report.json records it: a cycloid's ends and duration, else its kind."""
    if isinstance(reference, CycloidalReference):
        return {k: np.asarray(getattr(reference, k)).tolist() for k in ("q_start", "q_goal", "duration")}
    return dict(kind=type(reference).__name__, end_time=float(reference.end_time))


def run(out_dir="reproduce_out", log=print, gains: dict | None = None, loop: Loop | None = None,
        plant=None, reference=None) -> dict:  # fmt: skip
    """Run the study, write figures and JSON into out_dir, return the report dict.

    Arguments:
        out_dir: the output folder (created; checked before anything runs).
        log: where the progress and the results' table go (a function of one string).
        gains: {"pismc": {...}, "ijc": {...}} gains files' contents (`jaxhydro tune`); left
            out, the defaults of docs/model.md 5-6. The unit-vector run uses PISMC's poles and gammas.
        loop: the loop every run goes through (`jaxhydro.loop.Loop`; default: the paper's).
            The controllers, the bounds and the certified gammas are those of the nominal
            model; checks the loop rules out are skipped (`skipped_checks`) and listed in
            report.json's "loop" with the loop file (`Loop.to_dict`).
        plant: the nominal plant, without payload (default: `default_plant()`; your own arm:
            docs/guides/your-robot.md). The runs carry 0 and 10 kg at its tool.
        reference: the motion (default: the paper's cycloid, `PAPER_MOTION`); the runs last
            3 s, or 1 s past the motion's end where that is later.

    Returns:
        The report (as written to report.json).

    Raises:
        ValueError: scheduled gains, or a folder that cannot be written.
        TypeError: `loop` not a `Loop`.
    """
    gains = gains or {}
    check_gains(gains)
    loop = Loop() if loop is None else loop
    if not isinstance(loop, Loop):
        raise TypeError(f"loop must be a jaxhydro.loop.Loop or None, got {type(loop).__name__}")
    out = check_output_folder(out_dir, "out_dir")
    kw = {c: {k: v for k, v in gains.get(c, {}).items() if k != "controller"} for c in ("pismc", "ijc")}
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    ref = CycloidalReference(**PAPER_MOTION) if reference is None else reference
    t_final = T_FINAL if reference is None else max(T_FINAL, float(ref.end_time) + 1.0)  # 1 s to settle, as the paper's
    custom = plant is not None
    plant = default_plant(payload=0.0) if plant is None else plant  # the nominal model the controllers are designed on
    ctrls = _design(plant, ref, kw)
    rig, real = loop.apply(plant), loop.options  # what every run goes through (the paper's: plant itself)
    skipped = skipped_checks(loop)
    arm = f"a {plant.n_joints}-DOF arm ({', '.join(plant.arm.names)})" if custom else "default 3-DOF arm"
    log(f"jaxhydro reproduce: {arm}, {'paper' if reference is None else 'your'} motion, 1 kHz sampled loop, RK4 plant steps"
        + ("" if loop.ideal else f"; real loop: {loop.describe()}"))  # fmt: skip
    sampled, continuous = dict(t_final=t_final, dt=DT, **real), dict(t_final=t_final, dt=DT, **CONTINUOUS)
    first = rig.with_payload(PAYLOADS[0])  # as _batched passes it
    compile_ahead([(first, c, ref, sampled) for c in ctrls.values()]
                  + ([] if skipped else [(first, ctrls["PISMC"], ref, continuous)]))  # fmt: skip
    log(f"  rollout programs compiled ({time.perf_counter() - start:.1f} s)")
    runs = {name: _batched(rig, c, ref, PAYLOADS, t_final, **real) for name, c in ctrls.items()}
    log(f"  closed-loop runs done ({time.perf_counter() - start:.1f} s)")
    # the figures drawn on a thread of their own meanwhile: the analysis below is mostly XLA's
    # compiling and running, which releases Python's lock
    figures = concurrent.futures.ThreadPoolExecutor(max_workers=1)
    drawn = figures.submit(_figures, out, dict(runs), rig)
    figures.shutdown(wait=False)

    bounds, worst, g_cert, g_paper, gap = _analysis(plant, rig, ref, ctrls, runs, kw["pismc"], real, skipped,
                                                    t_final, lambda m: log(f"  {m} ({time.perf_counter() - start:.1f} s)"))  # fmt: skip
    hitting = {
        name: [design.hitting_report(rig.with_payload(xi), ctrls[name], ref, r) for xi, r in zip(PAYLOADS, runs[name])]
        for name in ("PISMC", "PISMC unit-vector", "PISMC certified") if name in ctrls
    }
    rows = [rec for name, rs in runs.items() for xi, r in zip(PAYLOADS, rs) for rec in metrics.records(r, name, xi)]
    elapsed_runs = time.perf_counter() - start
    drawn.result()  # (re-raises what drawing raised)

    checks = _checks(runs, gap, float(plant.actuators.Ps[0]))
    report = _report(kw, runs, bounds, worst, g_cert, g_paper, hitting, gap, checks, _motion(ref), t_final)
    if not loop.ideal:
        report["loop"] = dict(file=loop.to_dict(), description=loop.describe(), skipped_checks=skipped)
    report["seconds"] = dict(runs_and_analysis=elapsed_runs, total=time.perf_counter() - start)
    (out / "metrics.json").write_text(json.dumps(rows, indent=1))
    (out / "report.json").write_text(json.dumps(report, indent=1))
    _log_results(log, rows, report, bounds, worst, runs, out)
    return report
